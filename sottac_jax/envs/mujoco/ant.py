"""Gymnasium's Ant-v5: a four-legged walker, rewarded for speed along x, charged for contact forces."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.task import GymTask, body_id, control_cost


@dataclasses.dataclass(frozen=True)
class Ant(GymTask):
    """ant.xml (RK4, dt 0.01 × 5). Observation ``qpos[2:]`` (13), ``qvel`` (14) and
    ``clip(cfrc_ext, contact_force_range)[1:]`` (78: every body but the world's, 6 each).

    Reward ``w_f Δx/dt + healthy_reward·healthy − w_c Σa² − w_k Σ clip(cfrc_ext)²``
    with ``x`` the ``xpos`` of ``main_body`` (the torso); healthy: the state
    finite and ``qpos[2]`` in the closed ``healthy_z_range``; terminated when
    unhealthy. Reset ``qpos0 + U(±s)``, ``s · N`` velocities.
    """

    env_id = "Ant-v5"
    fields = ("qpos", "qvel", "xpos", "cfrc_ext")
    metric_names = ("x_position", "y_position", "distance_from_origin", "x_velocity", "y_velocity",
                    "reward_forward", "reward_ctrl", "reward_contact", "reward_survive")
    rne_post = True

    xml_file: str = "ant.xml"
    frame_skip: int = 5
    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.5
    contact_cost_weight: float = 5e-4
    healthy_reward: float = 1.0
    main_body: int = 1
    terminate_when_unhealthy: bool = True
    healthy_z_range: tuple[float, float] = (0.2, 1.0)
    contact_force_range: tuple[float, float] = (-1.0, 1.0)
    reset_noise_scale: float = 0.1
    exclude_current_positions_from_observation: bool = True
    include_cfrc_ext_in_observation: bool = True

    def bind(self, model):
        return dataclasses.replace(self, main_body=body_id(model, self.main_body))

    def _contact_forces(self, xp, d):
        low, high = self.contact_force_range
        return xp.clip(d["cfrc_ext"], low, high)

    def observation(self, xp, d):
        position = d["qpos"][..., 2:] if self.exclude_current_positions_from_observation else d["qpos"]
        parts = [position, d["qvel"]]
        if self.include_cfrc_ext_in_observation:
            forces = self._contact_forces(xp, d)[..., 1:, :]
            parts.append(xp.reshape(forces, forces.shape[:-2] + (-1,)))
        return xp.concatenate(parts, axis=-1)

    def healthy(self, xp, d):
        state = xp.concatenate([d["qpos"], d["qvel"]], axis=-1)
        z = d["qpos"][..., 2]
        low, high = self.healthy_z_range
        return xp.all(xp.isfinite(state), axis=-1) & (low <= z) & (z <= high)

    def reward(self, xp, before, after, action):
        xy = after["xpos"][..., self.main_body, :2]
        velocity = (xy - before["xpos"][..., self.main_body, :2]) / self.dt
        forward = velocity[..., 0] * self.forward_reward_weight
        survive = self.healthy(xp, after) * self.healthy_reward
        ctrl = control_cost(xp, self.ctrl_cost_weight, action)
        forces = self._contact_forces(xp, after)
        contact = self.contact_cost_weight * xp.sum(xp.square(forces), axis=(-2, -1))
        qpos = after["qpos"]
        info = {"x_position": qpos[..., 0], "y_position": qpos[..., 1],
                "distance_from_origin": xp.linalg.norm(qpos[..., :2], axis=-1), "x_velocity": velocity[..., 0],
                "y_velocity": velocity[..., 1], "reward_forward": forward, "reward_ctrl": -ctrl,
                "reward_contact": -contact, "reward_survive": survive}
        return forward + survive - (ctrl + contact), info

    def terminated(self, xp, after):
        return ~self.healthy(xp, after) & self.terminate_when_unhealthy

    def reset_draws(self):
        return {"qpos": ("uniform", (self.model.nq,)), "qvel": ("normal", (self.model.nv,))}

    def reset_state(self, xp, draws):
        return self.normal_velocity_reset(xp, draws)
