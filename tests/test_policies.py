"""Policies: normalisation, bounds, shapes, entropy (float64 unless stated)."""

from __future__ import annotations

import math

import chex
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import to_float64
from jax.scipy.stats import norm

from sottac_jax.core.policies import GaussianMLP, LinearSoftmax

pytestmark = pytest.mark.usefixtures("x64")


def _softmax_params(policy: LinearSoftmax, seed=0, scale=1.0):
    rows = policy.obs_dim + int(policy.bias)
    return {"theta": jnp.asarray(scale * np.random.default_rng(seed).normal(size=(rows, policy.num_actions)))}


def _perturbed(params, seed, scale):
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    return unravel(flat + scale * jnp.asarray(np.random.default_rng(seed).normal(size=flat.shape)))


# --- LinearSoftmax -------------------------------------------------------------


def test_softmax_init_is_uniform():
    policy = LinearSoftmax(obs_dim=4, num_actions=3)
    params = policy.init(jax.random.key(0))
    assert params["theta"].shape == (5, 3)
    obs = jnp.asarray([0.3, -1.0, 2.0, 0.5])
    for a in range(3):
        np.testing.assert_allclose(float(policy.log_prob(params, obs, a)), -math.log(3.0), rtol=1e-6)
    np.testing.assert_allclose(float(policy.entropy(params, obs)), math.log(3.0), rtol=1e-6)


@pytest.mark.parametrize("bias", [True, False])
def test_softmax_log_prob_normalises_and_matches_hand_computation(bias):
    policy = LinearSoftmax(obs_dim=3, num_actions=4, bias=bias)
    params = _softmax_params(policy, seed=1)
    rng = np.random.default_rng(2)
    for _ in range(3):
        obs = rng.normal(size=3)
        logp = np.array([float(policy.log_prob(params, jnp.asarray(obs), a)) for a in range(4)])
        np.testing.assert_allclose(np.exp(logp).sum(), 1.0, rtol=1e-12)
        features = np.concatenate([obs, [1.0]]) if bias else obs
        logits = features @ np.asarray(params["theta"])
        expected = logits - np.log(np.sum(np.exp(logits)))
        np.testing.assert_allclose(logp, expected, rtol=1e-12)


def test_softmax_bias_row_matters():
    policy = LinearSoftmax(obs_dim=2, num_actions=3)
    theta = np.zeros((3, 3))
    theta[2] = [0.0, 1.0, 2.0]  # bias row only
    params = {"theta": jnp.asarray(theta)}
    logp = jax.vmap(lambda a: policy.log_prob(params, jnp.zeros(2), a))(jnp.arange(3))
    np.testing.assert_allclose(np.asarray(logp), [0.0, 1.0, 2.0] - np.log(np.sum(np.exp([0.0, 1.0, 2.0]))), rtol=1e-12)


def test_softmax_sample_mode_entropy():
    policy = LinearSoftmax(obs_dim=3, num_actions=3)
    params = _softmax_params(policy, seed=3)
    obs = jnp.asarray([0.5, -0.2, 1.0])
    logp = np.array([float(policy.log_prob(params, obs, a)) for a in range(3)])
    p = np.exp(logp)

    action = policy.sample(params, obs, jax.random.key(0))
    chex.assert_shape(action, ())
    assert jnp.issubdtype(action.dtype, jnp.integer)
    assert int(policy.mode(params, obs)) == int(np.argmax(p))
    np.testing.assert_allclose(float(policy.entropy(params, obs)), -np.sum(p * logp), rtol=1e-12)

    samples = jax.vmap(lambda k: policy.sample(params, obs, k))(jax.random.split(jax.random.key(1), 20000))
    freq = np.bincount(np.asarray(samples), minlength=3) / samples.shape[0]
    np.testing.assert_allclose(freq, p, atol=0.015)


def test_softmax_vmaps_over_a_batch():
    policy = LinearSoftmax(obs_dim=3, num_actions=3)
    params = _softmax_params(policy, seed=4)
    obs = jnp.asarray(np.random.default_rng(5).normal(size=(6, 3)))
    actions = jnp.asarray([0, 1, 2, 2, 1, 0])
    batched = jax.vmap(policy.log_prob, in_axes=(None, 0, 0))(params, obs, actions)
    chex.assert_shape(batched, (6,))
    for i in range(6):
        np.testing.assert_allclose(float(batched[i]), float(policy.log_prob(params, obs[i], actions[i])), rtol=1e-12)
    keys = jax.random.split(jax.random.key(0), 6)
    chex.assert_shape(jax.vmap(policy.sample, in_axes=(None, 0, 0))(params, obs, keys), (6,))
    chex.assert_shape(jax.vmap(policy.entropy, in_axes=(None, 0))(params, obs), (6,))


def test_softmax_rejects_batched_obs():
    policy = LinearSoftmax(obs_dim=3, num_actions=3)
    with pytest.raises(AssertionError):
        policy.logits(policy.init(jax.random.key(0)), jnp.zeros((2, 3)))


# --- GaussianMLP ---------------------------------------------------------------

LOW = (-2.0, 0.0)
HIGH = (1.0, 3.0)


def _gaussian(**kwargs) -> GaussianMLP:
    defaults = dict(obs_dim=3, action_dim=2, action_low=LOW, action_high=HIGH, hidden=(5,), std_min=0.1, std_max=0.8)
    defaults.update(kwargs)
    return GaussianMLP(**defaults)


def _gaussian_params(policy, seed=0, scale=0.3):
    return _perturbed(to_float64(policy.init(jax.random.key(seed))), seed, scale)


def test_gaussian_init_shapes_and_std():
    policy = _gaussian(init_std=0.5)
    raw = policy.init(jax.random.key(0))
    # float32 parameters whatever the x64 setting (the trainer runs in float32).
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(raw))
    params = to_float64(raw)
    obs = jnp.asarray([0.1, -0.4, 0.7])
    mean, std = policy.mean_std(params, obs)
    chex.assert_shape([mean, std], (2,))
    # Small final layers: the mean starts near the middle of the box, the std near init_std.
    np.testing.assert_allclose(np.asarray(mean), 0.5 * (np.array(LOW) + np.array(HIGH)), atol=0.05)
    np.testing.assert_allclose(np.asarray(std), 0.5, rtol=0.05)


def test_gaussian_log_prob_matches_normal_logpdf():
    policy = _gaussian()
    params = _gaussian_params(policy)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs = jnp.asarray(rng.normal(size=3))
        action = jnp.asarray(rng.normal(size=2))
        mean, std = (np.asarray(x) for x in policy.mean_std(params, obs))
        hand = np.sum(-0.5 * ((np.asarray(action) - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi))
        np.testing.assert_allclose(float(policy.log_prob(params, obs, action)), hand, rtol=1e-12)
        scipy_like = jnp.sum(norm.logpdf(action, mean, std))
        np.testing.assert_allclose(float(policy.log_prob(params, obs, action)), float(scipy_like), rtol=1e-12)


def test_gaussian_mean_std_by_hand():
    """The tanh-scaled mean and the clipped std from the raw network outputs."""
    policy = _gaussian()
    params = _gaussian_params(policy, seed=1, scale=1.0)
    obs = jnp.asarray([0.3, -0.8, 1.2])
    raw_mean, log_std = policy._net.apply(params, obs)
    low, high = np.array(LOW), np.array(HIGH)
    expected_mean = low + (np.tanh(np.asarray(raw_mean)) + 1.0) / 2.0 * (high - low)
    expected_std = np.clip(np.exp(np.asarray(log_std)), 0.1, 0.8)
    mean, std = policy.mean_std(params, obs)
    np.testing.assert_allclose(np.asarray(mean), expected_mean, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(std), expected_std, rtol=1e-12)


def test_gaussian_log_prob_integrates_to_one():
    """Trapezoidal rule over ±8σ around the mean, on a 2-d grid."""
    policy = _gaussian()
    params = _gaussian_params(policy, seed=2)
    obs = jnp.asarray([0.5, -1.0, 0.3])
    mean, std = (np.asarray(x) for x in policy.mean_std(params, obs))
    axes = [np.linspace(m - 8 * s, m + 8 * s, 321) for m, s in zip(mean, std)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    logp = jax.jit(jax.vmap(policy.log_prob, in_axes=(None, None, 0)))(params, obs, jnp.asarray(grid))
    density = np.exp(np.asarray(logp)).reshape(321, 321)
    total = np.trapezoid(np.trapezoid(density, axes[1], axis=1), axes[0])
    np.testing.assert_allclose(total, 1.0, rtol=1e-5)


def test_gaussian_mean_within_bounds_and_std_clipped_for_extreme_params():
    policy = _gaussian()
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(50, 3)) * 5.0)
    saw_low = saw_high = False
    for seed in range(4):
        params = _gaussian_params(policy, seed=seed, scale=20.0)  # saturates tanh and the clip
        mean, std = jax.vmap(policy.mean_std, in_axes=(None, 0))(params, obs)
        mean, std = np.asarray(mean), np.asarray(std)
        assert np.all(mean >= np.array(LOW)) and np.all(mean <= np.array(HIGH))
        assert np.all(std >= 0.1 - 1e-12) and np.all(std <= 0.8 + 1e-12)
        saw_low |= bool(np.any(np.isclose(std, 0.1, rtol=1e-12)))
        saw_high |= bool(np.any(np.isclose(std, 0.8, rtol=1e-12)))
    assert saw_low and saw_high  # both clip edges were reached


def test_gaussian_scalar_bounds():
    policy = GaussianMLP(obs_dim=3, action_dim=2, hidden=(5,), action_low=-0.5, action_high=0.5)
    params = _gaussian_params(policy, scale=20.0)
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(20, 3)) * 5.0)
    mean = np.asarray(jax.vmap(policy.mode, in_axes=(None, 0))(params, obs))
    assert np.all(np.abs(mean) <= 0.5)


def test_gaussian_sample_mode_entropy():
    policy = _gaussian()
    params = _gaussian_params(policy, seed=3)
    obs = jnp.asarray([0.2, 0.4, -0.6])
    mean, std = (np.asarray(x) for x in policy.mean_std(params, obs))
    chex.assert_shape(policy.sample(params, obs, jax.random.key(0)), (2,))
    np.testing.assert_allclose(np.asarray(policy.mode(params, obs)), mean, rtol=1e-12)
    # Closed form: Σ ½ log(2πe σ²).
    np.testing.assert_allclose(
        float(policy.entropy(params, obs)), np.sum(0.5 * np.log(2 * np.pi * np.e * std**2)), rtol=1e-12
    )

    n = 20000
    samples = jax.vmap(lambda k: policy.sample(params, obs, k))(jax.random.split(jax.random.key(1), n))
    chex.assert_shape(samples, (n, 2))
    samples_np = np.asarray(samples)
    np.testing.assert_allclose(samples_np.mean(0), mean, atol=4 * std.max() / np.sqrt(n))
    np.testing.assert_allclose(samples_np.std(0), std, rtol=0.03)
    # Monte-Carlo entropy −E[log π(a|s)] over the policy's own samples.
    mc = -float(jnp.mean(jax.vmap(lambda a: policy.log_prob(params, obs, a))(samples)))
    np.testing.assert_allclose(mc, float(policy.entropy(params, obs)), atol=0.03)


def test_gaussian_samples_are_not_squashed():
    """Some samples fall outside the action box: the environment clips them, not the policy."""
    policy = GaussianMLP(obs_dim=3, action_dim=2, hidden=(5,), std_min=0.5, std_max=1.0, init_std=1.0)
    params = to_float64(policy.init(jax.random.key(0)))
    samples = jax.vmap(lambda k: policy.sample(params, jnp.zeros(3), k))(jax.random.split(jax.random.key(2), 2000))
    assert np.any(np.abs(np.asarray(samples)) > 1.0)


def test_gaussian_float32_by_default():
    policy = _gaussian()
    params = policy.init(jax.random.key(0))
    with jax.enable_x64(False):
        logp, action = jax.jit(lambda p, o, a, k: (policy.log_prob(p, o, a), policy.sample(p, o, k)))(
            params, jnp.zeros(3), jnp.zeros(2), jax.random.key(1)
        )
        assert logp.dtype == jnp.float32
        assert action.dtype == jnp.float32


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(std_min=0.5, std_max=0.5), "std_min < std_max"),
        (dict(std_min=0.0, std_max=1.0), "std_min < std_max"),
        (dict(std_min=0.1, std_max=0.5, init_std=0.8), "init_std"),
        (dict(std_min=0.2, std_max=0.5, init_std=0.1), "init_std"),
    ],
)
def test_gaussian_invalid_std_range(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GaussianMLP(obs_dim=3, action_dim=2, **kwargs)


@pytest.mark.parametrize("kind", ["softmax", "gaussian"])
def test_noise_drawn_in_bulk_samples_the_policy(kind):
    """The rollout's path: one ``noise(key, (n,))`` call, then ``sample_from_noise`` per sample."""
    if kind == "softmax":
        policy = LinearSoftmax(obs_dim=3, num_actions=3)
        params = _softmax_params(policy, seed=6)
    else:
        policy = _gaussian()
        params = _gaussian_params(policy, seed=6)
    obs = jnp.asarray([0.3, -0.1, 0.7])
    key = jax.random.key(4)
    # sample(key) is exactly sample_from_noise(noise(key)).
    np.testing.assert_array_equal(
        np.asarray(policy.sample(params, obs, key)),
        np.asarray(policy.sample_from_noise(params, obs, policy.noise(key))),
    )
    n = 20000
    noise = policy.noise(jax.random.key(5), (n,))
    chex.assert_shape(noise, (n, 3 if kind == "softmax" else 2))
    samples = np.asarray(jax.vmap(policy.sample_from_noise, in_axes=(None, None, 0))(params, obs, noise))
    if kind == "softmax":
        p = np.exp([float(policy.log_prob(params, obs, a)) for a in range(3)])
        np.testing.assert_allclose(np.bincount(samples, minlength=3) / n, p, atol=0.015)
    else:
        mean, std = (np.asarray(x) for x in policy.mean_std(params, obs))
        np.testing.assert_allclose(samples.mean(0), mean, atol=4 * std.max() / np.sqrt(n))
        np.testing.assert_allclose(samples.std(0), std, rtol=0.03)
