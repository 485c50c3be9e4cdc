"""Gymnasium's Walker2d-v5: a planar biped, rewarded for forward speed while healthy."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask, control_cost, in_open


@dataclasses.dataclass(frozen=True)
class Walker2d(GymTask):
    """walker2d_v5.xml (RK4, dt 0.002 × 4; both feet friction 1.9). Observation ``qpos[1:]`` (8),
    ``clip(qvel, ±10)`` (9).

    Reward ``w_f Δqpos[0]/dt + healthy_reward·healthy − w_c Σa²``; healthy:
    ``qpos[1]`` (z) inside ``healthy_z_range`` and ``qpos[2]`` (angle) inside
    ``healthy_angle_range``, open intervals; terminated when unhealthy. Reset
    ``U(±reset_noise_scale)`` on qpos and qvel.
    """

    env_id = "Walker2d-v5"
    metric_names = ("x_position", "z_distance_from_origin", "x_velocity", "reward_forward", "reward_ctrl",
                    "reward_survive")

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

    def observation(self, xp, d):
        position = d["qpos"][..., 1:] if self.exclude_current_positions_from_observation else d["qpos"]
        return xp.concatenate([position, xp.clip(d["qvel"], -10, 10)], axis=-1)

    def healthy(self, xp, d):
        return (in_open(xp, d["qpos"][..., 1], self.healthy_z_range)
                & in_open(xp, d["qpos"][..., 2], self.healthy_angle_range))

    def reward(self, xp, before, after, action):
        x_velocity = (after["qpos"][..., 0] - before["qpos"][..., 0]) / self.dt
        forward = self.forward_reward_weight * x_velocity
        survive = self.healthy(xp, after) * self.healthy_reward
        ctrl = control_cost(xp, self.ctrl_cost_weight, action)
        info = {"x_position": after["qpos"][..., 0],
                "z_distance_from_origin": after["qpos"][..., 1] - self.model.init_qpos[1],
                "x_velocity": x_velocity, "reward_forward": forward, "reward_ctrl": -ctrl, "reward_survive": survive}
        return forward + survive - ctrl, info

    def terminated(self, xp, after):
        return ~self.healthy(xp, after) & self.terminate_when_unhealthy
