"""brax's MuJoCo models of its tasks: the MJCF files in brax's assets, loaded and read as brax's mjx env does.

The model is the MJCF with every joint-less body fused into its parent
(``brax.io.mjcf.load_mjmodel``), with the solver options brax's env sets on its
system (``set_mjx_options``); a task's constants are read from it by name
(``body_id``, ``read_init_qpos``, ...). ``fields`` and ``truncated`` are what
every physics backend shares around a task.
"""

from __future__ import annotations

import importlib.util
import pathlib
from typing import Any


def model_path(name: str) -> pathlib.Path:
    """brax's MJCF file of the task ``name`` (found without importing brax)."""
    spec = importlib.util.find_spec("brax")
    if spec is None or spec.origin is None:
        raise ImportError("brax's MuJoCo tasks need the brax package: pip install brax")
    path = pathlib.Path(spec.origin).parent / "envs" / "assets" / f"{name}.xml"
    if not path.exists():
        raise ValueError(f"brax has no model {path.name} for task {name!r}")
    return path


def load_model(name: str):
    """``(mujoco.MjModel, task)``: the model brax's mjx env of ``name`` steps.

    brax fuses every body without a joint into its parent before compiling
    the MJCF (``brax.io.mjcf.load_mjmodel``: reacher's ``fingertip`` into
    ``body1``, humanoid's feet into its shins), and its humanoid sets solver
    options (``task.mjx_options``); body indices and masses are the fused
    model's.
    """
    from brax.io import mjcf

    from sottac_jax.envs.mujoco.brax_tasks import TASKS

    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; tasks: {', '.join(TASKS)}")
    model = mjcf.load_mjmodel(model_path(name))
    task = TASKS[name].from_model(model)
    return set_mjx_options(model, task), task


def set_mjx_options(model, task):
    """``model`` with the solver options brax's mjx env of ``task`` sets on its system (``task.mjx_options``)."""
    import mujoco

    for option, value in task.mjx_options:
        if isinstance(value, str):
            enum = mujoco.mjtSolver if value.startswith("mjSOL") else mujoco.mjtDisableBit
            value = int(getattr(enum, value))
        setattr(model.opt, option, value)
    return model


def fields(task, data) -> dict[str, Any]:
    """The fields ``task`` reads, taken by name from ``data`` (``MjData``, ``mjx.Data``, brax's state, ...)."""
    missing = [f for f in task.fields if not hasattr(data, f)]
    if missing:
        raise ValueError(f"{type(data).__name__} has no field(s) {missing}; task {task.name!r} reads {task.fields}")
    return {f: getattr(data, f) for f in task.fields}


def truncated(xp, steps, terminated, episode_length: int):
    """brax's ``EpisodeWrapper``: the time limit cuts an episode that did not terminate on its last step.

    ``steps`` counts the env steps of the episode, this one included.
    """
    return (steps >= episode_length) & ~terminated


def custom_numeric(model, name: str):
    import mujoco

    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0:
        return None
    adr, size = model.numeric_adr[i], model.numeric_size[i]
    return tuple(float(v) for v in model.numeric_data[adr:adr + size])


def read_init_qpos(model) -> tuple[float, ...]:
    """brax's ``sys.init_q``: the custom numeric ``init_qpos`` where the MJCF has one, ``qpos0`` otherwise."""
    custom = custom_numeric(model, "init_qpos")
    if custom is not None and len(custom) != model.nq:
        raise ValueError(f"init_qpos has length {len(custom)}, the model's nq is {model.nq}")
    return custom if custom is not None else tuple(float(v) for v in model.qpos0)


def body_id(model, name: str) -> int:
    import mujoco

    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        bodies = [model.body(b).name for b in range(model.nbody)]
        raise ValueError(f"the model has no body {name!r}; its bodies: {', '.join(bodies)}")
    return int(i)


def free_quat_address(model) -> int:
    import mujoco

    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if len(free) != 1:
        raise ValueError(f"expected one free joint, the model has {len(free)}")
    return int(model.jnt_qposadr[free[0]]) + 3


__all__ = ["body_id", "custom_numeric", "fields", "free_quat_address", "load_model", "model_path",
           "read_init_qpos", "set_mjx_options", "truncated"]
