"""The curvature methods' actor step, behind one code path.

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
| trpo    | Fisher F  | ``ρ``, with the trust-region step     |

A solve whose damped curvature is not negative definite (CG met
``pᵀAp ≤ 0``, the inner iteration's Rayleigh quotient is not positive, or the
optional Lanczos check finds ``λ_min(A) ≤ 0``), or that is not finite, is
rejected: the step falls back to the first-order step ``g / |λ|`` (the
model's maximiser with the curvature dropped) and ``rejected`` is set.

The step rule is orthogonal to the direction: the paper's fixed step
``θ + αΔ``, or (``max_kl > 0``) the trust-region step of
``sottac_jax.actors.trust_region``, ``Δ`` scaled so that ``½ΔᵀFΔ = δ``, optionally
with TRPO's backtracking line search. ``trpo`` is NPG's direction with both.

Every rule, these and ``ppo`` (``sottac_jax.actors.ppo``), is an
``actor_rule.ActorRule`` (``init`` / ``step``), and ``RULES`` is the registry
the learner finds it in: adding a method is its module, one entry here and
its defaults (``sottac_jax.defaults``). The five above are one rule,
``curvature_rule``, over ``actor_step``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import chex
import jax.numpy as jnp
import optax

from sottac_jax.actors import ppo, trust_region
from sottac_jax.actors.actor_rule import ActorBatch, ActorRule, no_state, standardize
from sottac_jax.core import curvature, solvers

Params = Any

PAPER_METHODS = ("vanilla", "npg", "acgn1", "acgn2")
DIRECTION_METHODS = PAPER_METHODS + ("trpo",)
FISHER_METHODS = ("npg", "trpo")
SOLVERS = ("cg", "inner")
CURVATURE_FILTERS = ("solver", "lanczos")
Q_BASELINES = ("none", "batch_min")


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    """Static choices of the actor step.

    ``damping`` is λ of ``H̃ + λI`` and must be negative for ``acgn1`` and
    ``acgn2``; for ``npg`` and ``trpo`` it is δ of ``F + δI`` and must be
    positive; it is unused by ``vanilla``. ``trust_region`` (static) says
    whether the step is scaled to ``max_kl`` (which may be traced) rather
    than taken as ``α Δ``; ``line_search`` adds TRPO's backtracking.
    ``max_iters`` bounds CG iterations or is the inner iteration's count. ``q_baseline = "batch_min"`` subtracts the batch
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
    trust_region: bool = False
    max_kl: float = 0.0
    line_search: bool = False
    max_backtracks: int = 10

    @classmethod
    def from_fields(cls, static, traced=None) -> "ActorConfig":
        """The fields by name: from ``traced`` (a ``learner.HParams``) those it holds, the rest from
        ``static`` (a ``TrainConfig`` or a ``learner.LearnerSpec``)."""
        names = () if traced is None else traced._fields
        return cls(**{f.name: getattr(traced if f.name in names else static, f.name) for f in dataclasses.fields(cls)})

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
        if self.method in FISHER_METHODS and not self.damping > 0:
            raise ValueError(
                f"{self.method} needs damping δ > 0 (the step is (F + δI)⁻¹g and F + δI must be positive "
                f"definite); got damping={self.damping}"
            )
        if not (self.max_kl >= 0 and self.max_kl < float("inf")):
            raise ValueError(f"max_kl must be >= 0 (0: the fixed step α), got {self.max_kl}")
        if self.trust_region != (self.max_kl > 0):
            raise ValueError(f"trust_region={self.trust_region} disagrees with max_kl={self.max_kl}")
        if self.method == "trpo" and not self.trust_region:
            raise ValueError("trpo steps to the KL bound: give max_kl > 0 (the published value is 0.01)")
        if self.line_search and not self.trust_region:
            raise ValueError("line_search backtracks from the trust-region step: give max_kl > 0 with it")
        for name in ("max_iters", "lanczos_iters", "max_backtracks"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not self.cg_tol >= 0:
            raise ValueError(f"cg_tol must be >= 0, got {self.cg_tol}")
        if not self.inner_step_size > 0:
            raise ValueError(f"inner_step_size must be > 0, got {self.inner_step_size}")
        return self


class ActorInfo(NamedTuple):
    """Diagnostics of one curvature-method step (scalars); every rule's are among these fields,
    which are the actor's columns of ``metrics.csv``.

    ``curvature`` is the Rayleigh quotient ``ΔᵀH̃Δ / ‖Δ‖²`` of the solver's
    solution (before the filter) for the undamped curvature (``ΔᵀFΔ/‖Δ‖²``
    for npg); 0 for vanilla and for a zero solution. ``step_scale`` is the
    multiple of ``Δ`` taken: α, or the trust region's ``β`` times the line
    search's fraction (0: no step passed it). ``kl`` is the step's exact
    mean ``KL(π_old ‖ π_new)`` over the batch (0 where no ``kl`` was given).
    """

    grad_norm: chex.Array
    step_norm: chex.Array
    rejected: chex.Array
    solver_iterations: chex.Array
    solver_residual: chex.Array
    curvature: chex.Array
    step_scale: chex.Array
    kl: chex.Array


def curvature_operator(config: ActorConfig, log_prob, params: Params, batch: ActorBatch):
    """The method's ``H̃`` (``F`` for npg) as ``v ↦ H̃ v``; ``None`` for vanilla."""
    if config.method == "vanilla":
        return None
    if config.method in FISHER_METHODS:
        return curvature.fisher(log_prob, params, batch.obs, batch.actions, batch.occupancy)
    if config.method == "acgn1":
        weights = batch.occupancy * batch.advantages
        return curvature.acgn1(log_prob, params, batch.obs, batch.actions, weights)
    q = batch.q_values
    if config.q_baseline == "batch_min":
        q = q - jnp.min(q)
    return curvature.acgn2(log_prob, params, batch.obs, batch.actions, batch.occupancy * q)


class _Solve(NamedTuple):
    """What the solve of ``A Δ = g`` reports (zeros for vanilla, which has no system)."""

    rejected: chex.Array
    iterations: chex.Array
    residual: chex.Array
    curvature: chex.Array


def _direction(config: ActorConfig, operator, g: Params, grad_norm: chex.Array) -> tuple[Params, _Solve]:
    """``Δ``: ``g`` for vanilla, else ``A⁻¹ g`` for ``A = sign·(C + λI)`` by CG or the inner iteration,
    replaced by the fallback ``g/|λ|`` where the filter rejects it."""
    dtype = grad_norm.dtype
    if operator is None:
        zero = jnp.zeros((), dtype)
        return g, _Solve(jnp.zeros((), bool), jnp.zeros((), jnp.int32), zero, zero)
    # A = sign·(C + λI) is positive definite when the filter passes:
    # sign = −1 for the Hessian approximations, +1 for the Fisher.
    sign = 1.0 if config.method in FISHER_METHODS else -1.0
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
    curv = jnp.where(optax.tree.norm(x) > 0.0, sign * info.rayleigh - lam, 0.0)
    return direction, _Solve(rejected, info.iterations, info.residual_norm, curv)


def _trust_region_scale(config: ActorConfig, log_prob, params: Params, batch: ActorBatch, direction: Params, kl):
    """The step's scale ``√(2δ / Δᵀ F Δ)``, backtracked by the line search when it is on, and the
    line search's exact KL (``None`` without it)."""
    quadratic = trust_region.fisher_quadratic(log_prob, params, batch.obs, batch.actions, direction)
    scale = trust_region.kl_scale(quadratic, config.max_kl)
    if not config.line_search:
        return scale, None
    weights = batch.occupancy * batch.advantages
    search = trust_region.line_search(
        trust_region.surrogate_gain(log_prob, params, batch.obs, batch.actions, weights),
        lambda p: trust_region.mean_kl(kl, params, p, batch.obs),
        params,
        optax.tree.scale(scale, direction),
        config.max_kl,
        config.max_backtracks,
    )
    return scale * search.fraction, search.kl


def actor_step(
    config: ActorConfig,
    log_prob,
    params: Params,
    batch: ActorBatch,
    step_size: chex.Numeric,
    kl=None,
) -> tuple[Params, ActorInfo]:
    """``θ ← θ + α Δ`` with the method's ``Δ`` (or the trust-region step).

    ``step_size`` α and the config's ``damping``, ``cg_tol``,
    ``inner_step_size`` and ``max_kl`` may be traced (one value per lane of a
    sweep); a config of concrete numbers is validated here, a traced one where
    its values were chosen (``sottac_jax.config``). ``kl(params_old,
    params_new, obs) -> []`` is the policy's exact per-state KL; the line
    search needs it, and with it ``ActorInfo.kl`` is measured.
    """
    if isinstance(config.damping, (int, float)):
        config.validate()
    if config.method not in DIRECTION_METHODS:
        raise ValueError(f"{config.method}'s step is not a curvature direction; actor_step takes "
                         f"{', '.join(DIRECTION_METHODS)}")
    if config.line_search and kl is None:
        raise ValueError("the line search checks the exact KL of each candidate: pass kl=policy.kl")
    g = curvature.policy_gradient(
        log_prob, params, batch.obs, batch.actions, batch.occupancy * batch.advantages
    )
    grad_norm = optax.tree.norm(g)
    dtype = grad_norm.dtype
    operator = curvature_operator(config, log_prob, params, batch)
    direction, solve = _direction(config, operator, g, grad_norm)
    if config.trust_region:
        scale, step_kl = _trust_region_scale(config, log_prob, params, batch, direction, kl)
    else:
        scale, step_kl = step_size, None
    new_params = optax.tree.add_scale(params, scale, direction)
    if step_kl is None:
        step_kl = jnp.zeros((), dtype) if kl is None else trust_region.mean_kl(kl, params, new_params, batch.obs)
    info = ActorInfo(
        grad_norm=grad_norm,
        step_norm=jnp.abs(scale) * optax.tree.norm(direction),
        rejected=solve.rejected,
        solver_iterations=solve.iterations,
        solver_residual=solve.residual,
        curvature=solve.curvature.astype(dtype),
        step_scale=jnp.asarray(scale, dtype),
        kl=jnp.asarray(step_kl, dtype),
    )
    return new_params, info


def curvature_rule(spec, policy) -> ActorRule:
    """The curvature methods' rule: ``actor_step`` with ``spec``'s static choices and the
    lane's traced numbers, the advantages standardised first with ``normalize_advantages``;
    it keeps no state and draws no randomness."""

    def step(state, params: Params, batch: ActorBatch, key, hp):
        del key
        if spec.normalize_advantages:
            batch = batch._replace(advantages=standardize(batch.advantages))
        config = ActorConfig.from_fields(spec, hp)
        new_params, info = actor_step(config, policy.log_prob, params, batch, hp.actor_lr, kl=policy.kl)
        return new_params, state, info

    return ActorRule(init=no_state, step=step, uses_key=False)


def no_checks(config) -> None:
    """A method with no checks beyond ``ActorConfig.validate``'s."""
    del config


class Method(NamedTuple):
    """A registry entry: ``make(spec, policy) -> ActorRule``, and ``validate(config)``, the
    method's own checks of a ``TrainConfig`` beyond ``ActorConfig.validate`` (``ValueError``)."""

    make: Callable[[Any, Any], ActorRule]
    validate: Callable[[Any], None] = no_checks


RULES: dict[str, Method] = {
    **{name: Method(curvature_rule) for name in DIRECTION_METHODS},
    "ppo": Method(ppo.rule, ppo.validate),
}
METHODS = tuple(RULES)
