"""The brax/MJX adapter: shapes, reset/step types, termination vs truncation,
the automatic reset, determinism, and short reacher and humanoid training runs.

Compiling an MJX rollout takes tens of seconds on a CPU, so the fast tests
share one compiled reacher rollout (a module fixture); humanoid termination,
a training chunk through the scan driver (the driver is the gymnax envs' too,
tested on CartPole in the default suite) and the learning runs are ``slow``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")
pytest.importorskip("mujoco.mjx")

from sottac_jax.envs import make_env  # noqa: E402
from sottac_jax.envs.base import EnvStep  # noqa: E402
from sottac_jax.envs.brax_env import BraxEnv  # noqa: E402

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

N_ENVS = 2
HORIZON = 52  # one truncation (after the 50th step) and two steps into the next episode
ACTION_SCALE = 10.0  # far outside [-1, 1]: the env must clip


@pytest.fixture(scope="module")
def reacher():
    return make_env("reacher")


def _rollout_fn(env, n_envs, horizon, action_scale):
    """``key -> (initial state and obs [N, ...], per-step EnvStep fields [T, N, ...],
    step keys [T, N, 2], reset(step keys) observations [T, N, obs_dim])``."""
    dim = env.action_space.action_dim

    def rollout(key):
        k_reset, k_run = jax.random.split(key)
        state, obs0 = jax.vmap(env.reset)(jax.random.split(k_reset, n_envs))

        def step(state, key):
            k_act, k_env = jax.random.split(key)
            action = action_scale * jax.random.uniform(k_act, (n_envs, dim), minval=-1.0, maxval=1.0)
            env_keys = jax.random.split(k_env, n_envs)
            out = jax.vmap(env.step)(env_keys, state, action)
            return out.state, (out._replace(state=None), env_keys)

        _, (outs, keys) = jax.lax.scan(step, state, jax.random.split(k_run, horizon))
        reset_obs = jax.vmap(jax.vmap(env.reset))(keys)[1]
        return state, obs0, outs, keys, reset_obs

    return jax.jit(rollout)


@pytest.fixture(scope="module")
def rollout(reacher):
    """One compiled reacher rollout, run for seeds 0, 0 again and 1."""
    fn = _rollout_fn(reacher, N_ENVS, HORIZON, ACTION_SCALE)
    runs = [jax.tree.map(np.asarray, fn(jax.random.PRNGKey(seed))) for seed in (0, 0, 1)]
    return runs


def test_make_reacher_spaces(reacher):
    assert isinstance(reacher, BraxEnv)
    assert reacher.name == "reacher"
    assert reacher.obs_dim == 11
    assert reacher.max_episode_steps == 50
    space = reacher.action_space
    assert not space.discrete
    assert space.action_dim == 2
    assert space.low == (-1.0, -1.0) and space.high == (1.0, 1.0)


def test_reset_and_step_states_have_one_type(reacher):
    """The scan carry must keep its type: same tree, shapes and dtypes (weak types too)."""
    key = jax.random.PRNGKey(0)
    state, obs = jax.eval_shape(reacher.reset, key)
    assert obs.shape == (11,) and obs.dtype == jnp.float32
    out = jax.eval_shape(reacher.step, key, state, jnp.zeros((2,), jnp.float32))
    assert isinstance(out, EnvStep)
    assert jax.tree.structure(out.state) == jax.tree.structure(state)
    describe = lambda tree: [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(tree)]  # noqa: E731
    assert describe(out.state) == describe(state)
    assert out.obs.shape == out.final_obs.shape == (11,)
    assert out.reward.shape == out.terminated.shape == out.truncated.shape == ()
    assert out.terminated.dtype == out.truncated.dtype == jnp.bool_


def test_step_does_not_mutate_its_input(reacher, rollout):
    """brax envs update ``state.info`` / ``state.metrics`` in place; nothing may leak
    into the caller's state (a mutation would leave tracers in its dicts)."""
    key = jax.random.PRNGKey(0)
    initial_state = rollout[0][0]
    state = jax.tree.map(lambda x: jnp.asarray(x[0]), initial_state)
    jax.eval_shape(lambda: reacher.step(key, state, jnp.zeros((2,))))
    assert all(isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(state))
    assert float(state.info["steps"]) == 0.0


def test_rollout_shapes_and_rewards(rollout):
    _, obs0, out, keys, _ = rollout[0]
    assert obs0.shape == (N_ENVS, 11)
    assert out.obs.shape == out.final_obs.shape == (HORIZON, N_ENVS, 11)
    assert out.reward.shape == out.terminated.shape == out.truncated.shape == (HORIZON, N_ENVS)
    assert keys.shape == (HORIZON, N_ENVS, 2)
    assert out.reward.dtype == np.float32 and out.obs.dtype == np.float32
    assert np.all(np.isfinite(out.reward)) and np.all(np.isfinite(out.obs))
    # reward = -|tip - target| - |a|^2 <= 0; with unclipped actions of size 10 the
    # control cost alone would reach 200, clipped it is at most 2.
    assert np.all(out.reward <= 0.0)
    assert np.all(out.reward > -3.0)


def test_reacher_truncates_at_50_and_never_terminates(rollout):
    out = rollout[0][2]
    assert not out.terminated.any()
    expected = np.zeros((HORIZON, N_ENVS), bool)
    expected[49] = True
    np.testing.assert_array_equal(out.truncated, expected)


def test_final_obs_is_the_last_obs_and_obs_the_reset(rollout):
    _, obs0, out, _, reset_obs = rollout[0]
    done = out.truncated | out.terminated
    # Off episode ends the two coincide.
    np.testing.assert_array_equal(out.final_obs[~done], out.obs[~done])
    # At the truncation they differ, and obs is reset(key of that step), a fresh start:
    assert np.all(np.abs(out.final_obs[49] - out.obs[49]).max(axis=-1) > 1e-3)
    np.testing.assert_allclose(out.obs[49], reset_obs[49], rtol=1e-5, atol=1e-6)
    # The new episode's target (obs[4:6]) is not the first episode's: brax's
    # AutoResetWrapper would restart from the same initial state.
    assert np.all(np.abs(out.obs[49, :, 4:6] - obs0[:, 4:6]).max(axis=-1) > 1e-4)
    # The target stays put within an episode.
    np.testing.assert_allclose(out.final_obs[:50, :, 4:6], np.broadcast_to(obs0[:, 4:6], (50, N_ENVS, 2)), atol=1e-5)


def test_determinism_under_a_fixed_seed(rollout):
    a, b, c = rollout
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[2].reward, c[2].reward)


def test_unknown_brax_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown brax environment 'no_such_env'.*humanoid.*reacher"):
        BraxEnv.make("no_such_env")
    with pytest.raises(ValueError, match="no_such_env"):
        make_env("brax:no_such_env")


def test_prefixed_name_builds_a_brax_env():
    env = make_env("brax:inverted_pendulum")
    assert isinstance(env, BraxEnv)
    assert env.name == "brax:inverted_pendulum"
    assert env.max_episode_steps == 1000
    assert env.action_space.action_dim == 1


def test_humanoid_spaces_and_state_type():
    env = make_env("humanoid")
    assert env.obs_dim == 244 and env.action_space.action_dim == 17 and env.max_episode_steps == 1000
    key = jax.random.PRNGKey(0)
    state, _ = jax.eval_shape(env.reset, key)
    out = jax.eval_shape(env.step, key, state, jnp.zeros((17,)))
    assert jax.tree.structure(out.state) == jax.tree.structure(state)


@pytest.mark.slow
def test_humanoid_terminates_when_it_falls():
    env = make_env("humanoid")
    fn = _rollout_fn(env, n_envs=2, horizon=200, action_scale=1.0)
    out = jax.tree.map(np.asarray, fn(jax.random.PRNGKey(0)))[2]
    assert out.terminated.any(axis=0).all()  # random torques: every humanoid falls within 200 steps
    assert not out.truncated.any()
    first = out.terminated.argmax(axis=0)
    for env_idx, t in enumerate(first):
        assert out.final_obs[t, env_idx, 0] != out.obs[t, env_idx, 0]  # obs[0] is the torso height


@pytest.mark.slow
def test_humanoid_lanes_step_the_same_at_any_lane_count():
    """Lanes of 32 envs (an outer vmap, as the drivers run them) give the same physics bit for bit
    at 2 and 5 lanes as at 6 (a flat batch of another size does not: observations up to 2.2e-5 apart after
    one step, measured 2026-12-17, in git's history of docs/results/speed.md)."""
    env = make_env("humanoid")
    keys = jax.random.split(jax.random.PRNGKey(0), 6 * 32).reshape(6, 32, 2)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (6, 32, 17), minval=-1.0, maxval=1.0)
    reset, step = jax.jit(jax.vmap(jax.vmap(env.reset))), jax.jit(jax.vmap(jax.vmap(env.transition)))

    def obs(lanes: int) -> np.ndarray:
        state, _ = reset(keys[:lanes])
        seen = []
        for _ in range(3):
            out = step(keys[:lanes], state, actions[:lanes])
            state = out.state
            seen.append(np.asarray(out.obs))
        return np.stack(seen, axis=1)

    six = obs(6)
    for lanes in (2, 5):
        np.testing.assert_array_equal(obs(lanes), six[:lanes])


def _reacher_config(**overrides):
    from sottac_jax.defaults import default_config

    return default_config("reacher", "npg", seeds=(42,), **overrides)


@pytest.mark.slow  # MJX's physics compiled again inside the chunk (about 50 s)
def test_train_chunk_on_reacher_is_finite():
    """One jitted training chunk through the scan driver: finite metrics, episodes counted."""
    from sottac_jax.training.drivers import JaxDriver
    from sottac_jax.training.lanes import LaneMesh, config_lanes

    config = _reacher_config(num_envs=4, rollout_steps=50, iterations_per_chunk=1, critic_epochs=2)
    driver = JaxDriver(config, make_env("reacher"), LaneMesh())
    state, metrics = driver.chunk(driver.init(config_lanes(config, [42, 43])))
    metrics = jax.tree.map(lambda x: np.asarray(x)[0], metrics)
    state = jax.tree.map(lambda x: np.asarray(x)[0], state.learner)
    assert metrics.finite.all()
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(metrics))
    assert int(metrics.episodes[0]) == 4  # every env truncated once (the batch starts at a reset)
    assert metrics.mean_return[0] < 0.0
    assert int(state.env_steps) == 200


@pytest.mark.slow
def test_reacher_learns(tmp_path):
    """A short run improves well beyond the initial return."""
    from sottac_jax.runs.run import run_experiment

    config = _reacher_config(total_steps=200_000)
    summary = run_experiment(config, tmp_path / "run", progress=False)
    import csv

    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    first = float(rows[0]["mean_return"])
    final = summary["mean_final_return"]
    assert math.isfinite(final)
    assert final > first + 10.0, (first, final)


@pytest.mark.slow
def test_humanoid_learns(tmp_path):
    """ACGN2 with the humanoid defaults doubles the random return (≈ 106) within
    131,072 steps on one seed (the README's five-seed mean passes it at ≈ 70 k)."""
    import csv

    from sottac_jax.defaults import default_config
    from sottac_jax.runs.run import run_experiment

    config = default_config("humanoid", "acgn2", seeds=(42,), total_steps=131_072)
    summary = run_experiment(config, tmp_path / "run", progress=False)
    with open(tmp_path / "run" / "metrics.csv") as f:
        first = float(next(csv.DictReader(f))["mean_return"])
    final = summary["mean_final_return"]
    assert math.isfinite(final)
    assert final > 2 * 106.0 and final > first + 50.0, (first, final)
