"""The trust-region step rule: a direction scaled to a KL bound, and TRPO's line search.

Orthogonal to the direction (any method's ``Δ``): instead of the fixed step
``θ + αΔ``, the step is ``θ + βΔ`` with

    β = sqrt(2δ / ΔᵀFΔ),   so that   ½ (βΔ)ᵀ F (βΔ) = δ,

the second-order model of ``KL(π_θ ‖ π_θ+βΔ)`` held at the bound δ
(Schulman et al. 2015, "Trust Region Policy Optimization", appendix C).
``F`` is the Fisher of the batch with unit weights, the model of the plain
mean KL over the batch's states; ``ΔᵀFΔ = mean_i (∇log π_i · Δ)²`` needs a
single forward tangent, not a Fisher-vector product.

The line search then tries ``β, 0.8β, 0.8²β, …`` (``max_backtracks``
candidates, all evaluated at once) and takes the first whose surrogate gain
``mean_i w_i (π_new/π_old − 1)`` is positive and whose exact mean KL is at
most ``1.5 δ``; if none is, the step is zero.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from sottac_jax.core.curvature import batched_log_prob

Params = Any

BACKTRACK = 0.8
KL_TOLERANCE = 1.5


def fisher_quadratic(log_prob, params: Params, obs: chex.Array, actions: chex.Array, direction: Params) -> chex.Array:
    """``ΔᵀFΔ = mean_i (∇log π(a_i|s_i) · Δ)²`` for ``obs [N, ...]``, ``actions [N, ...]``."""
    _, tangent = jax.jvp(batched_log_prob(log_prob, obs, actions), (params,), (direction,))
    return jnp.mean(tangent**2)


def kl_scale(quadratic: chex.Array, max_kl: chex.Numeric) -> chex.Array:
    """``β = sqrt(2δ / ΔᵀFΔ)``; 0 where the quadratic is not positive and finite (a zero step)."""
    ok = jnp.isfinite(quadratic) & (quadratic > 0.0)
    return jnp.where(ok, jnp.sqrt(2.0 * max_kl / jnp.where(ok, quadratic, 1.0)), 0.0)


def surrogate_gain(log_prob, params_old: Params, obs, actions, weights) -> Callable[[Params], chex.Array]:
    """``θ ↦ mean_i w_i (π_θ(a_i|s_i) / π_old(a_i|s_i) − 1)``: the importance-sampled improvement.

    ``log π_old`` is computed once, here, for every candidate the function is then called on.
    """
    logp = batched_log_prob(log_prob, obs, actions)
    logp_old = logp(params_old)
    return lambda params: jnp.mean(weights * (jnp.exp(logp(params) - logp_old) - 1.0))


def mean_kl(kl, params_old: Params, params_new: Params, obs: chex.Array) -> chex.Array:
    """``mean_i KL(π_old(·|s_i) ‖ π_new(·|s_i))`` with ``kl`` the policy's exact per-state KL."""
    return jnp.mean(jax.vmap(kl, in_axes=(None, None, 0))(params_old, params_new, obs))


class LineSearch(NamedTuple):
    """The accepted fraction of the full step (0 if none was) and that step's gain and KL."""

    fraction: chex.Array
    gain: chex.Array
    kl: chex.Array


def line_search(
    gain_fn: Callable[[Params], chex.Array],
    kl_fn: Callable[[Params], chex.Array],
    params: Params,
    full_step: Params,
    max_kl: chex.Numeric,
    max_backtracks: int,
) -> LineSearch:
    """The first of ``params + 0.8^k full_step`` (``k < max_backtracks``) with
    ``gain_fn > 0`` and ``kl_fn ≤ 1.5 max_kl``; ``fraction = 0`` if none passes.

    The candidates are independent, so they are evaluated together (one
    vmapped pass) rather than one after another in a loop.
    """
    fractions = BACKTRACK ** jnp.arange(max_backtracks, dtype=jnp.float32)

    def evaluate(fraction):
        candidate = optax.tree.add_scale(params, fraction, full_step)
        return gain_fn(candidate), kl_fn(candidate)

    gains, kls = jax.vmap(evaluate)(fractions)
    ok = jnp.isfinite(gains) & jnp.isfinite(kls) & (gains > 0.0) & (kls <= KL_TOLERANCE * max_kl)
    first = jnp.argmax(ok)
    found = jnp.any(ok)
    return LineSearch(
        fraction=jnp.where(found, fractions[first], 0.0),
        gain=jnp.where(found, gains[first], 0.0),
        kl=jnp.where(found, kls[first], 0.0),
    )
