"""Gymnasium's HumanoidStandup-v5: a humanoid lying down, rewarded for raising its torso."""

from __future__ import annotations

import dataclasses

from sottac_jax.envs.mujoco.humanoid import HUMANOID_FIELDS, humanoid_observation
from sottac_jax.envs.mujoco.task import GymTask


@dataclasses.dataclass(frozen=True)
class HumanoidStandup(GymTask):
    """humanoidstandup.xml (Euler, PGS solver, dt 0.003 × 5; action ±0.4). Humanoid's observation (348).

    Reward ``qpos[2]/timestep − w_c Σctrl² − clip(w_i Σcfrc_ext², impact_cost_range) + 1``
    (``timestep``, not ``dt``, as Gymnasium writes it; Gymnasium takes a ``uph_cost_weight``
    and never reads it, so it is not an option here); no termination. Reset
    ``U(±reset_noise_scale)`` on qpos and qvel.
    """

    env_id = "HumanoidStandup-v5"
    fields = HUMANOID_FIELDS
    metric_names = ("x_position", "y_position", "z_distance_from_origin", "reward_linup", "reward_quadctrl",
                    "reward_impact")
    rne_post = True

    xml_file: str = "humanoidstandup.xml"
    frame_skip: int = 5
    ctrl_cost_weight: float = 0.1
    impact_cost_weight: float = 0.5e-6
    impact_cost_range: tuple[float, float] = (-float("inf"), 10.0)
    reset_noise_scale: float = 1e-2
    exclude_current_positions_from_observation: bool = True
    include_cinert_in_observation: bool = True
    include_cvel_in_observation: bool = True
    include_qfrc_actuator_in_observation: bool = True
    include_cfrc_ext_in_observation: bool = True

    def observation(self, xp, d):
        return humanoid_observation(self, xp, d)

    def reward(self, xp, before, after, action):
        qpos = after["qpos"]
        uph = (qpos[..., 2] - 0) / self.model.timestep
        ctrl = self.ctrl_cost_weight * xp.sum(xp.square(after["ctrl"]), axis=-1)
        impact = self.impact_cost_weight * xp.sum(xp.square(after["cfrc_ext"]), axis=(-2, -1))
        impact = xp.clip(impact, *self.impact_cost_range)
        info = {"x_position": qpos[..., 0], "y_position": qpos[..., 1],
                "z_distance_from_origin": qpos[..., 2] - self.model.init_qpos[2], "reward_linup": uph,
                "reward_quadctrl": -ctrl, "reward_impact": -impact}
        return uph - ctrl - impact + 1, info
