"""brax's MuJoCo tasks (observation, reward terms, termination, reset noise) written once, for any physics.

The physics (MJX through brax, or MuJoCo's C library) and the task are apart:
a task is a frozen spec resolved once from the ``mujoco.MjModel`` by name, and
pure functions of physics-data fields, array-library-generic (``xp`` is
``numpy`` or ``jax.numpy``) as ``sottac_jax.training.episodes`` is. Every
input is a field that both ``mujoco.MjData`` and ``mjx.Data`` carry, under the
same name (``task.fields`` lists them; ``fields(task, data)`` takes them from
any object that has them as attributes), with any leading batch shape
``[...]``: ``qpos [..., nq]``, ``xpos [..., nbody, 3]``, ``ximat
[..., nbody, 9]`` (``MjData``) or ``[..., nbody, 3, 3]`` (``mjx.Data``), ...

They reproduce brax 0.14's ``envs/reacher.py`` and ``envs/humanoid.py`` on the
``mjx`` backend as this project makes them (``sottac_jax.envs``), quirks
included; ``tests/test_tasks.py`` checks them against brax's own ``step`` and
``reset``. What a physics backend must give them, as brax does:

- brax's model (``load_model``): the MJCF with every joint-less body fused
  into its parent, and the humanoid's solver options;
- the data as ``mj_step`` (``mjx.step``) leaves it after the last of the
  ``n_frames`` substeps, with ``ctrl = task.ctrl(action)`` held through them:
  ``qpos``/``qvel`` integrated, but ``xpos``, ``xquat``, ``xipos``,
  ``ximat``, ``subtree_com``, ``cvel`` and ``qfrc_actuator`` from the forward
  pass at the start of that substep (no ``mj_forward`` after the step: it
  moves reacher's observation by ~0.4 and humanoid's by ~1); at a reset,
  ``mj_forward`` of ``reset_noise``'s ``qpos, qvel`` with ``ctrl = 0``;
- no contact forces: neither task reads ``cfrc_ext`` (brax's humanoid leaves
  the external contact forces out of its observation), so
  ``mj_rnePostConstraint`` is not needed; its "com inertia" and "com
  velocity" are brax's own (from ``xipos``, ``ximat``, the body masses and
  inertias, ``cvel``), not MuJoCo's ``cinert``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import pathlib
from typing import Any, Mapping

import numpy as np

# brax's humanoid on the mjx backend overrides these MuJoCo options (brax/envs/humanoid.py).
_HUMANOID_MJX_OPTIONS = (("solver", "mjSOL_NEWTON"), ("disableflags", "mjDSBL_EULERDAMP"), ("iterations", 1),
                         ("ls_iterations", 4))


def model_path(name: str) -> pathlib.Path:
    """brax's MJCF file of the task ``name`` (found without importing brax)."""
    spec = importlib.util.find_spec("brax")
    if spec is None or spec.origin is None:
        raise ImportError("brax's MuJoCo tasks need the brax package: pip install brax")
    path = pathlib.Path(spec.origin).parent / "envs" / "assets" / f"{name}.xml"
    if not path.exists():
        raise ValueError(f"brax has no model {path.name} for task {name!r}; tasks: {', '.join(TASKS)}")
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


def _custom_numeric(model, name: str):
    import mujoco

    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0:
        return None
    adr, size = model.numeric_adr[i], model.numeric_size[i]
    return tuple(float(v) for v in model.numeric_data[adr:adr + size])


def _init_qpos(model) -> tuple[float, ...]:
    """brax's ``sys.init_q``: the custom numeric ``init_qpos`` where the MJCF has one, ``qpos0`` otherwise."""
    custom = _custom_numeric(model, "init_qpos")
    if custom is not None and len(custom) != model.nq:
        raise ValueError(f"init_qpos has length {len(custom)}, the model's nq is {model.nq}")
    return custom if custom is not None else tuple(float(v) for v in model.qpos0)


def _body(model, name: str) -> int:
    import mujoco

    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        bodies = [model.body(b).name for b in range(model.nbody)]
        raise ValueError(f"the model has no body {name!r}; its bodies: {', '.join(bodies)}")
    return int(i)


def _free_quat_adr(model) -> int:
    import mujoco

    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if len(free) != 1:
        raise ValueError(f"expected one free joint, the model has {len(free)}")
    return int(model.jnt_qposadr[free[0]]) + 3


def _rotate(xp, v, q):
    """``v [..., 3]`` rotated by the unit quaternion ``q [..., 4]`` (w, x, y, z), as ``brax.math.rotate``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def _point_velocity(xp, cvel, subtree_com, rootid, point):
    """Linear velocity of ``point [..., n, 3]`` fixed to bodies whose ``cvel [..., n, 6]`` (MuJoCo's
    ``[angular, linear]`` at the subtree com of each body's root) is given; brax's ``xd``."""
    ang, vel = cvel[..., :3], cvel[..., 3:]
    return vel + xp.cross(ang, point - subtree_com[..., rootid, :]), ang


def _safe_norm(xp, x):
    """``brax.math.safe_norm`` over the last axis: 0 where every entry is within 1e-8 of 0."""
    is_zero = xp.all(xp.abs(x) <= 1e-8, axis=-1, keepdims=True)
    return xp.linalg.norm(x + is_zero, axis=-1) * (1.0 - is_zero[..., 0])


def _uniform(xp, u, low: float, high: float):
    """``jax.random.uniform``'s map of ``u ~ U[0, 1)`` onto ``[low, high)``."""
    return xp.maximum(low, u * (high - low) + low)


@dataclasses.dataclass(frozen=True)
class Reacher:
    """brax's ``reacher`` (``n_frames`` 2, dt 0.02): a two-joint arm, a target in a disk of radius 0.2.

    Observation ``[..., 11]``: cos and sin of the two arm angles, the target's
    ``qpos``, the planar velocity of the fingertip, 0.11 from the second link's
    origin (the velocity's offset taken along the world x axis rather than the
    link's, as brax writes it), and ``tip - target``. Reward:
    ``-safe_norm(tip - target) - |action|²``; no termination.
    """

    name = "reacher"
    fields = ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com")
    metric_names = ("reward_dist", "reward_ctrl")

    n_frames: int
    timestep: float
    nq: int
    nv: int
    init_qpos: tuple[float, ...]
    arm_body: int  # the body whose frame carries the fingertip (body1)
    tip_velocity_root: int  # body_rootid of arm_body
    target_body: int
    tip_offset: tuple[float, float, float] = (0.11, 0.0, 0.0)
    qpos_noise: float = 0.1
    qvel_noise: float = 0.005
    target_radius: float = 0.2
    ctrl_cost_weight: float = 1.0
    mjx_options: tuple = ()

    @classmethod
    def from_model(cls, model) -> "Reacher":
        arm = _body(model, "body1")
        return cls(n_frames=2, timestep=float(model.opt.timestep), nq=int(model.nq), nv=int(model.nv),
                   init_qpos=_init_qpos(model), arm_body=arm, tip_velocity_root=int(model.body_rootid[arm]),
                   target_body=_body(model, "target"))

    @property
    def dt(self) -> float:
        return self.timestep * self.n_frames

    def ctrl(self, xp, action):
        """The controls brax sets for ``action [..., 2]`` (itself: MuJoCo clamps them to ``[-1, 1]``)."""
        return action

    def observation(self, xp, d: Mapping[str, Any]):
        """``[..., 11]`` from ``qpos``, ``qvel``... (``task.fields``) after a step or a reset."""
        qpos = d["qpos"]
        arm_pos = d["xpos"][..., self.arm_body, :]
        offset = xp.broadcast_to(xp.asarray(self.tip_offset, dtype=arm_pos.dtype), arm_pos.shape)
        arm_vel, arm_ang = _point_velocity(xp, d["cvel"][..., self.arm_body, :], d["subtree_com"],
                                           self.tip_velocity_root, arm_pos)
        tip_vel = arm_vel + xp.cross(arm_ang, offset)
        return xp.concatenate([xp.cos(qpos[..., :2]), xp.sin(qpos[..., :2]), qpos[..., 2:], tip_vel[..., :2],
                               self._tip_to_target(xp, d)], axis=-1)

    def _tip_to_target(self, xp, d):
        arm_pos, arm_quat = d["xpos"][..., self.arm_body, :], d["xquat"][..., self.arm_body, :]
        offset = xp.broadcast_to(xp.asarray(self.tip_offset, dtype=arm_pos.dtype), arm_pos.shape)
        return arm_pos + _rotate(xp, offset, arm_quat) - d["xpos"][..., self.target_body, :]

    def reward(self, xp, before: Mapping[str, Any], after: Mapping[str, Any], action):
        """``(reward [...], {reward_dist, reward_ctrl})``: ``-|tip - target| - |action|²``."""
        del before
        reward_dist = -_safe_norm(xp, self._tip_to_target(xp, after))
        reward_ctrl = -self.ctrl_cost_weight * xp.sum(xp.square(action), axis=-1)
        return reward_dist + reward_ctrl, {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl}

    def terminated(self, xp, after: Mapping[str, Any]):
        """Never: only the time limit (50 steps here) ends an episode."""
        return xp.zeros(after["qpos"].shape[:-1], dtype=bool)

    def reset_uniform_shapes(self) -> dict[str, tuple[int, ...]]:
        """The ``U[0, 1)`` draws one reset takes (a batch of resets prepends its shape)."""
        return {"qpos": (self.nq,), "qvel": (self.nv,), "dist": (), "angle": ()}

    def reset_noise(self, xp, u: Mapping[str, Any]):
        """``(qpos, qvel)`` of a reset from the draws ``u`` (``reset_uniform_shapes``): arm angles
        ``init ± 0.1``, arm velocities ``± 0.005``, target uniform in angle and radius within 0.2, at rest."""
        qpos = xp.asarray(self.init_qpos, dtype=u["qpos"].dtype) + _uniform(xp, u["qpos"], -self.qpos_noise,
                                                                             self.qpos_noise)
        qvel = _uniform(xp, u["qvel"], -self.qvel_noise, self.qvel_noise)
        dist = self.target_radius * u["dist"]
        angle = math.pi * 2.0 * u["angle"]
        target = xp.stack([dist * xp.cos(angle), dist * xp.sin(angle)], axis=-1)
        qpos = xp.concatenate([qpos[..., :2], target], axis=-1)
        qvel = xp.concatenate([qvel[..., :2], xp.zeros_like(qvel[..., 2:])], axis=-1)
        return qpos, qvel

    def jax_reset_uniforms(self, key) -> dict[str, Any]:
        """The draws brax's ``reset(key)`` takes, from its own splits of the raw ``uint32[2]`` key."""
        import jax

        key, k_qpos, k_qvel = jax.random.split(key, 3)
        _, k_dist, k_angle = jax.random.split(key, 3)
        return {"qpos": jax.random.uniform(k_qpos, (self.nq,)), "qvel": jax.random.uniform(k_qvel, (self.nv,)),
                "dist": jax.random.uniform(k_dist), "angle": jax.random.uniform(k_angle)}


@dataclasses.dataclass(frozen=True)
class Humanoid:
    """brax's ``humanoid`` (``n_frames`` 5, dt 0.015): run in +x, stay upright.

    Observation ``[..., 22 + 23 + 11·10 + 11·6 + 23 = 244]``: ``qpos[2:]``,
    ``qvel``, per body (world excluded) brax's inertia about the whole body's
    com (the 3×3 matrix flattened, then the mass), its com velocity (linear
    velocity of the body's com times mass / total mass, then the angular
    velocity) and ``qfrc_actuator``. The com is ``Σ m_b xipos_b / Σ m_b``.
    Reward: ``1.25 · Δcom_x / dt + 5 - 0.1 |ctrl|²`` (``ctrl`` the action
    scaled to the control range ±0.4); terminated when the torso's z leaves
    ``[1.0, 2.0]``; the reset adds ``U(±0.01)`` to every ``qpos`` (the free
    joint's quaternion included, then normalised) and draws every ``qvel``
    in ``U(±0.01)``.
    """

    name = "humanoid"
    fields = ("qpos", "qvel", "xpos", "xipos", "ximat", "cvel", "subtree_com", "qfrc_actuator")
    metric_names = ("forward_reward", "reward_linvel", "reward_quadctrl", "reward_alive", "x_position", "y_position",
                    "distance_from_origin", "x_velocity", "y_velocity")

    n_frames: int
    timestep: float
    nq: int
    nv: int
    init_qpos: tuple[float, ...]
    torso_body: int
    free_quat_adr: int  # qpos address of the root free joint's quaternion
    body_mass: tuple[float, ...]  # bodies 1.. (brax's links)
    body_inertia: tuple[tuple[float, float, float], ...]  # principal inertias, bodies 1..
    body_rootid: tuple[int, ...]  # bodies 1..
    ctrl_low: tuple[float, ...]
    ctrl_high: tuple[float, ...]
    forward_reward_weight: float = 1.25
    ctrl_cost_weight: float = 0.1
    healthy_reward: float = 5.0
    healthy_z_range: tuple[float, float] = (1.0, 2.0)
    reset_noise_scale: float = 1e-2
    mjx_options: tuple = _HUMANOID_MJX_OPTIONS

    @classmethod
    def from_model(cls, model) -> "Humanoid":
        return cls(n_frames=5, timestep=float(model.opt.timestep), nq=int(model.nq), nv=int(model.nv),
                   init_qpos=_init_qpos(model), torso_body=_body(model, "torso"), free_quat_adr=_free_quat_adr(model),
                   body_mass=tuple(float(m) for m in model.body_mass[1:]),
                   body_inertia=tuple(tuple(float(v) for v in i) for i in model.body_inertia[1:]),
                   body_rootid=tuple(int(r) for r in model.body_rootid[1:]),
                   ctrl_low=tuple(float(v) for v in model.actuator_ctrlrange[:, 0]),
                   ctrl_high=tuple(float(v) for v in model.actuator_ctrlrange[:, 1]))

    @property
    def dt(self) -> float:
        return self.timestep * self.n_frames

    def ctrl(self, xp, action):
        """``action [..., 17]`` in ``[-1, 1]`` mapped affinely onto the control range."""
        low = xp.asarray(self.ctrl_low, dtype=action.dtype)
        high = xp.asarray(self.ctrl_high, dtype=action.dtype)
        return (action + 1) * (high - low) * 0.5 + low

    def _com(self, xp, d):
        """``(com [..., 3], mass [nb], xipos [..., nb, 3])`` over the bodies 1.."""
        xipos = d["xipos"][..., 1:, :]
        mass = xp.asarray(self.body_mass, dtype=xipos.dtype)
        return xp.sum(mass[:, None] * xipos, axis=-2) / xp.sum(mass), mass, xipos

    def observation(self, xp, d: Mapping[str, Any]):
        """``[..., 244]`` from ``qpos``, ``qvel``... (``task.fields``) after a step or a reset."""
        com, mass, xipos = self._com(xp, d)
        ximat = d["ximat"]  # MjData's [..., nbody, 9] or mjx.Data's [..., nbody, 3, 3]
        rot = (xp.reshape(ximat, ximat.shape[:-1] + (3, 3)) if ximat.shape[-1] == 9 else ximat)[..., 1:, :, :]
        inertia = xp.asarray(self.body_inertia, dtype=xipos.dtype)
        # rot·diag(I)·rotᵀ + m (|p|² 1 - p pᵀ): brax's Transform(p, rot).do(Inertia), p from the com
        p = xipos - com[..., None, :]
        eye = xp.eye(3, dtype=xipos.dtype)
        parallel = xp.sum(p * p, axis=-1)[..., None, None] * eye - p[..., :, None] * p[..., None, :]
        i = xp.matmul(rot * inertia[:, None, :], xp.swapaxes(rot, -1, -2)) + mass[:, None, None] * parallel
        n = mass.shape[0]
        com_inertia = xp.concatenate([xp.reshape(i, i.shape[:-2] + (9,)),
                                      xp.broadcast_to(mass[:, None], i.shape[:-3] + (n, 1))], axis=-1)
        vel, ang = _point_velocity(xp, d["cvel"][..., 1:, :], d["subtree_com"], np.asarray(self.body_rootid), xipos)
        com_velocity = xp.concatenate([mass[:, None] * vel / xp.sum(mass), ang], axis=-1)
        lead = d["qpos"].shape[:-1]
        return xp.concatenate([d["qpos"][..., 2:], d["qvel"], xp.reshape(com_inertia, lead + (-1,)),
                               xp.reshape(com_velocity, lead + (-1,)), d["qfrc_actuator"]], axis=-1)

    def _healthy(self, xp, d):
        z = d["xpos"][..., self.torso_body, 2]
        low, high = self.healthy_z_range
        return (z >= low) & (z <= high)

    def reward(self, xp, before: Mapping[str, Any], after: Mapping[str, Any], action):
        """``(reward [...], metrics)``: forward velocity of the com, alive bonus, control cost (brax's metrics)."""
        ctrl = self.ctrl(xp, action)
        com_before, _, _ = self._com(xp, before)
        com_after, _, _ = self._com(xp, after)
        velocity = (com_after - com_before) / self.dt
        forward_reward = self.forward_reward_weight * velocity[..., 0]
        ctrl_cost = self.ctrl_cost_weight * xp.sum(xp.square(ctrl), axis=-1)
        # brax terminates when unhealthy, so the alive bonus is paid on every step, the last included
        alive = xp.full(forward_reward.shape, self.healthy_reward, dtype=forward_reward.dtype)
        metrics = {"forward_reward": forward_reward, "reward_linvel": forward_reward, "reward_quadctrl": -ctrl_cost,
                   "reward_alive": alive, "x_position": com_after[..., 0], "y_position": com_after[..., 1],
                   "distance_from_origin": xp.linalg.norm(com_after, axis=-1), "x_velocity": velocity[..., 0],
                   "y_velocity": velocity[..., 1]}
        return forward_reward + alive - ctrl_cost, metrics

    def terminated(self, xp, after: Mapping[str, Any]):
        """The torso's z (its body origin, ``xpos``) outside ``healthy_z_range``."""
        return ~self._healthy(xp, after)

    def reset_uniform_shapes(self) -> dict[str, tuple[int, ...]]:
        """The ``U[0, 1)`` draws one reset takes (a batch of resets prepends its shape)."""
        return {"qpos": (self.nq,), "qvel": (self.nv,)}

    def reset_noise(self, xp, u: Mapping[str, Any]):
        """``(qpos, qvel)`` of a reset: ``init_qpos + U(±0.01)``, ``U(±0.01)``, the free joint's
        quaternion then normalised.

        brax adds the noise to the quaternion too; ``mjx.forward`` normalises it
        in ``qpos`` (brax's reset state and observation hold the normalised one),
        MuJoCo's C ``mj_forward`` does not: normalised here, both physics start
        from the same state.
        """
        s = self.reset_noise_scale
        qpos = xp.asarray(self.init_qpos, dtype=u["qpos"].dtype) + _uniform(xp, u["qpos"], -s, s)
        a = self.free_quat_adr
        quat = qpos[..., a:a + 4]
        quat = quat / xp.linalg.norm(quat, axis=-1, keepdims=True)
        qpos = xp.concatenate([qpos[..., :a], quat, qpos[..., a + 4:]], axis=-1)
        return qpos, _uniform(xp, u["qvel"], -s, s)

    def jax_reset_uniforms(self, key) -> dict[str, Any]:
        """The draws brax's ``reset(key)`` takes, from its own splits of the raw ``uint32[2]`` key."""
        import jax

        _, k_qpos, k_qvel = jax.random.split(key, 3)
        return {"qpos": jax.random.uniform(k_qpos, (self.nq,)), "qvel": jax.random.uniform(k_qvel, (self.nv,))}


TASKS = {"reacher": Reacher, "humanoid": Humanoid}

__all__ = ["TASKS", "Humanoid", "Reacher", "fields", "load_model", "model_path", "set_mjx_options", "truncated"]
