"""Gymnasium's Hopper-v5: a one-legged planar hopper, rewarded for forward speed while healthy."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import in_open
from sottac_jax.envs.mujoco.walking import PlanarWalker


@dataclasses.dataclass(frozen=True)
class Hopper(PlanarWalker):
    """hopper.xml (RK4, dt 0.002 × 4). Observation ``qpos[1:]`` (5), ``clip(qvel, ±10)`` (6).

    Reward ``w_f Δqpos[0]/dt + healthy_reward·healthy − w_c Σa²``; healthy:
    ``qpos[2:]`` and ``qvel`` inside ``healthy_state_range``, ``qpos[1]``
    (z) inside ``healthy_z_range`` and ``qpos[2]`` (angle) inside
    ``healthy_angle_range``, all open intervals; terminated when unhealthy.
    Reset ``U(±reset_noise_scale)`` on qpos and qvel.
    """

    env_id = "Hopper-v5"

    xml_file: str = "hopper.xml"
    frame_skip: int = 4
    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 1e-3
    healthy_reward: float = 1.0
    terminate_when_unhealthy: bool = True
    healthy_state_range: tuple[float, float] = (-100.0, 100.0)
    healthy_z_range: tuple[float, float] = (0.7, float("inf"))
    healthy_angle_range: tuple[float, float] = (-0.2, 0.2)
    reset_noise_scale: float = 5e-3
    exclude_current_positions_from_observation: bool = True

    def healthy(self, xp, d):
        """Gymnasium's ``is_healthy`` (open intervals)."""
        state = xp.concatenate([d["qpos"], d["qvel"]], axis=-1)[..., 2:]
        return (xp.all(in_open(xp, state, self.healthy_state_range), axis=-1)
                & in_open(xp, d["qpos"][..., 1], self.healthy_z_range)
                & in_open(xp, d["qpos"][..., 2], self.healthy_angle_range))
