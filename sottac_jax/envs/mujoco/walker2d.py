"""Gymnasium's Walker2d-v5: a planar biped, rewarded for forward speed while healthy."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import in_open
from sottac_jax.envs.mujoco.walking import PlanarWalker


@dataclasses.dataclass(frozen=True)
class Walker2d(PlanarWalker):
    """walker2d_v5.xml (RK4, dt 0.002 × 4; both feet friction 1.9). Observation ``qpos[1:]`` (8),
    ``clip(qvel, ±10)`` (9).

    Reward ``w_f Δqpos[0]/dt + healthy_reward·healthy − w_c Σa²``; healthy:
    ``qpos[1]`` (z) inside ``healthy_z_range`` and ``qpos[2]`` (angle) inside
    ``healthy_angle_range``, open intervals; terminated when unhealthy. Reset
    ``U(±reset_noise_scale)`` on qpos and qvel.
    """

    env_id = "Walker2d-v5"

    xml_file: str = "walker2d_v5.xml"
    frame_skip: int = 4
    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 1e-3
    healthy_reward: float = 1.0
    terminate_when_unhealthy: bool = True
    healthy_z_range: tuple[float, float] = (0.8, 2.0)
    healthy_angle_range: tuple[float, float] = (-1.0, 1.0)
    reset_noise_scale: float = 5e-3
    exclude_current_positions_from_observation: bool = True

    def healthy(self, xp, d):
        """Gymnasium's ``is_healthy`` (open intervals)."""
        return (in_open(xp, d["qpos"][..., 1], self.healthy_z_range)
                & in_open(xp, d["qpos"][..., 2], self.healthy_angle_range))
