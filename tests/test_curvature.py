"""Curvature operators against dense ``jax.hessian`` / ``jax.jacobian`` references.

Tiny problems in float64: a LinearSoftmax (obs_dim 3, 3 actions, with bias,
12 parameters) and a GaussianMLP (obs_dim 3, action_dim 2, hidden (5,),
44 parameters), N = 7 samples with weights of both signs. References are
built on the raveled parameter vector:

    J = jacobian(θ ↦ [log π(a_i|s_i)]_i)          [N, D]
    g = Jᵀ w / N,   H1 = Jᵀ diag(w) J / N,   F = Jᵀ J / N
    H2 = hessian(θ ↦ mean_i w_i log π(a_i|s_i))   [D, D]
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import chex
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import X64_AT_START, dense_from_operator, ravel, to_float64

from sottac_jax.core import curvature
from sottac_jax.core.policies import GaussianMLP, LinearSoftmax

N = 7
RTOL = 1e-10


@dataclasses.dataclass(frozen=True)
class Problem:
    policy: Any
    params: Any
    obs: jax.Array
    actions: jax.Array
    weights: jax.Array

    @property
    def log_prob(self) -> Callable:
        return self.policy.log_prob

    def unravel(self, flat):
        return jax.flatten_util.ravel_pytree(self.params)[1](flat)

    @property
    def dim(self) -> int:
        return ravel(self.params).shape[0]

    def flat_log_probs(self, flat):
        return jax.vmap(self.log_prob, in_axes=(None, 0, 0))(self.unravel(flat), self.obs, self.actions)

    # Dense references, computed once per problem (see ``_dense_references``).

    def jacobian(self) -> np.ndarray:
        return _dense_references(self)["jacobian"]

    def dense(self, name: str) -> np.ndarray:
        return _dense_references(self)[name]

    def operator(self, name: str, params=None, weights=None):
        params = self.params if params is None else params
        weights = self.weights if weights is None else weights
        if name == "fisher":
            return curvature.fisher(self.log_prob, params, self.obs, self.actions)
        fn = getattr(curvature, name)
        return fn(self.log_prob, params, self.obs, self.actions, weights)


def _softmax_problem(seed=0) -> Problem:
    rng = np.random.default_rng(seed)
    policy = LinearSoftmax(obs_dim=3, num_actions=3)
    params = {"theta": jnp.asarray(0.7 * rng.normal(size=(4, 3)))}
    return Problem(
        policy=policy,
        params=params,
        obs=jnp.asarray(rng.normal(size=(N, 3))),
        actions=jnp.asarray(rng.integers(0, 3, size=N)),
        weights=jnp.asarray(rng.normal(size=N)),
    )


def _gaussian_params(policy: GaussianMLP, seed: int):
    """Initial parameters moved off the init so that μ, σ vary with the state."""
    params = to_float64(policy.init(jax.random.key(seed)))
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    noise = 0.3 * np.random.default_rng(seed).normal(size=flat.shape)
    return unravel(flat + noise)


def _gaussian_problem(seed=0) -> Problem:
    rng = np.random.default_rng(seed + 1000)
    policy = GaussianMLP(obs_dim=3, action_dim=2, hidden=(5,), std_min=0.05, std_max=2.0, init_std=0.5)
    return Problem(
        policy=policy,
        params=_gaussian_params(policy, seed),
        obs=jnp.asarray(rng.normal(size=(N, 3))),
        actions=jnp.asarray(0.7 * rng.normal(size=(N, 2))),
        weights=jnp.asarray(rng.normal(size=N)),
    )


_REFERENCES: dict[int, tuple[Problem, dict[str, np.ndarray]]] = {}


def _dense_references(problem: Problem) -> dict[str, np.ndarray]:
    key = id(problem)
    if key not in _REFERENCES:
        flat = ravel(problem.params)
        with jax.enable_x64(True):
            jac = np.asarray(jax.jit(jax.jacobian(problem.flat_log_probs))(flat))
            h2 = np.asarray(
                jax.jit(jax.hessian(lambda x: jnp.mean(problem.weights * problem.flat_log_probs(x))))(flat)
            )
        w = np.asarray(problem.weights)
        h1 = jac.T @ (w[:, None] * jac) / N
        # The problem is kept alive with its references so that its id is never reused.
        _REFERENCES[key] = problem, {
            "jacobian": jac,
            "h1": h1,
            "h2": h2,
            "fisher": jac.T @ jac / N,
            "acgn1": h1 + h2,
            "acgn2": h2,
        }
    return _REFERENCES[key][1]


@functools.lru_cache(maxsize=None)
def _cached_problem(name: str) -> Problem:
    with jax.enable_x64(True):
        return PROBLEMS[name]()


PROBLEMS = {"softmax": _softmax_problem, "gaussian": _gaussian_problem}
OPERATORS = ("h1", "h2", "fisher", "acgn1", "acgn2")


@pytest.fixture(params=sorted(PROBLEMS))
def problem(request, x64) -> Problem:
    return _cached_problem(request.param)


def _close(actual, expected, rtol=RTOL):
    actual, expected = np.asarray(actual), np.asarray(expected)
    atol = rtol * max(1.0, float(np.max(np.abs(expected))))
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=atol)


def _random_tangent(problem: Problem, seed: int):
    return problem.unravel(jnp.asarray(np.random.default_rng(seed).normal(size=problem.dim)))


def _apply_all(log_prob, params, obs, actions, weights, v):
    """The policy gradient and every operator applied to ``v``, in one trace."""
    out = {"gradient": curvature.policy_gradient(log_prob, params, obs, actions, weights)}
    for name in OPERATORS:
        if name == "fisher":
            out[name] = curvature.fisher(log_prob, params, obs, actions)(v)
        else:
            out[name] = getattr(curvature, name)(log_prob, params, obs, actions, weights)(v)
    return out


@functools.lru_cache(maxsize=None)
def _apply_all_for(policy):
    """One function object per policy, so that ``jax.jit`` of it compiles once per module."""
    return functools.partial(_apply_all, policy.log_prob)


def _apply(problem: Problem, v, fn=None):
    fn = _apply_all_for(problem.policy) if fn is None else fn
    return fn(problem.params, problem.obs, problem.actions, problem.weights, v)


def test_problem_is_not_degenerate(problem):
    """The log-std must not sit on a clip boundary, or part of the model is flat."""
    jac = problem.jacobian()
    assert np.linalg.matrix_rank(jac) == min(jac.shape)
    if isinstance(problem.policy, GaussianMLP):
        std = jax.vmap(problem.policy.mean_std, in_axes=(None, 0))(problem.params, problem.obs)[1]
        assert np.all(std > problem.policy.std_min) and np.all(std < problem.policy.std_max)
    for name in OPERATORS:
        assert np.linalg.norm(problem.dense(name)) > 1e-2, name


def test_operators_match_dense(problem, variant):
    """g and every ``H v`` against the dense references, under jit and eagerly."""
    fn = variant(_apply_all_for(problem.policy))
    # One probe vector: the basis-vector tests below check the whole matrices (jitted).
    v = _random_tangent(problem, 0)
    out = _apply(problem, v, fn)
    chex.assert_trees_all_equal_shapes_and_dtypes(out["gradient"], problem.params)
    _close(ravel(out["gradient"]), problem.jacobian().T @ np.asarray(problem.weights) / N)
    for name in OPERATORS:
        chex.assert_trees_all_equal_shapes_and_dtypes(out[name], problem.params)
        try:
            _close(ravel(out[name]), problem.dense(name) @ np.asarray(ravel(v)))
        except AssertionError as err:
            raise AssertionError(f"{name}: {err}") from None


def test_operators_dense_from_basis_vectors(problem):
    """kfac-jax style: each operator on every basis vector rebuilds the dense matrix."""
    fn = jax.jit(_apply_all_for(problem.policy))
    columns = [_apply(problem, problem.unravel(e), fn) for e in jnp.eye(problem.dim)]
    for name in OPERATORS:
        matrix = np.stack([np.asarray(ravel(c[name])) for c in columns], axis=1)
        _close(matrix, problem.dense(name))
        _close(matrix, matrix.T)


def test_operator_builders_apply_to_many_vectors(problem):
    """A built operator is reusable: the kfac-style loop over one linearisation."""
    for name in ("h1", "acgn1"):
        matrix = dense_from_operator(problem.operator(name), problem.params)
        _close(matrix, problem.dense(name))


def test_operators_vmap_over_basis(problem):
    basis = jax.vmap(problem.unravel)(jnp.eye(problem.dim))
    fn = _apply_all_for(problem.policy)
    out = jax.jit(jax.vmap(fn, in_axes=(None, None, None, None, 0)))(
        problem.params, problem.obs, problem.actions, problem.weights, basis
    )
    for name in OPERATORS:
        _close(np.asarray(jax.vmap(ravel)(out[name])).T, problem.dense(name))


def test_operators_are_symmetric_and_linear(problem):
    fn = jax.jit(_apply_all_for(problem.policy))
    u, v = _random_tangent(problem, 10), _random_tangent(problem, 11)
    combo = jax.tree.map(lambda a, b: 2.0 * a - 3.0 * b, u, v)
    hu, hv, hcombo = (_apply(problem, x, fn) for x in (u, v, combo))
    for name in OPERATORS:
        uhv = float(jnp.vdot(ravel(u), ravel(hv[name])))
        vhu = float(jnp.vdot(ravel(v), ravel(hu[name])))
        assert abs(uhv - vhu) <= 1e-10 * max(1.0, abs(uhv)), name
        _close(ravel(hcombo[name]), 2.0 * ravel(hu[name]) - 3.0 * ravel(hv[name]))


def test_acgn1_is_h1_plus_h2_and_acgn2_is_h2(problem):
    out = _apply(problem, _random_tangent(problem, 3), jax.jit(_apply_all_for(problem.policy)))
    _close(ravel(out["acgn1"]), ravel(out["h1"]) + ravel(out["h2"]))
    _close(ravel(out["acgn2"]), ravel(out["h2"]))


def test_likelihood_ratio_surrogate_gradient_is_policy_gradient(problem):
    surrogate = curvature.likelihood_ratio_surrogate(
        problem.log_prob, problem.params, problem.obs, problem.actions, problem.weights
    )
    g = curvature.policy_gradient(problem.log_prob, problem.params, problem.obs, problem.actions, problem.weights)
    _close(ravel(jax.grad(surrogate)(problem.params)), ravel(g))
    _close(surrogate(problem.params), jnp.mean(problem.weights))


def test_fisher_weights(problem):
    """Default weights are ones; explicit weights give the weighted outer product (= H1)."""
    v = _random_tangent(problem, 5)
    ones = curvature.fisher(problem.log_prob, problem.params, problem.obs, problem.actions, jnp.ones(N))
    _close(ravel(ones(v)), problem.dense("fisher") @ np.asarray(ravel(v)))
    weighted = curvature.fisher(problem.log_prob, problem.params, problem.obs, problem.actions, problem.weights)
    _close(ravel(weighted(v)), problem.dense("h1") @ np.asarray(ravel(v)))
    eigs = np.linalg.eigvalsh(problem.dense("fisher"))
    assert eigs.min() >= -1e-12 * eigs.max()


def test_h2_negative_semidefinite_for_softmax_with_positive_weights(x64):
    """∇²log π is NSD for the (log-concave) softmax."""
    p = _softmax_problem(seed=3)
    p = dataclasses.replace(p, weights=jnp.abs(p.weights))
    eigs = np.linalg.eigvalsh(dense_from_operator(p.operator("h2"), p.params))
    assert eigs.max() <= 1e-12 * np.abs(eigs).max()
    assert eigs.min() < -1e-3


def test_operators_are_linear_in_weights(problem):
    fn = jax.jit(_apply_all_for(problem.policy))
    v = _random_tangent(problem, 6)
    w2 = jnp.asarray(np.random.default_rng(7).normal(size=N))
    out1 = _apply(problem, v, fn)
    out2 = _apply(dataclasses.replace(problem, weights=w2), v, fn)
    out12 = _apply(dataclasses.replace(problem, weights=problem.weights + 2.0 * w2), v, fn)
    for name in ("gradient", "h1", "h2", "acgn1", "acgn2"):
        _close(ravel(out12[name]), ravel(out1[name]) + 2.0 * ravel(out2[name]))


def test_weights_are_not_differentiated(problem):
    """Weights that depend on θ (e.g. from a critic sharing θ) are held fixed."""
    v = _random_tangent(problem, 8)

    def weights_of(params):
        return problem.weights * (1.0 + 0.5 * jnp.tanh(ravel(params).sum()))

    expected = ravel(problem.operator("h2", weights=weights_of(problem.params))(v))

    def surrogate_with_theta_weights(params):
        return curvature.weighted_log_prob_surrogate(problem.log_prob, problem.obs, problem.actions, weights_of(params))(
            params
        )

    hv = curvature.hessian_operator(surrogate_with_theta_weights, problem.params)(v)
    _close(ravel(hv), expected)


def test_operators_vmap_over_parameter_sets(x64):
    """A batch of Gaussian MLP parameters (different seeds), weights and tangents: vmap vs a loop."""
    base = _cached_problem("gaussian")
    seeds = (0, 1, 2)
    params = [_gaussian_params(base.policy, s) for s in seeds]
    weights = [jnp.asarray(np.random.default_rng(50 + s).normal(size=N)) for s in seeds]
    tangents = [_random_tangent(base, 20 + s) for s in seeds]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731

    fn = _apply_all_for(base.policy)
    batched = jax.jit(jax.vmap(fn, in_axes=(0, None, None, 0, 0)))(
        stack(params), base.obs, base.actions, stack(weights), stack(tangents)
    )
    single = jax.jit(fn)
    for i in range(len(seeds)):
        expected = single(params[i], base.obs, base.actions, weights[i], tangents[i])
        for name in ("gradient",) + OPERATORS:
            _close(ravel(jax.tree.map(lambda x: x[i], batched[name])), ravel(expected[name]))
    # The lanes really differ.
    lane0, lane1 = (ravel(jax.tree.map(lambda x: x[i], batched["h2"])) for i in (0, 1))
    assert np.linalg.norm(lane0 - lane1) > 1e-3


def _float32(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def test_operators_keep_float32():
    """Outside x64 the default float32 flows through unchanged (optax-style dtype check)."""
    p64 = _cached_problem("softmax")
    with jax.enable_x64(True):
        v64 = _random_tangent(p64, 0)
    with jax.enable_x64(False):
        params, obs, weights = _float32(p64.params), _float32(p64.obs), _float32(p64.weights)
        v = _float32(v64)
        assert params["theta"].dtype == jnp.float32
        out = jax.jit(_apply_all_for(p64.policy))(params, obs, p64.actions.astype(jnp.int32), weights, v)
    for name in ("gradient",) + OPERATORS:
        chex.assert_trees_all_equal_shapes_and_dtypes(out[name], params)
    with jax.enable_x64(True):
        np.testing.assert_allclose(ravel(out["h2"]), p64.dense("h2") @ np.asarray(ravel(v64)), rtol=1e-4, atol=1e-5)


def test_float64_weights_with_float32_params(x64):
    """Under x64, float64 weights (or fisher's default ones) with float32 parameters.

    Regression: the outer-product operators (h1, fisher) passed a float64
    cotangent to the float32 transpose and raised a TypeError.
    """
    p64 = _cached_problem("softmax")
    params32, obs32 = _float32(p64.params), _float32(p64.obs)
    v = _random_tangent(p64, 0)
    out = jax.jit(_apply_all_for(p64.policy))(params32, obs32, p64.actions, p64.weights, _float32(v))
    for name in OPERATORS:
        chex.assert_trees_all_equal_dtypes(out[name], params32)
        np.testing.assert_allclose(ravel(out[name]), p64.dense(name) @ np.asarray(ravel(v)), rtol=1e-4, atol=1e-5)


def test_mismatched_batch_shapes_are_rejected(x64):
    p = _softmax_problem()
    with pytest.raises(AssertionError):
        curvature.h2(p.log_prob, p.params, p.obs, p.actions[:-1], p.weights)
    with pytest.raises(AssertionError):
        curvature.h1(p.log_prob, p.params, p.obs, p.actions, p.weights[:-1])
    with pytest.raises(AssertionError):
        curvature.policy_gradient(p.log_prob, p.params, p.obs, p.actions, p.weights[:, None])


def test_x64_is_scoped_to_its_tests():
    """Runs after the float64 tests above: the session default is back (float32 for the trainer tests)."""
    assert bool(jax.config.jax_enable_x64) == X64_AT_START
    if not X64_AT_START:
        assert jnp.zeros(()).dtype == jnp.float32
