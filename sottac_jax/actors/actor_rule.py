"""The interface every actor-step rule shares, in optax's style.

A rule is an ``ActorRule(init, step, uses_key)``, built for a learner's
static spec and its policy (``sottac_jax.actors.methods.RULES`` names them):

    state = rule.init(params)
    params, state, diagnostics = rule.step(state, params, batch, key, hparams)

``state`` is the rule's own, carried between iterations in the learner's
state: PPO's Adam moments, ``()`` for the curvature methods, which take one
step per batch. ``batch`` is an ``ActorBatch``; ``hparams`` the lane's
``learner.HParams`` with ``actor_lr`` the step size of this iteration (its
schedule's value); ``key`` a fresh key for a rule with ``uses_key`` (PPO's
minibatches), ``None`` for the others, whose learner key is then not split.
``diagnostics`` is the rule's own ``NamedTuple``, whose fields are among
``methods.ActorInfo``'s: the learner records the ones a rule does not have
as NaN, never as zeros.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex
import jax.numpy as jnp

Params = Any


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


class ActorRule(NamedTuple):
    """An actor-step rule: ``init(params) -> state`` and
    ``step(state, params, batch, key, hparams) -> (params, state, diagnostics)``."""

    init: Callable[[Params], Any]
    step: Callable[..., tuple[Params, Any, NamedTuple]]
    uses_key: bool


def no_state(params: Params) -> tuple:
    """The state of a rule that keeps none."""
    del params
    return ()


def standardize(x: chex.Array) -> chex.Array:
    """``(x − mean) / (std + 1e-8)`` over ``x [N]``."""
    return (x - jnp.mean(x)) / (jnp.std(x) + 1e-8)
