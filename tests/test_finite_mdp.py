"""The policy Hessian theorem and the curvature operators on exact finite MDPs.

Random 4-state, 3-action MDPs with γ = 0.9 and a tabular softmax policy give
closed-form ``J(θ)``; its ``jax.hessian`` is the ground truth. The operators of
``sottac_jax.core.curvature`` take plain means over ``N`` samples, so feeding all
``N = S·A`` pairs once with weights ``N·ρ(s,a)·w(s,a)`` gives exact
expectations under the discounted occupancy.
"""

from __future__ import annotations

import dataclasses
import functools

import finite_mdp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sottac_jax.core import curvature
from sottac_jax.core.policies import LinearSoftmax

SEEDS = (0, 1, 2)
RTOL = 1e-10


@functools.lru_cache(maxsize=None)
def _oracle(seed):
    mdp = finite_mdp.random_mdp(seed)
    params = finite_mdp.random_params(mdp, seed=100 + seed)
    return mdp, params, finite_mdp.exact_curvature(mdp, params)


@pytest.fixture(params=SEEDS, ids=lambda s: f"mdp{s}")
def case(request, x64):
    mdp, params, exact = _oracle(request.param)
    return mdp, {"theta": jnp.asarray(params["theta"])}, exact


def _close(actual, expected, rtol=RTOL):
    actual, expected = np.asarray(actual), np.asarray(expected)
    atol = rtol * max(1.0, float(np.max(np.abs(expected))))
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=atol)


# --- the oracle itself --------------------------------------------------------


def test_oracle_bellman_equations(case):
    mdp, params, exact = case
    pi = np.asarray(finite_mdp.probs(params))
    # V = Σ_a π Q and Q = r + γ P V.
    _close(np.sum(pi * exact.q, axis=1), exact.v)
    _close(exact.q, mdp.rewards + mdp.gamma * mdp.transitions @ exact.v)
    # Occupancy flow: d = p0 + γ P_πᵀ d, total mass 1/(1 − γ).
    d = exact.rho.sum(axis=1)
    p_pi = np.einsum("sa,sat->st", pi, mdp.transitions)
    _close(d, mdp.initial + mdp.gamma * p_pi.T @ d)
    _close(d.sum(), 1.0 / (1.0 - mdp.gamma))
    # J = p0ᵀV = Σ ρ r.
    _close(exact.objective, np.sum(exact.rho * mdp.rewards))


def test_oracle_objective_matches_value_iteration(x64):
    """J by iterating the Bellman operator to convergence (no linear solve)."""
    mdp = finite_mdp.random_mdp(7)
    params = finite_mdp.random_params(mdp, seed=8)
    pi = np.asarray(finite_mdp.probs(params))
    v = np.zeros(mdp.num_states)
    for _ in range(400):
        v = np.sum(pi * (mdp.rewards + mdp.gamma * mdp.transitions @ v), axis=1)
    _close(finite_mdp.objective(mdp, params), mdp.initial @ v)


def test_policy_gradient_theorem(case):
    mdp, params, exact = case
    expected = np.einsum("sa,sa,sai->i", exact.rho, exact.q, exact.score)
    _close(exact.gradient, expected)


# --- the policy Hessian theorem ------------------------------------------------


def test_hessian_decomposition(case):
    _, _, exact = case
    _close(exact.hessian, exact.h1 + exact.h2 + exact.h12 + exact.h12.T)


def test_interaction_term_is_not_negligible(case):
    """Guards the decomposition test against a vacuous H12 ≈ 0."""
    _, _, exact = case
    share = np.linalg.norm(exact.h12 + exact.h12.T) / np.linalg.norm(exact.hessian)
    assert share > 0.05


def test_advantage_terms_sum_to_q_terms(case):
    _, _, exact = case
    _close(exact.a1 + exact.a2, exact.h1 + exact.h2)
    # ... though the pieces differ individually.
    assert np.linalg.norm(exact.a1 - exact.h1) > 1e-3 * np.linalg.norm(exact.h1)


def test_h2_negative_semidefinite_and_singular_for_nonnegative_rewards(case):
    mdp, _, exact = case
    assert np.all(mdp.rewards >= 0)
    eigs = np.linalg.eigvalsh(exact.h2)
    scale = np.max(np.abs(eigs))
    assert eigs.max() <= 1e-12 * scale
    assert eigs.min() < -1e-3 * scale
    # Adding a constant to one state's logits leaves π unchanged: H2 is singular.
    for s in range(mdp.num_states):
        shift = np.zeros((mdp.num_states, mdp.num_actions))
        shift[s] = 1.0
        np.testing.assert_allclose(exact.h2 @ shift.ravel(), 0.0, atol=1e-12 * scale)


def test_h1_and_fisher_positive_semidefinite(case):
    _, _, exact = case
    for matrix in (exact.h1, exact.fisher):
        eigs = np.linalg.eigvalsh(matrix)
        assert eigs.min() >= -1e-12 * np.max(np.abs(eigs))


def test_h2_indefinite_when_rewards_change_sign(x64):
    base = finite_mdp.random_mdp(3)
    params = finite_mdp.random_params(base, seed=4)
    # Shifting every reward by c shifts every Q by c / (1 − γ): centre Q at 0.
    shift = (1.0 - base.gamma) * np.median(finite_mdp.exact_curvature(base, params).q)
    mdp = dataclasses.replace(base, rewards=base.rewards - shift)
    exact = finite_mdp.exact_curvature(mdp, params)
    assert np.any(exact.q < 0) and np.any(exact.q > 0)
    eigs = np.linalg.eigvalsh(exact.h2)
    assert eigs.max() > 1e-6 and eigs.min() < -1e-6


# --- sottac_jax.core.curvature fed every (s, a) with exact weights -----------------


def _batch(mdp, exact, which):
    n = mdp.num_pairs
    rho = exact.rho.ravel()
    weights = {
        "q": n * rho * exact.q.ravel(),
        "advantage": n * rho * (exact.q - exact.v[:, None]).ravel(),
        "occupancy": n * rho,
    }[which]
    obs, actions = finite_mdp.all_pairs(mdp)
    return obs, actions, jnp.asarray(weights)


def _probe_vectors(mdp, count=3, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(mdp.num_states, mdp.num_actions)) for _ in range(count)]


def _all_operators(params, obs, actions, w_q, w_adv, w_occ, vs):
    """Exact-weight gradient and every operator applied to each of ``vs [K, S, A]``."""
    num_states, num_actions = params["theta"].shape
    log_prob = LinearSoftmax(obs_dim=num_states, num_actions=num_actions, bias=False).log_prob
    ops = {
        "h1": curvature.h1(log_prob, params, obs, actions, w_q),
        "h2": curvature.h2(log_prob, params, obs, actions, w_q),
        "fisher": curvature.fisher(log_prob, params, obs, actions, w_occ),
        "acgn1": curvature.acgn1(log_prob, params, obs, actions, w_adv),
        "acgn2": curvature.acgn2(log_prob, params, obs, actions, w_q),
    }
    out = {name: jax.vmap(lambda v, op=op: op({"theta": v})["theta"])(vs) for name, op in ops.items()}
    out["gradient"] = curvature.policy_gradient(log_prob, params, obs, actions, w_q)["theta"]
    out["gradient_adv"] = curvature.policy_gradient(log_prob, params, obs, actions, w_adv)["theta"]
    return out


EXACT_MATRICES = {
    "h1": lambda e: e.h1,
    "h2": lambda e: e.h2,
    "fisher": lambda e: e.fisher,
    "acgn1": lambda e: e.a1 + e.a2,  # = H1 + H2 (advantage weights)
    "acgn2": lambda e: e.h2,
}


def _operators_at(mdp, params, exact, vs, fn=_all_operators):
    obs, actions, w_q = _batch(mdp, exact, "q")
    _, _, w_adv = _batch(mdp, exact, "advantage")
    _, _, w_occ = _batch(mdp, exact, "occupancy")
    return fn(params, obs, actions, w_q, w_adv, w_occ, jnp.asarray(vs))


def test_curvature_functions_are_exact(case, variant):
    """Fed every (s, a) with weights N·ρ·(Q, Q − V, 1) they give ∇J, H1, H2, F, A1 + A2 exactly."""
    mdp, params, exact = case
    vs = np.stack(_probe_vectors(mdp))
    out = _operators_at(mdp, params, exact, vs, variant(_all_operators))
    _close(np.ravel(out["gradient"]), exact.gradient)
    # Advantage weights give the same gradient (Σ_a ∇π = 0 per state).
    _close(np.ravel(out["gradient_adv"]), exact.gradient)
    for name, matrix in EXACT_MATRICES.items():
        for k, v in enumerate(vs):
            try:
                _close(np.ravel(out[name][k]), matrix(exact) @ v.ravel())
            except AssertionError as err:
                raise AssertionError(f"{name}: {err}") from None


def test_curvature_functions_rebuild_exact_matrices(case):
    """kfac-jax style, on every basis vector: the dense matrices themselves."""
    mdp, params, exact = case
    basis = np.eye(mdp.num_pairs).reshape(mdp.num_pairs, mdp.num_states, mdp.num_actions)
    out = _operators_at(mdp, params, exact, basis, jax.jit(_all_operators))
    for name, matrix in EXACT_MATRICES.items():
        dense = np.asarray(out[name]).reshape(mdp.num_pairs, -1).T
        _close(dense, matrix(exact))
    # H1 + H2 + H12 + H12ᵀ from the operators' matrices is the exact Hessian.
    h1 = np.asarray(out["h1"]).reshape(mdp.num_pairs, -1).T
    h2 = np.asarray(out["h2"]).reshape(mdp.num_pairs, -1).T
    _close(h1 + h2 + exact.h12 + exact.h12.T, exact.hessian)
    _close(np.asarray(out["acgn1"]).reshape(mdp.num_pairs, -1).T, h1 + h2)


def test_linear_softmax_on_one_hot_states_is_the_tabular_policy(case):
    mdp, params, _ = case
    pol = finite_mdp.policy(mdp)
    obs, actions = finite_mdp.all_pairs(mdp)
    lp = jax.vmap(pol.log_prob, in_axes=(None, 0, 0))(params, obs, actions)
    tab = jax.vmap(finite_mdp.policy_log_prob, in_axes=(None, 0, 0))(params, obs, actions)
    _close(lp, tab)
    _close(np.exp(np.asarray(lp)).reshape(mdp.num_states, mdp.num_actions), finite_mdp.probs(params))


def test_uniform_policy_at_init(x64):
    """At the paper's zero initialisation the exact H2 is −E_ρ[Q (diag π − ππᵀ)] ⊗ e_s."""
    mdp = finite_mdp.random_mdp(5)
    pol = finite_mdp.policy(mdp)
    params = jax.tree.map(lambda x: x.astype(jnp.float64), pol.init(jax.random.key(0)))
    exact = finite_mdp.exact_curvature(mdp, params)
    a = mdp.num_actions
    cov = np.eye(a) / a - np.ones((a, a)) / a**2
    d = exact.rho.sum(axis=1)
    expected = np.zeros_like(exact.h2)
    for s in range(mdp.num_states):
        block = slice(s * a, (s + 1) * a)
        expected[block, block] = -d[s] * np.mean(exact.q[s]) * cov
    _close(exact.h2, expected)
