"""The Gauss-Newton part of ``H2`` against dense Jacobians and Hessians, for every policy.

``log π_i = ℓ_i(z_i(θ))`` with ``z`` the distribution's parameters, so
``∇²log π_i = J_iᵀ ∇²_z ℓ_i J_i + Σ_k ∂_{z_k}ℓ_i ∇²z_{i,k}``; ``curvature.gauss_newton`` is the
first term's weighted mean, checked here against ``jax.jacobian`` / ``jax.hessian`` of the
flattened parameters, and ``h2`` minus it against the second term built the same way.
"""

from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from sottac_jax.core import curvature
from sottac_jax.core.policies import GaussianMLP, LinearSoftmax, SoftmaxMLP

N = 6
POLICIES = {
    "linear-softmax": LinearSoftmax(obs_dim=3, num_actions=3),
    "softmax-mlp": SoftmaxMLP(obs_dim=3, num_actions=3, hidden=(4,)),
    "gaussian-state-std": GaussianMLP(obs_dim=3, action_dim=2, hidden=(4,), std_min=0.05, std_max=5.0),
    "gaussian-free-std": GaussianMLP(obs_dim=3, action_dim=2, hidden=(4,), std_min=0.05, std_max=5.0,
                                     state_std=False),
}

pytestmark = pytest.mark.usefixtures("x64")


def _problem(policy, seed=0):
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), policy.init(jax.random.PRNGKey(seed)))
    # Move off the initial point (zero logits, tiny last layer), where the network's curvature is near zero.
    params = jax.tree.map(lambda x: x + 0.3 * jnp.asarray(rng.normal(size=x.shape)), params)
    obs = jnp.asarray(rng.normal(size=(N, 3)))
    if policy.discrete:
        actions = jnp.asarray(rng.integers(0, 3, size=N))
    else:
        actions = jnp.asarray(rng.normal(size=(N, 2)))
    weights = jnp.asarray(rng.uniform(0.2, 2.0, size=N))
    return params, obs, actions, weights


def _dense(policy, params, obs, actions, weights):
    """``(GN, remainder)`` as ``[D, D]`` matrices, from each sample's dense Jacobian and Hessians."""
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    unravel_z = jax.flatten_util.ravel_pytree(policy.outputs(params, obs[0]))[1]

    def one(o, a):
        z_of = lambda x: jax.flatten_util.ravel_pytree(policy.outputs(unravel(x), o))[0]  # noqa: E731
        ell = lambda zz: policy.output_log_prob(unravel_z(zz), a)  # noqa: E731
        z = z_of(flat)
        jac = jax.jacobian(z_of)(flat)
        return jac.T @ jax.hessian(ell)(z) @ jac, jnp.einsum("k,kde->de", jax.grad(ell)(z), jax.hessian(z_of)(flat))

    gn, rest = jax.jit(jax.vmap(one))(obs, actions)
    w = np.asarray(weights)[:, None, None] / N
    return np.sum(w * np.asarray(gn), axis=0), np.sum(w * np.asarray(rest), axis=0)


def _matrix(operator, params):
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    apply = jax.jit(jax.vmap(lambda e: jax.flatten_util.ravel_pytree(operator(unravel(e)))[0]))
    return np.asarray(apply(jnp.eye(flat.size))).T


@pytest.mark.parametrize("name", POLICIES)
def test_outputs_give_the_log_prob(name):
    policy = POLICIES[name]
    params, obs, actions, _ = _problem(policy)
    both = jax.jit(jax.vmap(lambda o, a: (policy.output_log_prob(policy.outputs(params, o), a),
                                          policy.log_prob(params, o, a))))  # one program, not N eager traces
    via_outputs, direct = both(obs, actions)
    np.testing.assert_array_equal(np.asarray(via_outputs), np.asarray(direct))


@pytest.mark.parametrize("name", POLICIES)
def test_gauss_newton_part_and_remainder_match_dense(name):
    policy = POLICIES[name]
    params, obs, actions, weights = _problem(policy)
    gn_dense, rest_dense = _dense(policy, params, obs, actions, weights)
    gn = _matrix(curvature.gauss_newton(policy.outputs, policy.output_log_prob, params, obs, actions, weights),
                 params)
    h2 = _matrix(curvature.h2(policy.log_prob, params, obs, actions, weights), params)
    np.testing.assert_allclose(gn, gn_dense, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(h2 - gn, rest_dense, rtol=1e-8, atol=1e-11)
    if name == "linear-softmax":  # logits linear in θ: no network curvature
        np.testing.assert_allclose(h2, gn, atol=1e-12)
    else:
        assert np.abs(rest_dense).max() > 1e-3 * np.abs(gn_dense).max()
    if policy.discrete:  # ℓ concave in the logits: the weighted GN part is negative semi-definite
        assert np.linalg.eigvalsh((gn + gn.T) / 2).max() <= 1e-10


def test_the_batch_figures_are_the_dense_spectra_and_directions():
    """``curvature_study.batch_figures`` with as many Lanczos steps as parameters: exact extremes."""
    from sottac_jax.actors.actor_rule import ActorBatch
    from sottac_jax.analysis.curvature_study import batch_figures

    policy = POLICIES["softmax-mlp"]
    params, obs, actions, _ = _problem(policy, seed=3)
    rng = np.random.default_rng(3)
    batch = ActorBatch(obs=obs, actions=actions, advantages=jnp.asarray(rng.normal(size=N)),
                       q_values=jnp.asarray(rng.normal(size=N) - 1.0), occupancy=jnp.asarray(0.9 ** np.arange(N)))
    dim = jax.flatten_util.ravel_pytree(params)[0].size
    got = batch_figures(policy, params, batch, -5.0, 0.1, q_baseline="batch_min", max_iters=4 * dim,
                        lanczos_iters=dim)
    shift = -float(jnp.min(batch.q_values))
    w = batch.occupancy * (batch.q_values + shift)
    gn, rest = _dense(policy, params, obs, actions, w)
    h2 = gn + rest
    fisher_gn, _ = _dense(policy, params, obs, actions, batch.occupancy)
    eig = lambda m: np.linalg.eigvalsh((m + m.T) / 2)  # noqa: E731
    np.testing.assert_allclose(float(got["shift"]), shift, rtol=1e-12)
    for name, m in (("h2", h2), ("gn", gn), ("rest", rest)):
        np.testing.assert_allclose([float(got[f"{name}_min"]), float(got[f"{name}_max"])], eig(m)[[0, -1]],
                                   rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(float(got["fisher_gn_max"]), -eig(fisher_gn)[0], rtol=1e-6)
    flat_logp = jax.jacobian(lambda x: jax.vmap(policy.log_prob, in_axes=(None, 0, 0))(
        jax.flatten_util.ravel_pytree(params)[1](x), obs, actions))(jax.flatten_util.ravel_pytree(params)[0])
    jac = np.asarray(flat_logp)
    g = jac.T @ np.asarray(batch.occupancy * batch.advantages) / N
    fisher = jac.T @ (np.asarray(batch.occupancy)[:, None] * jac) / N
    d_acgn2 = -np.linalg.solve(h2 - 5.0 * np.eye(dim), g)
    d_npg = np.linalg.solve(fisher + 0.1 * np.eye(dim), g)
    cos = lambda a, b: a @ b / np.linalg.norm(a) / np.linalg.norm(b)  # noqa: E731
    assert not bool(got["acgn2_rejected"])
    np.testing.assert_allclose(float(got["cos_acgn2_npg"]), cos(d_acgn2, d_npg), rtol=1e-6)
    np.testing.assert_allclose(float(got["cos_acgn2_grad"]), cos(d_acgn2, g), rtol=1e-6)
    np.testing.assert_allclose(float(got["cos_npg_grad"]), cos(d_npg, g), rtol=1e-6)


@pytest.mark.parametrize("name", ["softmax-mlp", "gaussian-free-std"])
def test_acgn2_gn_steps_along_the_damped_gauss_newton_solution(name):
    """``acgn2_gn``: ``θ − α (GN + λI)⁻¹ g`` with GN the batch-min-shifted Q's Gauss-Newton part."""
    from sottac_jax.actors.actor_rule import ActorBatch
    from sottac_jax.actors.methods import actor_step

    policy = POLICIES[name]
    params, obs, actions, _ = _problem(policy, seed=5)
    rng = np.random.default_rng(5)
    batch = ActorBatch(obs=obs, actions=actions, advantages=jnp.asarray(rng.normal(size=N)),
                       q_values=jnp.asarray(rng.normal(size=N)), occupancy=jnp.ones(N))
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    w = batch.q_values - jnp.min(batch.q_values)
    gn, _ = _dense(policy, params, obs, actions, w)
    logp = jax.vmap(policy.log_prob, in_axes=(None, 0, 0))
    g = np.asarray(jax.grad(lambda x: jnp.mean(batch.advantages * logp(unravel(x), obs, actions)))(flat))
    damping = -(np.abs(np.linalg.eigvalsh((gn + gn.T) / 2)).max() + 1.0)
    new, info = actor_step("acgn2_gn", policy.log_prob, params, batch, step_size=0.5, policy=policy,
                           damping=float(damping), max_iters=4 * flat.size, cg_tol=1e-12)
    assert not bool(info["rejected"])
    want = flat - 0.5 * np.linalg.solve(gn + damping * np.eye(flat.size), g)
    np.testing.assert_allclose(np.asarray(jax.flatten_util.ravel_pytree(new)[0]), want, rtol=1e-7, atol=1e-10)
    with pytest.raises(ValueError, match="acgn2_gn reads the policy's outputs"):
        actor_step("acgn2_gn", policy.log_prob, params, batch, damping=float(damping))
