"""An iteration's phases timed through the driver's own rollout and update (``Driver`` protocol)."""

from __future__ import annotations

from sottac_jax.analysis.phases import phase_seconds
from sottac_jax.defaults import default_config
from sottac_jax.training.drivers import Driver, make_driver


def test_the_phases_are_timed_through_the_drivers_protocol():
    config = default_config("cartpole", "acgn2", seeds=(1, 2), num_envs=4, rollout_steps=16,
                            critic_hidden=(8,), total_steps=4 * 16 * 4, iterations_per_chunk=2).validate()
    driver = make_driver(config)
    try:
        assert isinstance(driver, Driver)
    finally:
        driver.close()
    out = phase_seconds(config, repeats=1)
    assert out["lanes"] == 2
    assert all(out[k] > 0 for k in ("rollout_s", "critic_s", "update_s", "iteration_s"))
    assert out["actor_s"] == max(out["update_s"] - out["critic_s"], 0.0)
    assert out["iteration_s"] == out["rollout_s"] + out["update_s"]
