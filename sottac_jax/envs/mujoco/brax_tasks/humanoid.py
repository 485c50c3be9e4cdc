"""brax's ``humanoid`` on brax's model (``assets/humanoid.xml``): run in +x and stay upright."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from sottac_jax.envs.mujoco.brax_tasks.kinematics import point_velocity, uniform_between
from sottac_jax.envs.mujoco.brax_tasks.model import body_id, free_quat_address, read_init_qpos

# brax's humanoid on the mjx backend overrides these MuJoCo options (brax/envs/humanoid.py).
_HUMANOID_MJX_OPTIONS = (("solver", "mjSOL_NEWTON"), ("disableflags", "mjDSBL_EULERDAMP"), ("iterations", 1),
                         ("ls_iterations", 4))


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
                   init_qpos=read_init_qpos(model), torso_body=body_id(model, "torso"), free_quat_adr=free_quat_address(model),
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
        vel, ang = point_velocity(xp, d["cvel"][..., 1:, :], d["subtree_com"], np.asarray(self.body_rootid), xipos)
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
        qpos = xp.asarray(self.init_qpos, dtype=u["qpos"].dtype) + uniform_between(xp, u["qpos"], -s, s)
        a = self.free_quat_adr
        quat = qpos[..., a:a + 4]
        quat = quat / xp.linalg.norm(quat, axis=-1, keepdims=True)
        qpos = xp.concatenate([qpos[..., :a], quat, qpos[..., a + 4:]], axis=-1)
        return qpos, uniform_between(xp, u["qvel"], -s, s)

    def jax_reset_uniforms(self, key) -> dict[str, Any]:
        """The draws brax's ``reset(key)`` takes, from its own splits of the raw ``uint32[2]`` key."""
        import jax

        _, k_qpos, k_qvel = jax.random.split(key, 3)
        return {"qpos": jax.random.uniform(k_qpos, (self.nq,)), "qvel": jax.random.uniform(k_qvel, (self.nv,))}
