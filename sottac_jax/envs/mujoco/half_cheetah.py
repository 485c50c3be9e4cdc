"""Gymnasium's HalfCheetah-v5: a planar cheetah rewarded for forward speed; it never terminates."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask, control_cost


@dataclasses.dataclass(frozen=True)
class HalfCheetah(GymTask):
    """half_cheetah.xml (Euler, dt 0.01 × 5). Observation ``qpos[1:]`` (8), ``qvel`` (9).

    Reward ``w_f Δqpos[0]/dt − w_c Σa²``. Reset ``qpos0 + U(±s)``, ``s · N`` velocities.
    """

    env_id = "HalfCheetah-v5"
    metric_names = ("x_position", "x_velocity", "reward_forward", "reward_ctrl")

    xml_file: str = "half_cheetah.xml"
    frame_skip: int = 5
    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.1
    reset_noise_scale: float = 0.1
    exclude_current_positions_from_observation: bool = True

    def observation(self, xp, d):
        position = d["qpos"][..., 1:] if self.exclude_current_positions_from_observation else d["qpos"]
        return xp.concatenate([position, d["qvel"]], axis=-1)

    def reward(self, xp, before, after, action):
        x_velocity = (after["qpos"][..., 0] - before["qpos"][..., 0]) / self.dt
        forward = self.forward_reward_weight * x_velocity
        ctrl = control_cost(xp, self.ctrl_cost_weight, action)
        info = {"x_position": after["qpos"][..., 0], "x_velocity": x_velocity, "reward_forward": forward,
                "reward_ctrl": -ctrl}
        return forward - ctrl, info

    def reset_draws(self):
        return {"qpos": ("uniform", (self.model.nq,)), "qvel": ("normal", (self.model.nv,))}

    def reset_state(self, xp, draws):
        return self.normal_velocity_reset(xp, draws)
