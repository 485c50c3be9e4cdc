"""What a Gymnasium MuJoCo task is here: the ``Task`` protocol, its options, and helpers every task shares.

A task is Gymnasium's v5 env without the physics: a frozen dataclass whose
fields are the env's keyword arguments (``xml_file``, ``frame_skip``, cost
weights, healthy ranges, reset noise, what the observation includes: the
names and defaults of Gymnasium's ``__init__``) and the constants it reads
off the ``mujoco.MjModel`` (``model``: sizes, ``qpos0``, body ids, masses),
and whose methods are pure functions of ``mjData`` fields under MuJoCo's
names, array-library-generic (``xp`` is ``numpy`` or ``jax.numpy``), with
any leading batch shape: ``observation(xp, d)``, ``reward(xp, before,
after, action)`` (the reward and Gymnasium's ``info`` numbers),
``terminated(xp, after)``, and the reset's ``reset_draws()`` /
``reset_state(xp, draws)`` (the noise as iid ``U[0, 1)`` and standard
normal draws, mapped as numpy's ``Generator.uniform`` maps them). ``d`` holds
the fields as ``mj_step`` × ``frame_skip`` then ``mj_rnePostConstraint``
leave them (Gymnasium's ``do_simulation``), or ``mj_forward`` after a reset.

A physics backend gives those fields (``sottac_jax.envs.mujoco.env``: MuJoCo's
C batch); the test against ``gymnasium.make`` (``tests/test_mujoco_tasks.py``)
holds every task to Gymnasium's own env.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import pathlib
from typing import Any, ClassVar, Mapping, Protocol

import numpy as np

Fields = Mapping[str, Any]


class ModelInfo:
    """What every task reads off its ``MjModel``: sizes, timestep, the reset's centre (``qpos0``, zero velocity)."""

    def __init__(self, model):
        self.nq, self.nv, self.nu, self.nbody = int(model.nq), int(model.nv), int(model.nu), int(model.nbody)
        self.timestep = float(model.opt.timestep)
        self.init_qpos = tuple(float(v) for v in model.qpos0)
        self.init_qvel = (0.0,) * self.nv
        self.ctrl_low = tuple(float(v) for v in model.actuator_ctrlrange[:, 0])
        self.ctrl_high = tuple(float(v) for v in model.actuator_ctrlrange[:, 1])

    def __eq__(self, other):
        return isinstance(other, ModelInfo) and vars(self) == vars(other)

    def __hash__(self):
        return hash(tuple(sorted((k, v) for k, v in vars(self).items())))

    def __repr__(self):
        return f"ModelInfo(nq={self.nq}, nv={self.nv}, nu={self.nu}, nbody={self.nbody}, timestep={self.timestep})"


class Task(Protocol):
    """A Gymnasium MuJoCo task without its physics (see the module docstring)."""

    env_id: ClassVar[str]  # Gymnasium's id, "Hopper-v5"
    fields: ClassVar[tuple[str, ...]]  # the mjData fields the task reads
    metric_names: ClassVar[tuple[str, ...]]  # the keys of reward()'s metrics: Gymnasium's info numbers
    rne_post: ClassVar[bool]  # whether it reads what mj_rnePostConstraint computes (cfrc_ext)
    xml_file: str
    frame_skip: int
    model: ModelInfo

    @property
    def dt(self) -> float: ...

    def observation(self, xp, d: Fields): ...

    def reward(self, xp, before: Fields, after: Fields, action) -> tuple[Any, dict[str, Any]]: ...

    def terminated(self, xp, after: Fields): ...

    def reset_draws(self) -> dict[str, tuple[str, tuple[int, ...]]]: ...

    def reset_state(self, xp, draws: Fields) -> tuple[Any, Any]: ...


def assets_dir() -> pathlib.Path:
    """Gymnasium's folder of MuJoCo models (found without importing Gymnasium's MuJoCo envs)."""
    import importlib.util

    spec = importlib.util.find_spec("gymnasium")
    if spec is None or spec.origin is None:
        raise ImportError("the MuJoCo tasks take their models from Gymnasium: pip install 'gymnasium[mujoco]'")
    return pathlib.Path(spec.origin).parent / "envs" / "mujoco" / "assets"


def model_path(xml_file: str) -> pathlib.Path:
    """Gymnasium's ``expand_model_path``: an absolute path as it is, a bare name in Gymnasium's assets."""
    path = pathlib.Path(xml_file) if xml_file.startswith(("/", ".", "~")) else assets_dir() / xml_file
    path = path.expanduser()
    if not path.is_file():
        raise ValueError(f"xml_file {xml_file!r}: no such model file ({path})")
    return path


def file_hash(path: pathlib.Path) -> str:
    """``sha256:<hex>`` of a model file, for run records."""
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


def load_model(xml_file: str):
    """The ``MjModel`` of ``xml_file`` (``model_path``), compiled as Gymnasium's ``MujocoEnv`` compiles it."""
    import mujoco

    return mujoco.MjModel.from_xml_path(str(model_path(xml_file)))


def body_id(model, name: str | int) -> int:
    """The id of body ``name`` (an int is taken as an id), ``ValueError`` naming the bodies otherwise."""
    import mujoco

    if isinstance(name, int) and not isinstance(name, bool):
        if not 0 <= name < model.nbody:
            raise ValueError(f"body id {name} out of range: the model has {model.nbody} bodies")
        return name
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        bodies = [model.body(b).name for b in range(model.nbody)]
        raise ValueError(f"the model has no body {name!r}; its bodies: {', '.join(bodies)}")
    return int(i)


def uniform(xp, u, low: float, high: float):
    """numpy's ``Generator.uniform(low, high)`` of the ``U[0, 1)`` draw ``u``: ``low + (high - low) u``."""
    return low + (high - low) * u


def in_open(xp, x, bounds: tuple[float, float]):
    """``low < x < high`` elementwise (Gymnasium's healthy checks of Hopper, Walker2d, Humanoid)."""
    return (bounds[0] < x) & (x < bounds[1])


def control_cost(xp, weight: float, action):
    """``weight · Σ action²`` over the last axis, in the action's own precision, as Gymnasium computes it."""
    return weight * xp.sum(xp.square(action), axis=-1)


def first_accepted(xp, candidates, accepted):
    """The first of ``candidates [..., K, w]`` whose ``accepted [..., K]`` is true (the last where none is).

    Gymnasium draws a reset's target (Reacher) or object (Pusher) again until
    it lies in its region; the first accepted of ``K`` iid candidates has that
    distribution but for the chance that none is accepted (below 1e-13 at the
    ``K`` the tasks use).
    """
    k = accepted.shape[-1]
    index = xp.where(xp.any(accepted, axis=-1), xp.argmax(accepted, axis=-1), k - 1)
    return xp.take_along_axis(candidates, index[..., None, None], axis=-2)[..., 0, :]


def check_range(name: str, value) -> tuple[float, float]:
    """A ``(low, high)`` option as floats, ``ValueError`` unless ``low < high`` (infinities allowed)."""
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) of numbers, got {value!r}") from None
    if math.isnan(low) or math.isnan(high) or not low < high:
        raise ValueError(f"{name} must have low < high, got {value!r}")
    return low, high


def check_options(cls, options: dict) -> dict:
    """``options`` checked against the task's keyword arguments (its dataclass fields but ``model``):
    unknown names, wrong types and out-of-range values raise ``ValueError`` saying what is allowed."""
    known = {f.name: f for f in dataclasses.fields(cls) if not f.kw_only}  # kw-only: read off the model
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"{cls.env_id} has no option(s) {', '.join(unknown)}; its options: {', '.join(known)}")
    out = {}
    for name, value in options.items():
        default = known[name].default
        if name == "main_body":  # a body's id or name (Ant)
            if isinstance(value, bool) or not isinstance(value, (int, str)):
                raise ValueError(f"{cls.env_id} option main_body must be a body id or name, got {value!r}")
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{cls.env_id} option {name} must be true or false, got {value!r}")
        elif isinstance(default, int) and not isinstance(default, bool):
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{cls.env_id} option {name} must be a positive integer, got {value!r}")
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{cls.env_id} option {name} must be a finite number, got {value!r}")
            if name.endswith(("_weight", "noise_scale")) and value < 0:
                raise ValueError(f"{cls.env_id} option {name} must be >= 0, got {value!r}")
            value = float(value)
        elif isinstance(default, tuple):
            value = check_range(f"{cls.env_id} option {name}", value)
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise ValueError(f"{cls.env_id} option {name} must be a string, got {value!r}")
            if name == "xml_file":
                model_path(value)
        out[name] = value
    return out


def make_task(cls, **options):
    """``cls`` with Gymnasium's defaults but ``options`` (``check_options``), bound to its model."""
    options = check_options(cls, options)
    xml = options.get("xml_file", next(f.default for f in dataclasses.fields(cls) if f.name == "xml_file"))
    model = load_model(xml)
    return cls(model=ModelInfo(model), **options).bind(model)


def as_array(xp, values, like):
    """A tuple of model constants as an array of ``like``'s dtype."""
    return xp.asarray(np.asarray(values), dtype=like.dtype)


@dataclasses.dataclass(frozen=True)
class GymTask:
    """What every task's dataclass shares: its model's constants (``model``) and the uniform reset of most.

    Subclasses declare Gymnasium's keyword arguments as fields (with its
    defaults) and ``bind`` the model's ids they need.
    """

    env_id: ClassVar[str] = ""
    fields: ClassVar[tuple[str, ...]] = ("qpos", "qvel")
    metric_names: ClassVar[tuple[str, ...]] = ()
    rne_post: ClassVar[bool] = False
    model: ModelInfo | None = dataclasses.field(default=None, kw_only=True)

    def bind(self, model) -> "GymTask":
        """This task with the constants it reads off ``model`` besides ``ModelInfo`` (ids, masses)."""
        return self

    @property
    def dt(self) -> float:
        """Seconds per env step: ``timestep · frame_skip`` (Gymnasium's ``dt``)."""
        return self.model.timestep * self.frame_skip

    def observation_size(self, model=None) -> int:
        """The observation's width (from a zero state of the model's sizes; ``model`` the task's
        ``MjModel`` where it is at hand, else loaded)."""
        return int(np.shape(self.observation(np, zero_fields(self, model)))[-1])

    def terminated(self, xp, after: Fields):
        """Never (the time limit alone ends an episode) unless the task says otherwise."""
        return xp.zeros(after["qpos"].shape[:-1], dtype=bool)

    def reset_draws(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        """The draws one reset takes: ``{name: ("uniform" | "normal", shape)}``; default U(±scale) on both."""
        return {"qpos": ("uniform", (self.model.nq,)), "qvel": ("uniform", (self.model.nv,))}

    def reset_state(self, xp, draws: Fields):
        """``(qpos, qvel)``: ``init_qpos + U(±reset_noise_scale)``, ``init_qvel + U(±reset_noise_scale)``."""
        s = self.reset_noise_scale
        qpos = as_array(xp, self.model.init_qpos, draws["qpos"]) + uniform(xp, draws["qpos"], -s, s)
        qvel = as_array(xp, self.model.init_qvel, draws["qvel"]) + uniform(xp, draws["qvel"], -s, s)
        return qpos, qvel

    def normal_velocity_reset(self, xp, draws: Fields):
        """``(qpos, qvel)``: ``init_qpos + U(±s)``, ``init_qvel + s · N`` (HalfCheetah, Ant, InvertedDoublePendulum)."""
        s = self.reset_noise_scale
        qpos = as_array(xp, self.model.init_qpos, draws["qpos"]) + uniform(xp, draws["qpos"], -s, s)
        qvel = as_array(xp, self.model.init_qvel, draws["qvel"]) + s * draws["qvel"]
        return qpos, qvel



def zero_fields(task, model=None) -> dict[str, np.ndarray]:
    """Every field ``task`` reads, zero, at its model's sizes (for shapes)."""
    import mujoco

    model = load_model(task.xml_file) if model is None else model
    data = mujoco.MjData(model)
    return {name: np.zeros_like(np.asarray(getattr(data, name), np.float64)) for name in task.fields}


__all__ = ["Fields", "GymTask", "ModelInfo", "Task", "as_array", "assets_dir", "body_id", "check_options", "check_range",
           "control_cost", "file_hash", "first_accepted", "in_open", "load_model", "make_task", "model_path",
           "uniform", "zero_fields"]
