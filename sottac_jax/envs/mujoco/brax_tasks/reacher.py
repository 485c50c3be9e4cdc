"""brax's ``reacher`` on brax's model (``assets/reacher.xml``): a two-joint arm reaching a target."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

from sottac_jax.envs.mujoco.brax_tasks.kinematics import point_velocity, rotate, safe_norm, uniform_between
from sottac_jax.envs.mujoco.brax_tasks.model import body_id, read_init_qpos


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
        arm = body_id(model, "body1")
        return cls(n_frames=2, timestep=float(model.opt.timestep), nq=int(model.nq), nv=int(model.nv),
                   init_qpos=read_init_qpos(model), arm_body=arm, tip_velocity_root=int(model.body_rootid[arm]),
                   target_body=body_id(model, "target"))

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
        arm_vel, arm_ang = point_velocity(xp, d["cvel"][..., self.arm_body, :], d["subtree_com"],
                                           self.tip_velocity_root, arm_pos)
        tip_vel = arm_vel + xp.cross(arm_ang, offset)
        return xp.concatenate([xp.cos(qpos[..., :2]), xp.sin(qpos[..., :2]), qpos[..., 2:], tip_vel[..., :2],
                               self._tip_to_target(xp, d)], axis=-1)

    def _tip_to_target(self, xp, d):
        arm_pos, arm_quat = d["xpos"][..., self.arm_body, :], d["xquat"][..., self.arm_body, :]
        offset = xp.broadcast_to(xp.asarray(self.tip_offset, dtype=arm_pos.dtype), arm_pos.shape)
        return arm_pos + rotate(xp, offset, arm_quat) - d["xpos"][..., self.target_body, :]

    def reward(self, xp, before: Mapping[str, Any], after: Mapping[str, Any], action):
        """``(reward [...], {reward_dist, reward_ctrl})``: ``-|tip - target| - |action|²``."""
        del before
        reward_dist = -safe_norm(xp, self._tip_to_target(xp, after))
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
        qpos = xp.asarray(self.init_qpos, dtype=u["qpos"].dtype) + uniform_between(xp, u["qpos"], -self.qpos_noise,
                                                                             self.qpos_noise)
        qvel = uniform_between(xp, u["qvel"], -self.qvel_noise, self.qvel_noise)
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
