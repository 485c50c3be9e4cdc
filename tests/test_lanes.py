"""A seed's vmap lane gives the same bits whatever the number of seeds beside it.

On XLA:CPU this needs ``sottac_jax.xla_cpu``'s flag: YNNPACK's reduce fusion
sums ``[seeds, 4096, 64]`` arrays in an order that depends on the number of
seeds. The sizes here are LunarLander's (a full-batch critic on 32 envs × 128
steps), where the default build differed at 5 seeds against 2 or 3.
"""

from __future__ import annotations

import csv
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sottac_jax import xla_cpu
from sottac_jax.defaults import default_config
from sottac_jax.envs import make_env
from sottac_jax.training import learner
from sottac_jax.training.episodes import EpisodeStats, Transition
from sottac_jax.training.lanes import seed_keys
from sottac_jax.training.learner import HParams, LearnerSpec

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

SEEDS = (42, 100, 2026, 777, 1234)


def _lanes_of(fn, seeds, data):
    """``fn(key, data)`` vmapped over ``seeds``, as one numpy pytree per seed.
    ``data(key)`` makes ``fn``'s input in a jit of its own."""
    keys = seed_keys(seeds)
    inputs = jax.jit(jax.vmap(data))(keys)
    out = jax.jit(jax.vmap(fn))(keys, inputs)
    return {s: jax.tree.map(lambda x, i=i: np.asarray(x[i]), out) for i, s in enumerate(seeds)}


def _assert_same_bits(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_flag_is_in_effect():
    assert xla_cpu.IN_EFFECT
    assert xla_cpu.FLAG in os.environ["XLA_FLAGS"].split()


def test_sample_sum_lanes_match_across_widths():
    """The reduction behind every bias gradient and every sample mean."""

    def data(key):
        return jax.random.normal(key, (4096, 64))

    def fn(key, x):
        return jnp.sum(x, axis=0)

    wide = _lanes_of(fn, SEEDS, data)
    for seeds in (SEEDS[:2], SEEDS[:3], (SEEDS[1], SEEDS[0], SEEDS[4])):
        for s, lane in _lanes_of(fn, seeds, data).items():
            _assert_same_bits(lane, wide[s])


def test_update_lanes_match_across_widths():
    """Three full updates (critic on the 4096-sample batch, then the ACGN2 actor
    step) on random batches: each seed's parameters at widths 2 and 3 equal its
    parameters at width 5, bit for bit."""
    config = default_config(
        "cartpole", "acgn2", num_envs=32, rollout_steps=128, critic_hidden=(64, 64), critic_minibatches=1
    )
    env = make_env("cartpole")
    spec, hp = LearnerSpec.from_config(config, env), HParams.from_config(config)
    steps, envs, obs_dim = config.rollout_steps, config.num_envs, env.obs_dim

    def batch(key):
        k_obs, k_act, k_rew, k_done = jax.random.split(key, 4)
        obs = jax.random.normal(k_obs, (steps, envs, obs_dim))
        return Transition(
            obs=obs,
            action=jax.random.randint(k_act, (steps, envs), 0, env.action_space.num_actions),
            reward=jax.random.normal(k_rew, (steps, envs)),
            terminated=jax.random.bernoulli(k_done, 0.02, (steps, envs)),
            truncated=jnp.zeros((steps, envs), bool),
            next_obs=0.9 * obs,
            time_index=jnp.tile(jnp.arange(steps)[:, None], (1, envs)),
        )

    def three_updates(key, traj):
        ep = EpisodeStats(jnp.ones(()), jnp.ones(()), jnp.ones((), jnp.int32))
        state = learner.init(spec, hp, key)
        for _ in range(3):
            state, _ = learner.update(spec, hp, state, traj, ep)
        return state.policy_params, state.critic_params

    wide = _lanes_of(three_updates, SEEDS, batch)
    for seeds in (SEEDS[:2], (SEEDS[1], SEEDS[0], SEEDS[4])):
        for s, lane in _lanes_of(three_updates, seeds, batch).items():
            _assert_same_bits(lane, wide[s])


def _seed_rows(config, seeds, out, seed=42):
    from sottac_jax.runs.run import run_experiment

    run_experiment(dataclasses.replace(config, seeds=tuple(seeds)), out, progress=False)
    with open(out / "metrics.csv") as f:
        return [row for row in csv.DictReader(f) if int(row["seed"]) == seed]


def _check_runs_agree(config, tmp_path):
    """Seed 42's metrics rows from a five-seed and a two-seed run are identical."""
    wide = _seed_rows(config, SEEDS, tmp_path / "five")
    narrow = _seed_rows(config, (100, 42), tmp_path / "two")
    assert len(wide) == config.num_iterations
    assert wide == narrow


@pytest.mark.slow  # the default suite has a sweep's 8 lanes against runs of 2 (test_sweep)
def test_cartpole_runs_agree_across_widths(tmp_path):
    """A whole run (rollout and update in one jitted chunk) with LunarLander's batch shape."""
    config = default_config(
        "cartpole",
        "acgn2",
        num_envs=32,
        rollout_steps=128,
        critic_hidden=(64, 64),
        critic_minibatches=1,
        total_steps=65_536,
        eval_every=1000,
    )
    _check_runs_agree(config, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize(("env", "method"), [("reacher", "npg"), ("lunarlander", "acgn2")])
def test_runs_agree_across_widths(env, method, tmp_path):
    """The defaults whose update differed across widths before the flag (README)."""
    pytest.importorskip({"reacher": "brax", "lunarlander": "Box2D"}[env])
    config = default_config(env, method, total_steps=2 * 8 * default_config(env, method).batch_size, eval_every=1000)
    _check_runs_agree(config, tmp_path)
