"""Gymnasium's Humanoid-v5: a 3-D humanoid, rewarded for running along x while its torso stays up."""

from __future__ import annotations

import dataclasses

import numpy as np

from sottac_jax.envs.mujoco.task import GymTask, as_array


def humanoid_observation(task, xp, d):
    """Humanoid's and HumanoidStandup's observation: ``qpos[2:]``, ``qvel``, then (each where the task
    includes it) ``cinert[1:]``, ``cvel[1:]``, ``qfrc_actuator[6:]``, ``cfrc_ext[1:]``, flattened."""

    def flat(x):
        return xp.reshape(x, x.shape[:-2] + (-1,))

    position = d["qpos"][..., 2:] if task.exclude_current_positions_from_observation else d["qpos"]
    parts = [position, d["qvel"]]
    if task.include_cinert_in_observation:
        parts.append(flat(d["cinert"][..., 1:, :]))
    if task.include_cvel_in_observation:
        parts.append(flat(d["cvel"][..., 1:, :]))
    if task.include_qfrc_actuator_in_observation:
        parts.append(d["qfrc_actuator"][..., 6:])
    if task.include_cfrc_ext_in_observation:
        parts.append(flat(d["cfrc_ext"][..., 1:, :]))
    return xp.concatenate(parts, axis=-1)


HUMANOID_FIELDS = ("qpos", "qvel", "ctrl", "xipos", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")


@dataclasses.dataclass(frozen=True)
class Humanoid(GymTask):
    """humanoid.xml (Euler, PGS solver, dt 0.003 × 5; action ±0.4). Observation (348): ``qpos[2:]``
    (22), ``qvel`` (23), ``cinert[1:]`` (130), ``cvel[1:]`` (78), ``qfrc_actuator[6:]`` (17),
    ``cfrc_ext[1:]`` (78).

    Reward ``w_f Δcom_x/dt + healthy_reward·healthy − w_c Σctrl² −
    clip(w_k Σcfrc_ext², contact_cost_range)`` (``com`` the mass-weighted
    ``xipos``); healthy: ``qpos[2]`` in the open ``healthy_z_range``;
    terminated when unhealthy. Reset ``U(±reset_noise_scale)`` on qpos and qvel.
    """

    env_id = "Humanoid-v5"
    fields = HUMANOID_FIELDS
    metric_names = ("x_position", "y_position", "distance_from_origin", "x_velocity", "y_velocity",
                    "reward_survive", "reward_forward", "reward_ctrl", "reward_contact")
    rne_post = True

    xml_file: str = "humanoid.xml"
    frame_skip: int = 5
    forward_reward_weight: float = 1.25
    ctrl_cost_weight: float = 0.1
    contact_cost_weight: float = 5e-7
    contact_cost_range: tuple[float, float] = (-float("inf"), 10.0)
    healthy_reward: float = 5.0
    terminate_when_unhealthy: bool = True
    healthy_z_range: tuple[float, float] = (1.0, 2.0)
    reset_noise_scale: float = 1e-2
    exclude_current_positions_from_observation: bool = True
    include_cinert_in_observation: bool = True
    include_cvel_in_observation: bool = True
    include_qfrc_actuator_in_observation: bool = True
    include_cfrc_ext_in_observation: bool = True
    body_mass: tuple[float, ...] = dataclasses.field(default=(), kw_only=True)

    def bind(self, model):
        return dataclasses.replace(self, body_mass=tuple(float(m) for m in model.body_mass))

    def observation(self, xp, d):
        return humanoid_observation(self, xp, d)

    def mass_center(self, xp, d):
        """Gymnasium's ``mass_center``: ``Σ_b m_b xipos_b / Σ m_b`` over every body, ``[..., 2]``."""
        mass = as_array(xp, self.body_mass, d["xipos"])
        return (xp.einsum("b,...bj->...j", mass, d["xipos"]) / float(np.sum(self.body_mass)))[..., :2]

    def healthy(self, xp, d):
        z = d["qpos"][..., 2]
        return (self.healthy_z_range[0] < z) & (z < self.healthy_z_range[1])

    def reward(self, xp, before, after, action):
        xy = self.mass_center(xp, after)
        velocity = (xy - self.mass_center(xp, before)) / self.dt
        forward = self.forward_reward_weight * velocity[..., 0]
        survive = self.healthy(xp, after) * self.healthy_reward
        ctrl = self.ctrl_cost_weight * xp.sum(xp.square(after["ctrl"]), axis=-1)
        contact = self.contact_cost_weight * xp.sum(xp.square(after["cfrc_ext"]), axis=(-2, -1))
        contact = xp.clip(contact, *self.contact_cost_range)
        qpos = after["qpos"]
        info = {"x_position": qpos[..., 0], "y_position": qpos[..., 1],
                "distance_from_origin": xp.linalg.norm(qpos[..., :2], axis=-1), "x_velocity": velocity[..., 0],
                "y_velocity": velocity[..., 1], "reward_survive": survive, "reward_forward": forward,
                "reward_ctrl": -ctrl, "reward_contact": -contact}
        return forward + survive - (ctrl + contact), info

    def terminated(self, xp, after):
        return ~self.healthy(xp, after) & self.terminate_when_unhealthy
