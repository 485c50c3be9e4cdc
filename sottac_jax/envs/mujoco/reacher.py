"""Gymnasium's Reacher-v5: a two-joint arm reaching for a target in the plane (50-step episodes)."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask, as_array, body_id, first_accepted, uniform

TARGET_CANDIDATES = 24  # P(24 rejections) = (1 − π/4)^24 < 1e-15


@dataclasses.dataclass(frozen=True)
class Reacher(GymTask):
    """reacher.xml (RK4, dt 0.01 × 2). Observation (10): ``cos``, ``sin`` of the arm angles, the
    target's ``qpos[2:]``, the arm's ``qvel[:2]``, ``(fingertip − target)[:2]`` (bodies' ``xpos``).

    Reward ``−w_d |fingertip − target| − w_c Σa²``; no termination. Reset: arm
    ``qpos0 + U(±0.1)``, target uniform in the disk of radius 0.2 (Gymnasium
    draws ``U(±0.2)²`` until inside), arm velocities ``U(±0.005)``, target at rest.
    """

    env_id = "Reacher-v5"
    fields = ("qpos", "qvel", "xpos")
    metric_names = ("reward_dist", "reward_ctrl")

    xml_file: str = "reacher.xml"
    frame_skip: int = 2
    reward_dist_weight: float = 1.0
    reward_control_weight: float = 1.0
    fingertip: int = dataclasses.field(default=-1, kw_only=True)
    target: int = dataclasses.field(default=-1, kw_only=True)

    def bind(self, model):
        return dataclasses.replace(self, fingertip=body_id(model, "fingertip"), target=body_id(model, "target"))

    def _to_target(self, xp, d):
        return d["xpos"][..., self.fingertip, :] - d["xpos"][..., self.target, :]

    def observation(self, xp, d):
        qpos = d["qpos"]
        return xp.concatenate([xp.cos(qpos[..., :2]), xp.sin(qpos[..., :2]), qpos[..., 2:], d["qvel"][..., :2],
                               self._to_target(xp, d)[..., :2]], axis=-1)

    def reward(self, xp, before, after, action):
        dist = -xp.linalg.norm(self._to_target(xp, after), axis=-1) * self.reward_dist_weight
        ctrl = -xp.sum(xp.square(action), axis=-1) * self.reward_control_weight
        return dist + ctrl, {"reward_dist": dist, "reward_ctrl": ctrl}

    def reset_draws(self):
        return {"qpos": ("uniform", (self.model.nq,)), "qvel": ("uniform", (self.model.nv,)),
                "goal": ("uniform", (TARGET_CANDIDATES, 2))}

    def reset_state(self, xp, draws):
        qpos = uniform(xp, draws["qpos"], -0.1, 0.1) + as_array(xp, self.model.init_qpos, draws["qpos"])
        goals = uniform(xp, draws["goal"], -0.2, 0.2)
        goal = first_accepted(xp, goals, xp.linalg.norm(goals, axis=-1) < 0.2)
        qpos = xp.concatenate([qpos[..., :-2], goal], axis=-1)
        qvel = as_array(xp, self.model.init_qvel, draws["qvel"]) + uniform(xp, draws["qvel"], -0.005, 0.005)
        qvel = xp.concatenate([qvel[..., :-2], xp.zeros_like(qvel[..., -2:])], axis=-1)
        return qpos, qvel
