"""Gymnasium's Swimmer-v5: a three-link swimmer in a viscous fluid, rewarded for speed along x."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask, control_cost


@dataclasses.dataclass(frozen=True)
class Swimmer(GymTask):
    """swimmer.xml (RK4, dt 0.01 × 4). Observation ``qpos[2:]`` (3), ``qvel`` (5).

    Reward ``w_f Δqpos[0]/dt − w_c Σa²``. Reset ``U(±reset_noise_scale)`` on qpos and qvel.
    """

    env_id = "Swimmer-v5"
    metric_names = ("x_position", "y_position", "distance_from_origin", "x_velocity", "y_velocity",
                    "reward_forward", "reward_ctrl")

    xml_file: str = "swimmer.xml"
    frame_skip: int = 4
    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 1e-4
    reset_noise_scale: float = 0.1
    exclude_current_positions_from_observation: bool = True

    def observation(self, xp, d):
        position = d["qpos"][..., 2:] if self.exclude_current_positions_from_observation else d["qpos"]
        return xp.concatenate([position, d["qvel"]], axis=-1)

    def reward(self, xp, before, after, action):
        xy = after["qpos"][..., :2]
        velocity = (xy - before["qpos"][..., :2]) / self.dt
        forward = self.forward_reward_weight * velocity[..., 0]
        ctrl = control_cost(xp, self.ctrl_cost_weight, action)
        info = {"x_position": xy[..., 0], "y_position": xy[..., 1],
                "distance_from_origin": xp.linalg.norm(xy, axis=-1), "x_velocity": velocity[..., 0],
                "y_velocity": velocity[..., 1], "reward_forward": forward, "reward_ctrl": -ctrl}
        return forward - ctrl, info
