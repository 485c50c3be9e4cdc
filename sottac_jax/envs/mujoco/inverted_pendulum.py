"""Gymnasium's InvertedPendulum-v5: balance a pole on a cart; +1 a step while it stands."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask


@dataclasses.dataclass(frozen=True)
class InvertedPendulum(GymTask):
    """inverted_pendulum.xml (RK4, dt 0.02 × 2; action ±3). Observation ``qpos, qvel`` (4).

    Terminated when the observation is not finite or ``|qpos[1]| > 0.2``;
    reward 1 unless terminated. Reset ``U(±reset_noise_scale)`` on qpos and qvel.
    """

    env_id = "InvertedPendulum-v5"
    metric_names = ("reward_survive",)

    xml_file: str = "inverted_pendulum.xml"
    frame_skip: int = 2
    reset_noise_scale: float = 0.01

    def observation(self, xp, d):
        return xp.concatenate([d["qpos"], d["qvel"]], axis=-1)

    def terminated(self, xp, after):
        obs = self.observation(xp, after)
        return ~xp.all(xp.isfinite(obs), axis=-1) | (xp.abs(obs[..., 1]) > 0.2)

    def reward(self, xp, before, after, action):
        survive = (~self.terminated(xp, after)).astype(after["qpos"].dtype)
        return survive, {"reward_survive": survive}
