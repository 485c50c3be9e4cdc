"""An iteration's phases timed through the driver's own rollout and update (``Driver`` protocol).

Every env's driver is timed by ``reproduce --quick`` in the default suite
(``test_claims``, which checks each ``phases.json``); here, CartPole's alone.
"""

from __future__ import annotations

import pytest

from sottac_jax.analysis.phases import phase_seconds
from sottac_jax.defaults import default_config
from sottac_jax.training.drivers import Driver, make_driver

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

CONFIG = dict(seeds=(1, 2), num_envs=4, rollout_steps=16, critic_hidden=(8,), total_steps=4 * 16 * 4,
              iterations_per_chunk=2)


def test_every_driver_has_the_protocol_the_phases_time():
    for env in ("cartpole", "lunarlander"):
        driver = make_driver(default_config(env, "acgn2", **CONFIG).validate())
        try:
            assert isinstance(driver, Driver), env
        finally:
            driver.close()


@pytest.mark.slow  # reproduce --quick times every env's phases in the default suite
def test_the_phases_are_timed_through_the_drivers_protocol():
    out = phase_seconds(default_config("cartpole", "acgn2", **CONFIG).validate(), repeats=1)
    assert out["lanes"] == 2
    assert all(out[k] > 0 for k in ("rollout_s", "critic_s", "update_s", "iteration_s"))
    assert out["actor_s"] == max(out["update_s"] - out["critic_s"], 0.0)
    assert out["iteration_s"] == out["rollout_s"] + out["update_s"]
