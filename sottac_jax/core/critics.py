"""State-value critic and the TD(0) quantities the actor consumes.

Estimators are written for flat batches of transitions (``[N]`` or
``[N, obs_dim]``); callers reshape ``[T, B, ...]`` rollouts.

    target_t = r_t + γ (1 − terminated_t) V(s_{t+1})       (TD(0))
    Â_t      = target_t − V(s_t)                           (paper §2.1)
    Q̂_t      = target_t

or, with GAE (``lambda_returns``), ``Q̂_t = G^λ_t`` and ``Â_t = G^λ_t − V(s_t)``,
which is TD(0) exactly at λ = 0.

``s_{t+1}`` must be the true next observation: on a truncated step it is the
final observation of the episode (not the reset one), and the target
bootstraps through it; on a terminated step it does not bootstrap.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

Params = Any


class _ValueNet(nn.Module):
    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden:
            x = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)))(x))
        return nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0))(x)[..., 0]


@dataclasses.dataclass(frozen=True)
class ValueCritic:
    """``V_ω(s)``: linear on ``[s; 1]`` when ``hidden == ()``, else a tanh MLP."""

    obs_dim: int
    hidden: tuple[int, ...] = (64, 64)

    @property
    def _net(self) -> _ValueNet:
        return _ValueNet(tuple(self.hidden))

    def init(self, key: chex.PRNGKey) -> Params:
        return self._net.init(key, jnp.zeros((self.obs_dim,), jnp.float32))

    def apply(self, params: Params, obs: chex.Array) -> chex.Array:
        """``obs [..., obs_dim] -> V [...]``."""
        return self._net.apply(params, obs)


@dataclasses.dataclass(frozen=True)
class ScaledCritic:
    """``σ · V_ω(s)``: a critic whose network learns targets divided by ``scale`` σ
    (a traced scalar), seen in the targets' own units."""

    critic: ValueCritic
    scale: chex.Array

    def apply(self, params: Params, obs: chex.Array) -> chex.Array:
        return self.critic.apply(params, obs) * self.scale


def td_targets(r_t: chex.Array, terminated_t: chex.Array, v_tp1: chex.Array, gamma: float) -> chex.Array:
    """``r_t + γ (1 − terminated_t) V(s_{t+1})``; all ``[N]``.

    Truncation does not appear: a truncated transition bootstraps like any
    other, from the value of its true final observation ``v_tp1``.
    """
    chex.assert_rank([r_t, terminated_t, v_tp1], 1)
    chex.assert_equal_shape([r_t, terminated_t, v_tp1])
    return r_t + gamma * (1.0 - terminated_t.astype(r_t.dtype)) * v_tp1


def critic_loss(
    critic: ValueCritic,
    params: Params,
    obs_t: chex.Array,
    r_t: chex.Array,
    terminated_t: chex.Array,
    obs_tp1: chex.Array,
    gamma: float,
) -> chex.Array:
    """Semi-gradient TD(0) loss ``½ mean (V(s_t) − sg[target_t])²``."""
    v_t = critic.apply(params, obs_t)
    v_tp1 = critic.apply(params, obs_tp1)
    target = jax.lax.stop_gradient(td_targets(r_t, terminated_t, v_tp1, gamma))
    return 0.5 * jnp.mean((v_t - target) ** 2)


def regression_loss(critic: ValueCritic, params: Params, obs_t: chex.Array, target_t: chex.Array) -> chex.Array:
    """``½ mean (V(s_t) − target_t)²`` with fixed targets (λ-returns, ``critic_target="lambda_return"``)."""
    return 0.5 * jnp.mean((critic.apply(params, obs_t) - jax.lax.stop_gradient(target_t)) ** 2)


class ValueEstimates(NamedTuple):
    """Per-sample estimates from the (updated) critic, all ``[N]``."""

    v_t: chex.Array
    q_t: chex.Array
    advantages: chex.Array


def estimates(
    critic: ValueCritic,
    params: Params,
    obs_t: chex.Array,
    r_t: chex.Array,
    terminated_t: chex.Array,
    obs_tp1: chex.Array,
    gamma: float,
) -> ValueEstimates:
    """``V(s_t)``, ``Q̂_t = target_t`` and ``Â_t = Q̂_t − V(s_t)``; gradients stopped."""
    v_t = critic.apply(params, obs_t)
    q_t = td_targets(r_t, terminated_t, critic.apply(params, obs_tp1), gamma)
    return jax.lax.stop_gradient(ValueEstimates(v_t=v_t, q_t=q_t, advantages=q_t - v_t))


def lambda_returns(
    r_t: chex.Array,
    terminated_t: chex.Array,
    truncated_t: chex.Array,
    v_tp1: chex.Array,
    gamma: chex.Numeric,
    lambda_: chex.Numeric,
) -> chex.Array:
    """λ-returns ``G^λ_t`` of a rollout, all ``[T, N]`` (time first).

        G^λ_t = r_t + γ (1 − terminated_t) [V(s_{t+1}) + λ c_t (G^λ_{t+1} − V(s_{t+1}))]

    with ``c_t = 0`` where the episode ended at ``t`` (terminated or
    truncated: ``G^λ_{t+1}`` belongs to the next episode) and at the
    rollout's last step (nothing follows it), 1 otherwise. Then
    ``G^λ_t − V(s_t)`` is GAE(γ, λ) (Schulman et al. 2016, "High-Dimensional
    Continuous Control Using Generalized Advantage Estimation", eq. 16), and
    at ``λ = 0`` ``G^λ_t`` is exactly ``td_targets``: the bracket is
    ``V(s_{t+1}) + 0``.
    """
    chex.assert_rank([r_t, terminated_t, truncated_t, v_tp1], 2)
    chex.assert_equal_shape([r_t, terminated_t, truncated_t, v_tp1])
    dtype = r_t.dtype
    not_term = 1.0 - terminated_t.astype(dtype)
    carries = 1.0 - (terminated_t | truncated_t).astype(dtype)
    carries = carries.at[-1].set(0.0)

    def backward(g_tp1, xs):
        r, nt, c, v = xs
        g = r + gamma * nt * (v + lambda_ * c * (g_tp1 - v))
        return g, g

    _, g = jax.lax.scan(backward, jnp.zeros_like(r_t[0]), (r_t, not_term, carries, v_tp1), reverse=True)
    return g


def gae_estimates(
    critic: ValueCritic,
    params: Params,
    obs_t: chex.Array,
    r_t: chex.Array,
    terminated_t: chex.Array,
    truncated_t: chex.Array,
    obs_tp1: chex.Array,
    gamma: chex.Numeric,
    lambda_: chex.Numeric,
) -> ValueEstimates:
    """``estimates`` with GAE(γ, λ) over a rollout: ``Q̂_t = G^λ_t``, ``Â_t = G^λ_t − V(s_t)``.

    ``obs_t``, ``obs_tp1 [T, N, obs_dim]``; the rest ``[T, N]``; results
    ``[T·N]``, flattened time-major as the actor's batch is. The critic is
    applied to the flattened observations, so that at λ = 0 every value is
    the bit of ``estimates``'s on the same batch.
    """
    chex.assert_rank([obs_t, obs_tp1], 3)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    v_t = critic.apply(params, flat(obs_t))
    v_tp1 = critic.apply(params, flat(obs_tp1)).reshape(r_t.shape)
    q_t = flat(lambda_returns(r_t, terminated_t, truncated_t, v_tp1, gamma, lambda_))
    return jax.lax.stop_gradient(ValueEstimates(v_t=v_t, q_t=q_t, advantages=q_t - v_t))
