"""Gymnasium's InvertedDoublePendulum-v5: balance two linked poles on a cart, the tip high."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask


@dataclasses.dataclass(frozen=True)
class InvertedDoublePendulum(GymTask):
    """inverted_double_pendulum.xml (RK4, dt 0.01 × 5). Observation (9): ``qpos[0]``, ``sin`` and
    ``cos`` of ``qpos[1:]``, ``clip(qvel, ±10)``, ``clip(qfrc_constraint, ±10)[:1]``.

    With ``(x, _, y)`` the tip's ``site_xpos[0]``: terminated when ``y <= 1``;
    reward ``healthy_reward·(not terminated) − (0.01 x² + (y − 2)²) − (1e-3
    qvel[1]² + 5e-3 qvel[2]²)``. Reset ``qpos0 + U(±s)``, ``s · N`` velocities.
    """

    env_id = "InvertedDoublePendulum-v5"
    fields = ("qpos", "qvel", "site_xpos", "qfrc_constraint")
    metric_names = ("reward_survive", "distance_penalty", "velocity_penalty")

    xml_file: str = "inverted_double_pendulum.xml"
    frame_skip: int = 5
    healthy_reward: float = 10.0
    reset_noise_scale: float = 0.1

    def observation(self, xp, d):
        qpos, qvel = d["qpos"], d["qvel"]
        return xp.concatenate([qpos[..., :1], xp.sin(qpos[..., 1:]), xp.cos(qpos[..., 1:]), xp.clip(qvel, -10, 10),
                               xp.clip(d["qfrc_constraint"], -10, 10)[..., :1]], axis=-1)

    def terminated(self, xp, after):
        return after["site_xpos"][..., 0, 2] <= 1

    def reward(self, xp, before, after, action):
        x, y = after["site_xpos"][..., 0, 0], after["site_xpos"][..., 0, 2]
        v1, v2 = after["qvel"][..., 1], after["qvel"][..., 2]
        dist = 0.01 * x**2 + (y - 2) ** 2
        vel = 1e-3 * v1**2 + 5e-3 * v2**2
        survive = self.healthy_reward * (~self.terminated(xp, after))
        return survive - dist - vel, {"reward_survive": survive, "distance_penalty": -dist, "velocity_penalty": -vel}

    def reset_draws(self):
        return {"qpos": ("uniform", (self.model.nq,)), "qvel": ("normal", (self.model.nv,))}

    def reset_state(self, xp, draws):
        return self.normal_velocity_reset(xp, draws)
