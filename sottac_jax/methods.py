"""The four actor-step rules behind one code path.

Every method takes the policy-gradient estimate ``g = mean_i ρ_i Â_i ∇log π_i``
and, except ``vanilla``, maximises the damped local model (paper eq. 9)

    gᵀΔ + ½ Δᵀ(H̃ + λI)Δ,   λ < 0   ⇒   Δ* = −(H̃ + λI)⁻¹ g,

by solving ``A Δ = g`` with the positive-definite ``A = −(H̃ + λI)`` (for
``npg``, ``A = F + δI`` with ``δ > 0``; it is the same equation with the
Fisher's sign flipped). The methods differ only in the curvature operator:

| method  | H̃ (or F)  | curvature weights                     |
|---------|-----------|---------------------------------------|
| vanilla | —         | ``Δ = g``                             |
| npg     | Fisher F  | ``ρ``                                 |
| acgn1   | A1 + A2   | ``ρ Â``                               |
| acgn2   | H2        | ``ρ Q̂`` (optionally shifted ≥ 0)      |

A solve whose damped curvature is not negative definite (CG met
``pᵀAp ≤ 0``, the inner iteration's Rayleigh quotient is not positive, or the
optional Lanczos check finds ``λ_min(A) ≤ 0``), or that is not finite, is
rejected: the step falls back to the first-order step ``g / |λ|`` (the
model's maximiser with the curvature dropped) and ``rejected`` is set.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import chex
import jax.numpy as jnp
import optax

from sottac_jax import curvature, solvers

Params = Any

METHODS = ("vanilla", "npg", "acgn1", "acgn2")
SOLVERS = ("cg", "inner")
CURVATURE_FILTERS = ("solver", "lanczos")
Q_BASELINES = ("none", "batch_min")


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    """Static choices of the actor step.

    ``damping`` is λ of ``H̃ + λI`` and must be negative for ``acgn1`` and
    ``acgn2``; for ``npg`` it is δ of ``F + δI`` and must be positive; it is
    unused by ``vanilla``. ``max_iters`` bounds CG iterations or is the
    inner iteration's count. ``q_baseline = "batch_min"`` subtracts the batch
    minimum from ACGN2's Q weights so that they are non-negative (and H2 NSD)
    without changing the rewards of the task.
    """

    method: str = "acgn2"
    damping: float = -1.0
    solver: str = "cg"
    max_iters: int = 10
    cg_tol: float = 1e-6
    inner_step_size: float = 0.1
    curvature_filter: str = "solver"
    lanczos_iters: int = 8
    q_baseline: str = "batch_min"

    def validate(self) -> "ActorConfig":
        """Raise ``ValueError`` saying what is wrong and what is allowed."""
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods: {', '.join(METHODS)}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; valid solvers: {', '.join(SOLVERS)}")
        if self.curvature_filter not in CURVATURE_FILTERS:
            raise ValueError(
                f"unknown curvature_filter {self.curvature_filter!r}; valid: {', '.join(CURVATURE_FILTERS)}"
            )
        if self.q_baseline not in Q_BASELINES:
            raise ValueError(f"unknown q_baseline {self.q_baseline!r}; valid: {', '.join(Q_BASELINES)}")
        if self.method in ("acgn1", "acgn2") and not self.damping < 0:
            raise ValueError(
                f"{self.method} needs damping λ < 0 (the model gᵀΔ + ½Δᵀ(H̃ + λI)Δ is maximised, "
                f"so H̃ + λI must be negative definite); got damping={self.damping}"
            )
        if self.method == "npg" and not self.damping > 0:
            raise ValueError(
                f"npg needs damping δ > 0 (the step is (F + δI)⁻¹g and F + δI must be positive "
                f"definite); got damping={self.damping}"
            )
        for name in ("max_iters", "lanczos_iters"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not self.cg_tol >= 0:
            raise ValueError(f"cg_tol must be >= 0, got {self.cg_tol}")
        if not self.inner_step_size > 0:
            raise ValueError(f"inner_step_size must be > 0, got {self.inner_step_size}")
        return self


class ActorBatch(NamedTuple):
    """One actor step's samples, flattened over time and envs.

    ``obs [N, obs_dim]``, ``actions [N, ...]``, ``advantages [N]`` (Â),
    ``q_values [N]`` (Q̂), ``occupancy [N]`` (``γ^t`` or ones).
    """

    obs: chex.Array
    actions: chex.Array
    advantages: chex.Array
    q_values: chex.Array
    occupancy: chex.Array


class ActorInfo(NamedTuple):
    """Diagnostics of one actor step (scalars).

    ``curvature`` is the Rayleigh quotient ``ΔᵀH̃Δ / ‖Δ‖²`` of the solver's
    solution (before the filter) for the undamped curvature (``ΔᵀFΔ/‖Δ‖²``
    for npg); 0 for vanilla and for a zero solution.
    """

    grad_norm: chex.Array
    step_norm: chex.Array
    rejected: chex.Array
    solver_iterations: chex.Array
    solver_residual: chex.Array
    curvature: chex.Array


def curvature_operator(config: ActorConfig, log_prob, params: Params, batch: ActorBatch):
    """The method's ``H̃`` (``F`` for npg) as ``v ↦ H̃ v``; ``None`` for vanilla."""
    if config.method == "vanilla":
        return None
    if config.method == "npg":
        return curvature.fisher(log_prob, params, batch.obs, batch.actions, batch.occupancy)
    if config.method == "acgn1":
        weights = batch.occupancy * batch.advantages
        return curvature.acgn1(log_prob, params, batch.obs, batch.actions, weights)
    q = batch.q_values
    if config.q_baseline == "batch_min":
        q = q - jnp.min(q)
    return curvature.acgn2(log_prob, params, batch.obs, batch.actions, batch.occupancy * q)


def actor_step(
    config: ActorConfig,
    log_prob,
    params: Params,
    batch: ActorBatch,
    step_size: chex.Numeric,
) -> tuple[Params, ActorInfo]:
    """``θ ← θ + α Δ`` with the method's ``Δ``.

    ``step_size`` α and the config's ``damping``, ``cg_tol`` and
    ``inner_step_size`` may be traced (one value per lane of a sweep); a
    config of concrete numbers is validated here, a traced one where its
    values were chosen (``sottac_jax.config``).
    """
    if isinstance(config.damping, (int, float)):
        config.validate()
    g = curvature.policy_gradient(
        log_prob, params, batch.obs, batch.actions, batch.occupancy * batch.advantages
    )
    grad_norm = optax.tree.norm(g)
    dtype = grad_norm.dtype
    operator = curvature_operator(config, log_prob, params, batch)

    if operator is None:
        direction = g
        rejected = jnp.zeros((), bool)
        iterations = jnp.zeros((), jnp.int32)
        residual = jnp.zeros((), dtype)
        curv = jnp.zeros((), dtype)
    else:
        # A = sign·(C + λI) is positive definite when the filter passes:
        # sign = −1 for the Hessian approximations, +1 for the Fisher.
        sign = 1.0 if config.method == "npg" else -1.0
        lam = config.damping

        def matvec(v):
            return optax.tree.add_scale(optax.tree.scale(sign, operator(v)), sign * lam, v)

        if config.solver == "cg":
            x, info = solvers.conjugate_gradient(matvec, g, max_iters=config.max_iters, tol=config.cg_tol)
        else:
            x, info = solvers.inner_iteration(
                matvec, g, step_size=config.inner_step_size, num_iters=config.max_iters
            )
        rejected = info.nonpositive_curvature | ~jnp.isfinite(optax.tree.norm(x))
        if config.curvature_filter == "lanczos":
            eig = solvers.lanczos_extreme_eigenvalues(matvec, g, num_iters=config.lanczos_iters)
            # Lanczos needs a non-zero start; a zero gradient gives a zero step anyway.
            rejected = rejected | ((eig.min_eigenvalue <= 0.0) & (grad_norm > 0.0))
        fallback = optax.tree.scale(1.0 / abs(lam), g)
        direction = optax.tree.where(rejected, fallback, x)
        iterations = info.iterations
        residual = info.residual_norm
        curv = jnp.where(optax.tree.norm(x) > 0.0, sign * info.rayleigh - lam, 0.0)

    new_params = optax.tree.add_scale(params, step_size, direction)
    info = ActorInfo(
        grad_norm=grad_norm,
        step_norm=jnp.abs(step_size) * optax.tree.norm(direction),
        rejected=rejected,
        solver_iterations=iterations,
        solver_residual=residual,
        curvature=curv.astype(dtype),
    )
    return new_params, info
