"""Matrix-free solvers against dense linear algebra, on pytrees, in float64.

The operator is a dense matrix ``A [7, 7]`` acting on the pytree
``{"a": [3], "b": [2, 2]}`` through ``ravel_pytree``.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ravel

from sottac_jax.core import solvers

DIM = 7


def _template():
    return {"a": jnp.zeros(3), "b": jnp.zeros((2, 2))}


def _unravel(flat):
    return jax.flatten_util.ravel_pytree(_template())[1](flat)


def _matvec(matrix):
    matrix = jnp.asarray(matrix)
    return lambda v: _unravel(matrix @ ravel(v))


def _spd(seed, dim=DIM, condition=20.0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    eigs = np.geomspace(1.0, condition, dim)
    return (q * eigs) @ q.T, eigs


def _indefinite(seed, dim=DIM):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    eigs = np.array([-2.0, -0.5, 0.5, 1.0, 2.0, 3.0, 4.0])[:dim]
    return (q * eigs) @ q.T, eigs


def _rhs(seed, dim=DIM):
    return np.random.default_rng(seed).normal(size=dim)


# Jitted drivers with the matrix as an argument (not a closed-over constant), so
# that each static configuration compiles once for the whole module.


@functools.partial(jax.jit, static_argnames=("max_iters", "tol"))
def _cg(matrix, b, *, max_iters, tol=1e-10):
    x, info = solvers.conjugate_gradient(_matvec(matrix), _unravel(b), max_iters=max_iters, tol=tol)
    return ravel(x), info


@functools.partial(jax.jit, static_argnames=("num_iters",))
def _inner(matrix, b, step_size, *, num_iters):
    x, info = solvers.inner_iteration(_matvec(matrix), _unravel(b), step_size=step_size, num_iters=num_iters)
    return ravel(x), info


@functools.partial(jax.jit, static_argnames=("num_iters",))
def _lanczos(matrix, start, *, num_iters):
    return solvers.lanczos_extreme_eigenvalues(_matvec(matrix), _unravel(start), num_iters=num_iters)


def _rayleigh(matrix, x):
    x = np.asarray(x)
    return x @ matrix @ x / (x @ x)


pytestmark = pytest.mark.usefixtures("x64")


def _solve(matrix, b):
    return np.linalg.solve(matrix, b)


# --- with and without jit -----------------------------------------------------


def test_solvers_with_and_without_jit(variant):
    """One solve of each kind, traced under jit and run eagerly, against dense results."""
    matrix, eigs = _spd(0)
    indefinite, _ = _indefinite(0)
    b = _rhs(10)

    @variant
    def run(m, m_indefinite, b, eta):
        op = _matvec(m)
        return (
            solvers.conjugate_gradient(op, _unravel(b), max_iters=30, tol=1e-12),
            solvers.inner_iteration(op, _unravel(b), step_size=eta, num_iters=3),
            solvers.lanczos_extreme_eigenvalues(_matvec(m_indefinite), _unravel(b), num_iters=DIM),
        )

    (x, info), (y, inner_info), lanczos = run(jnp.asarray(matrix), jnp.asarray(indefinite), jnp.asarray(b), 0.05)
    chex.assert_trees_all_equal_shapes_and_dtypes(x, _template())
    chex.assert_trees_all_equal_shapes_and_dtypes(y, _template())
    np.testing.assert_allclose(ravel(x), _solve(matrix, b), rtol=1e-9, atol=1e-10)
    assert not info.nonpositive_curvature
    expected_y = (np.eye(DIM) - np.linalg.matrix_power(np.eye(DIM) - 0.05 * matrix, 3)) @ _solve(matrix, b)
    np.testing.assert_allclose(ravel(y), expected_y, rtol=1e-10, atol=1e-12)
    eig_indefinite = np.linalg.eigvalsh(indefinite)
    np.testing.assert_allclose(float(lanczos.min_eigenvalue), eig_indefinite[0], rtol=1e-9)
    np.testing.assert_allclose(float(lanczos.max_eigenvalue), eig_indefinite[-1], rtol=1e-9)


# --- conjugate gradient -------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cg_matches_dense_solve(seed):
    matrix, _ = _spd(seed)
    b = _rhs(10 + seed)
    x, info = _cg(jnp.asarray(matrix), jnp.asarray(b), max_iters=50, tol=1e-12)
    np.testing.assert_allclose(x, _solve(matrix, b), rtol=1e-9, atol=1e-10)
    assert not info.nonpositive_curvature
    # Exact arithmetic needs at most DIM iterations; allow a little round-off.
    assert 1 <= int(info.iterations) <= DIM + 2
    residual = np.linalg.norm(b - matrix @ np.asarray(x))
    assert float(info.residual_norm) <= 1e-11 * np.linalg.norm(b)
    np.testing.assert_allclose(float(info.residual_norm), residual, atol=1e-11)
    np.testing.assert_allclose(float(info.rayleigh), _rayleigh(matrix, x), rtol=1e-10)


def test_cg_minimises_quadratic_over_krylov_space():
    """After k steps CG minimises ½xᵀAx − bᵀx over span{b, Ab, …, A^{k−1}b}."""
    matrix, _ = _spd(3, condition=100.0)
    b = _rhs(4)
    for k in (1, 2, 3):
        x, info = _cg(jnp.asarray(matrix), jnp.asarray(b), max_iters=k, tol=0.0)
        assert int(info.iterations) == k
        krylov = np.stack([np.linalg.matrix_power(matrix, j) @ b for j in range(k)], axis=1)
        coeffs = np.linalg.solve(krylov.T @ matrix @ krylov, krylov.T @ b)
        np.testing.assert_allclose(x, krylov @ coeffs, rtol=1e-8, atol=1e-10)
        # The reported Rayleigh quotient and residual are those of the (partial) iterate.
        np.testing.assert_allclose(float(info.rayleigh), _rayleigh(matrix, x), rtol=1e-10)
        np.testing.assert_allclose(float(info.residual_norm), np.linalg.norm(b - matrix @ np.asarray(x)), rtol=1e-8)


def test_cg_stops_at_tolerance():
    matrix, _ = _spd(5, condition=1e3)
    b = _rhs(6)
    loose, info_loose = _cg(jnp.asarray(matrix), jnp.asarray(b), max_iters=50, tol=1e-2)
    _, info_tight = _cg(jnp.asarray(matrix), jnp.asarray(b), max_iters=50, tol=1e-12)
    assert int(info_loose.iterations) < int(info_tight.iterations)
    assert float(info_loose.residual_norm) <= 1e-2 * np.linalg.norm(b)
    np.testing.assert_allclose(
        float(info_loose.residual_norm), np.linalg.norm(b - matrix @ np.asarray(loose)), rtol=1e-6, atol=1e-11
    )


def test_cg_zero_rhs_returns_zero():
    matrix, _ = _spd(0)
    x, info = _cg(jnp.asarray(matrix), jnp.zeros(DIM), max_iters=50, tol=1e-12)
    np.testing.assert_array_equal(x, 0.0)
    assert int(info.iterations) == 0
    assert not info.nonpositive_curvature
    assert np.isfinite(float(info.rayleigh))


def test_cg_flags_negative_curvature_at_first_direction():
    matrix, _ = _indefinite(0)
    _, eigvecs = np.linalg.eigh(matrix)
    b = eigvecs[:, 0] + 0.1 * eigvecs[:, -1]
    assert b @ matrix @ b < 0
    x, info = _cg(jnp.asarray(matrix), jnp.asarray(b), max_iters=50, tol=1e-12)
    assert bool(info.nonpositive_curvature)
    assert int(info.iterations) == 1
    np.testing.assert_array_equal(x, 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_cg_flags_negative_curvature_and_keeps_previous_iterate(seed):
    """On an indefinite A with bᵀAb > 0 the bad direction comes later; x is the iterate before it."""
    matrix, _ = _indefinite(seed)
    _, eigvecs = np.linalg.eigh(matrix)
    b = _rhs(20 + seed)
    b = b + 2.0 * eigvecs[:, -1] * np.linalg.norm(b)
    assert b @ matrix @ b > 0
    x, info = _cg(jnp.asarray(matrix), jnp.asarray(b), max_iters=50, tol=1e-12)
    assert bool(info.nonpositive_curvature)
    k = int(info.iterations)
    assert 2 <= k <= DIM
    before, info_before = jax.jit(
        lambda m, b: solvers.conjugate_gradient(_matvec(m), _unravel(b), max_iters=k - 1, tol=0.0)
    )(jnp.asarray(matrix), jnp.asarray(b))
    assert not info_before.nonpositive_curvature
    np.testing.assert_allclose(x, ravel(before), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(float(info.residual_norm), float(info_before.residual_norm), rtol=1e-12)
    # The kept iterate has positive curvature and is reported correctly.
    assert _rayleigh(matrix, x) > 0
    np.testing.assert_allclose(float(info.rayleigh), _rayleigh(matrix, x), rtol=1e-10)


def test_cg_flags_singular_direction():
    """pᵀAp = 0 counts as non-positive curvature."""
    matrix = np.diag([1.0, 2.0, 0.0, 3.0, 4.0, 5.0, 6.0])
    b = np.zeros(DIM)
    b[2] = 1.0
    _, info = _cg(jnp.asarray(matrix), jnp.asarray(b), max_iters=50, tol=1e-12)
    assert bool(info.nonpositive_curvature)


def test_cg_validation():
    with pytest.raises(ValueError, match="max_iters"):
        solvers.conjugate_gradient(lambda v: v, _template(), max_iters=0)
    with pytest.raises(ValueError, match="tol"):
        solvers.conjugate_gradient(lambda v: v, _template(), max_iters=3, tol=-1.0)


# --- inner iteration (paper eq. 10) ------------------------------------------


@pytest.mark.parametrize("num_iters", [1, 2, 5, 20])
def test_inner_iteration_is_richardson_polynomial(num_iters):
    """``x_k = (I − (I − ηA)^k) A⁻¹ b`` exactly."""
    matrix, eigs = _spd(1, condition=5.0)
    b = _rhs(2)
    eta = 1.0 / eigs.max()
    x, info = _inner(jnp.asarray(matrix), jnp.asarray(b), eta, num_iters=num_iters)
    contraction = np.linalg.matrix_power(np.eye(DIM) - eta * matrix, num_iters)
    expected = (np.eye(DIM) - contraction) @ _solve(matrix, b)
    np.testing.assert_allclose(x, expected, rtol=1e-10, atol=1e-12)
    assert int(info.iterations) == num_iters
    np.testing.assert_allclose(float(info.residual_norm), np.linalg.norm(b - matrix @ expected), rtol=1e-8)
    np.testing.assert_allclose(float(info.rayleigh), _rayleigh(matrix, expected), rtol=1e-10)
    assert not info.nonpositive_curvature


def test_inner_iteration_converges_to_dense_solve():
    matrix, eigs = _spd(7, condition=10.0)
    b = _rhs(8)
    x, info = _inner(jnp.asarray(matrix), jnp.asarray(b), 1.0 / eigs.max(), num_iters=400)
    np.testing.assert_allclose(x, _solve(matrix, b), rtol=1e-9, atol=1e-10)
    assert float(info.residual_norm) < 1e-9


def test_inner_iteration_diverges_for_too_large_step():
    """Richardson needs η < 2/λ_max: the residual grows otherwise."""
    matrix, eigs = _spd(7, condition=10.0)
    b = _rhs(8)
    _, info = _inner(jnp.asarray(matrix), jnp.asarray(b), 2.5 / eigs.max(), num_iters=20)
    assert float(info.residual_norm) > 10 * np.linalg.norm(b)


def test_inner_iteration_flags_negative_definite_operator():
    matrix, _ = _spd(0)
    x, info = _inner(jnp.asarray(-matrix), jnp.asarray(_rhs(1)), 0.05, num_iters=5)
    assert bool(info.nonpositive_curvature)
    assert float(info.rayleigh) < 0
    np.testing.assert_allclose(float(info.rayleigh), _rayleigh(-matrix, x), rtol=1e-10)


def test_inner_iteration_zero_rhs_is_not_flagged():
    """Regression: x = 0 has no Rayleigh quotient; it used to be flagged (0 ≤ 0) unlike CG."""
    matrix, _ = _spd(0)
    x, info = _inner(jnp.asarray(matrix), jnp.zeros(DIM), 0.05, num_iters=5)
    np.testing.assert_array_equal(x, 0.0)
    assert not info.nonpositive_curvature
    assert np.isfinite(float(info.rayleigh))


def test_inner_iteration_validation():
    with pytest.raises(ValueError, match="num_iters"):
        solvers.inner_iteration(lambda v: v, _template(), step_size=0.1, num_iters=0)


# --- Lanczos ------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["spd", "indefinite"])
def test_lanczos_full_run_gives_extreme_eigenvalues(kind):
    matrix, _ = (_spd if kind == "spd" else _indefinite)(4)
    info = _lanczos(jnp.asarray(matrix), jnp.asarray(_rhs(5)), num_iters=DIM)
    eigs = np.linalg.eigvalsh(matrix)
    np.testing.assert_allclose(float(info.min_eigenvalue), eigs[0], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(float(info.max_eigenvalue), eigs[-1], rtol=1e-9, atol=1e-10)
    assert int(info.iterations) == DIM


@pytest.mark.parametrize("num_iters", [1, 2, 3, 4])
def test_lanczos_partial_run_ritz_values(num_iters):
    """Ritz values lie inside the spectrum and match the dense Krylov projection."""
    matrix, _ = _indefinite(6)
    start = _rhs(7)
    info = _lanczos(jnp.asarray(matrix), jnp.asarray(start), num_iters=num_iters)
    eigs = np.linalg.eigvalsh(matrix)
    assert eigs[0] - 1e-10 <= float(info.min_eigenvalue) <= float(info.max_eigenvalue) <= eigs[-1] + 1e-10
    krylov = np.stack([np.linalg.matrix_power(matrix, j) @ start for j in range(num_iters)], axis=1)
    basis, _ = np.linalg.qr(krylov)
    ritz = np.linalg.eigvalsh(basis.T @ matrix @ basis)
    np.testing.assert_allclose(float(info.min_eigenvalue), ritz[0], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(float(info.max_eigenvalue), ritz[-1], rtol=1e-8, atol=1e-10)


def test_lanczos_stops_on_invariant_subspace():
    """A start vector in a 2-dimensional eigenspace: Ritz values are those two eigenvalues."""
    matrix = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0])
    start = np.zeros(DIM)
    start[[2, 4]] = [1.0, 2.0]  # eigenvalues 3 and 5
    info = _lanczos(jnp.asarray(matrix), jnp.asarray(start), num_iters=4)
    assert int(info.iterations) == 2
    np.testing.assert_allclose(float(info.min_eigenvalue), 3.0, rtol=1e-12)
    np.testing.assert_allclose(float(info.max_eigenvalue), 5.0, rtol=1e-12)


def test_lanczos_on_eigenvector_start():
    matrix, _ = _spd(2)
    eigvals, eigvecs = np.linalg.eigh(matrix)
    info = _lanczos(jnp.asarray(matrix), jnp.asarray(eigvecs[:, 3]), num_iters=4)
    assert int(info.iterations) == 1
    np.testing.assert_allclose(float(info.min_eigenvalue), eigvals[3], rtol=1e-10)
    np.testing.assert_allclose(float(info.max_eigenvalue), eigvals[3], rtol=1e-10)


def test_lanczos_validation():
    with pytest.raises(ValueError, match="num_iters"):
        solvers.lanczos_extreme_eigenvalues(lambda v: v, _unravel(jnp.ones(DIM)), num_iters=0)


# --- compilation and batching -------------------------------------------------


def test_no_recompilation_on_new_values():
    traces = {"cg": 0, "inner": 0}

    @jax.jit
    def cg(m, b):
        traces["cg"] += 1
        return solvers.conjugate_gradient(_matvec(m), _unravel(b), max_iters=DIM, tol=1e-10)

    @jax.jit
    def inner(m, b, eta):
        traces["inner"] += 1
        return solvers.inner_iteration(_matvec(m), _unravel(b), step_size=eta, num_iters=5)

    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def lanczos(m, s):
        return solvers.lanczos_extreme_eigenvalues(_matvec(m), _unravel(s), num_iters=4)

    for seed in range(3):
        matrix, eigs = _spd(seed)
        b = jnp.asarray(_rhs(seed))
        x, _ = cg(jnp.asarray(matrix), b)
        np.testing.assert_allclose(ravel(x), _solve(matrix, b), rtol=1e-8)
        inner(jnp.asarray(matrix), b, 1.0 / eigs.max())  # a new traced step size each time
        lanczos(jnp.asarray(matrix), b)
    assert traces == {"cg": 1, "inner": 1}


def test_vmap_over_right_hand_sides_matches_loop():
    """Lanes converge after different numbers of iterations; each must match its own solve."""
    matrix, eigs = _spd(9, condition=50.0)
    rng = np.random.default_rng(0)
    # The middle rhs is an eigenvector: CG finishes it in one iteration.
    rhs = np.stack([rng.normal(size=DIM), np.linalg.eigh(matrix)[1][:, 2], rng.normal(size=DIM)])
    m = jnp.asarray(matrix)
    eta = 1.0 / eigs.max()

    cg = jax.jit(jax.vmap(lambda b: _cg(m, b, max_iters=20, tol=1e-8)))
    inner = jax.jit(jax.vmap(lambda b: _inner(m, b, eta, num_iters=30)))
    lanczos = jax.jit(jax.vmap(lambda b: _lanczos(m, b, num_iters=3)))

    for batched_fn, single_fn in (
        (cg, lambda b: _cg(m, b, max_iters=20, tol=1e-8)),
        (inner, lambda b: _inner(m, b, eta, num_iters=30)),
        (lanczos, lambda b: _lanczos(m, b, num_iters=3)),
    ):
        batched = batched_fn(jnp.asarray(rhs))
        for i in range(rhs.shape[0]):
            single = single_fn(jnp.asarray(rhs[i]))
            # Round-off level quantities (a converged residual) may differ at 1e-11.
            chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], batched), single, rtol=1e-9, atol=1e-10)

    _, info = cg(jnp.asarray(rhs))
    np.testing.assert_array_equal(
        np.asarray(info.iterations), [int(_cg(m, jnp.asarray(b), max_iters=20, tol=1e-8)[1].iterations) for b in rhs]
    )
    assert int(info.iterations[1]) == 1 and int(info.iterations[0]) > 1


def test_vmap_over_operators():
    """A batch of different matrices (as in a seed-vmapped actor step) and right-hand sides."""
    mats = np.stack([_spd(s)[0] for s in range(3)] + [_indefinite(0)[0]])
    rhs = np.stack([_rhs(30 + s) for s in range(4)])
    rhs[3] = np.linalg.eigh(mats[3])[1][:, 0]  # negative curvature at once
    xs, infos = jax.jit(jax.vmap(lambda m, b: _cg(m, b, max_iters=50, tol=1e-12)))(jnp.asarray(mats), jnp.asarray(rhs))
    for i in range(3):
        np.testing.assert_allclose(xs[i], _solve(mats[i], rhs[i]), rtol=1e-8)
    np.testing.assert_array_equal(np.asarray(infos.nonpositive_curvature), [False, False, False, True])


def test_float32_preserved():
    with jax.enable_x64(False):
        matrix, _ = _spd(0)
        m = jnp.asarray(matrix, jnp.float32)
        b = jnp.asarray(_rhs(1), jnp.float32)
        assert b.dtype == jnp.float32
        x, info = _cg(m, b, max_iters=50, tol=1e-12)
        y, inner_info = _inner(m, b, 0.05, num_iters=5)
        lanczos = _lanczos(m, b, num_iters=4)
        for leaf in (x, y, info.rayleigh, info.residual_norm, inner_info.rayleigh, lanczos.max_eigenvalue):
            assert leaf.dtype == jnp.float32
        np.testing.assert_allclose(x, _solve(matrix, np.asarray(b, np.float64)), rtol=1e-3, atol=1e-4)
