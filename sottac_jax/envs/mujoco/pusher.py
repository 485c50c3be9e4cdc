"""Gymnasium's Pusher-v5: a seven-joint arm pushing a cylinder to a goal (100-step episodes)."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask, as_array, body_id, first_accepted, uniform

OBJECT_CANDIDATES = 32  # P(32 rejections) < 0.38^32 < 1e-13


@dataclasses.dataclass(frozen=True)
class Pusher(GymTask):
    """pusher_v5.xml (Euler, dt 0.01 × 5; action ±2). Observation (23): ``qpos[:7]``, ``qvel[:7]``,
    the ``xpos`` of the bodies ``tips_arm``, ``object`` and ``goal``.

    Reward ``−w_d |object − goal| − w_c Σa² − w_n |object − tips_arm|``; no
    termination. Reset: the arm at ``qpos0``, the object uniform in ``[−0.3,
    0] × [−0.2, 0.2]`` outside 0.17 of the goal (Gymnasium draws until it is),
    the goal at the origin, arm velocities ``U(±0.005)``, object and goal at rest.
    """

    env_id = "Pusher-v5"
    fields = ("qpos", "qvel", "xpos")
    metric_names = ("reward_dist", "reward_ctrl", "reward_near")

    xml_file: str = "pusher_v5.xml"
    frame_skip: int = 5
    reward_near_weight: float = 0.5
    reward_dist_weight: float = 1.0
    reward_control_weight: float = 0.1
    tips_arm: int = dataclasses.field(default=-1, kw_only=True)
    object: int = dataclasses.field(default=-1, kw_only=True)
    goal: int = dataclasses.field(default=-1, kw_only=True)

    def bind(self, model):
        return dataclasses.replace(self, tips_arm=body_id(model, "tips_arm"), object=body_id(model, "object"),
                                   goal=body_id(model, "goal"))

    def observation(self, xp, d):
        xpos = d["xpos"]
        return xp.concatenate([d["qpos"][..., :7], d["qvel"][..., :7], xpos[..., self.tips_arm, :],
                               xpos[..., self.object, :], xpos[..., self.goal, :]], axis=-1)

    def reward(self, xp, before, after, action):
        xpos = after["xpos"]
        near = -xp.linalg.norm(xpos[..., self.object, :] - xpos[..., self.tips_arm, :], axis=-1)
        near = near * self.reward_near_weight
        dist = -xp.linalg.norm(xpos[..., self.object, :] - xpos[..., self.goal, :], axis=-1) * self.reward_dist_weight
        ctrl = -xp.sum(xp.square(action), axis=-1) * self.reward_control_weight
        return dist + ctrl + near, {"reward_dist": dist, "reward_ctrl": ctrl, "reward_near": near}

    def reset_draws(self):
        return {"qvel": ("uniform", (self.model.nv,)), "object": ("uniform", (OBJECT_CANDIDATES, 2))}

    def reset_state(self, xp, draws):
        u = draws["object"]
        candidates = xp.stack([uniform(xp, u[..., 0], -0.3, 0.0), uniform(xp, u[..., 1], -0.2, 0.2)], axis=-1)
        cylinder = first_accepted(xp, candidates, xp.linalg.norm(candidates, axis=-1) > 0.17)
        init = as_array(xp, self.model.init_qpos, u)
        arm = xp.broadcast_to(init[:-4], cylinder.shape[:-1] + init[:-4].shape)
        qpos = xp.concatenate([arm, cylinder, xp.zeros_like(cylinder)], axis=-1)
        qvel = as_array(xp, self.model.init_qvel, draws["qvel"]) + uniform(xp, draws["qvel"], -0.005, 0.005)
        qvel = xp.concatenate([qvel[..., :-4], xp.zeros_like(qvel[..., -4:])], axis=-1)
        return qpos, qvel
