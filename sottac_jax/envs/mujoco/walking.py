"""What Hopper and Walker2d share: a planar walker rewarded for speed along x while healthy.

A task deriving from ``PlanarWalker`` declares its options and its
``healthy(xp, d)``; observation, reward and termination are these:
``qpos[1:]`` (or all of qpos) then ``clip(qvel, ±10)``; ``w_f Δqpos[0]/dt +
healthy_reward·healthy − w_c Σa²``, with Gymnasium's ``info`` numbers;
terminated when unhealthy (where ``terminate_when_unhealthy``).
"""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask, control_cost


@dataclasses.dataclass(frozen=True)
class PlanarWalker(GymTask):
    """Hopper's and Walker2d's observation, reward and termination (see the module docstring)."""

    metric_names = ("x_position", "z_distance_from_origin", "x_velocity", "reward_forward", "reward_ctrl",
                    "reward_survive")

    def healthy(self, xp, d):
        raise NotImplementedError

    def observation(self, xp, d):
        position = d["qpos"][..., 1:] if self.exclude_current_positions_from_observation else d["qpos"]
        return xp.concatenate([position, xp.clip(d["qvel"], -10, 10)], axis=-1)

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


__all__ = ["PlanarWalker"]
