"""What a collector produces, and the episode bookkeeping that every collector shares.

``Transition`` and ``EpisodeStats`` are the batch a learner updates on;
``EvalMetrics`` is an evaluation's result. ``count_step`` (training
episodes) and ``count_eval_step`` (evaluation episodes) are the only place
where returns and lengths are accumulated and episode ends are counted: the
``lax.scan`` collector calls them with ``jax.numpy``, the host collector with
``numpy`` (``xp``), so both agree by construction.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex


class Transition(NamedTuple):
    """A rollout, ``[T, N, ...]``.

    ``next_obs`` is the true ``s_{t+1}`` (the final observation where the
    episode ended, never the reset that follows); ``time_index`` is ``t``,
    the step within the episode (the ``γ^t`` of the occupancy weight).
    """

    obs: chex.Array
    action: chex.Array
    reward: chex.Array
    terminated: chex.Array
    truncated: chex.Array
    next_obs: chex.Array
    time_index: chex.Array


class EpisodeStats(NamedTuple):
    """Training episodes completed during one rollout (per lane: scalars)."""

    return_sum: chex.Array
    length_sum: chex.Array
    count: chex.Array


class EpisodeCarry(NamedTuple):
    """The running episode of each env, ``[..., N]``: return so far and steps taken."""

    episode_return: chex.Array
    episode_length: chex.Array


class EvalMetrics(NamedTuple):
    """Mean return of fresh episodes: sampled actions and greedy actions."""

    stochastic_return: chex.Array
    greedy_return: chex.Array


def count_step(carry: EpisodeCarry, ep: EpisodeStats, reward, terminated, truncated,
               xp: Any) -> tuple[EpisodeCarry, EpisodeStats]:
    """One step of ``N`` envs (``[..., N]`` arrays): add its reward, close the episodes
    that ended (the reward of their last step included) and start new ones.

    ``xp`` is ``jax.numpy`` or ``numpy``; ``ep``'s leaves are ``[...]`` (the
    envs axis summed out), with ``carry``'s dtypes kept.
    """
    ret = carry.episode_return + reward
    length = carry.episode_length + 1
    done = terminated | truncated
    ep = EpisodeStats(
        return_sum=ep.return_sum + xp.sum(xp.where(done, ret, 0.0), axis=-1).astype(ep.return_sum.dtype),
        length_sum=ep.length_sum + xp.sum(xp.where(done, length, 0), axis=-1).astype(ep.length_sum.dtype),
        count=ep.count + xp.sum(done, axis=-1).astype(ep.count.dtype),
    )
    carry = EpisodeCarry(
        episode_return=xp.where(done, 0.0, ret).astype(carry.episode_return.dtype),
        episode_length=xp.where(done, 0, length).astype(carry.episode_length.dtype),
    )
    return carry, ep


def count_eval_step(total, alive, reward, terminated, truncated, xp: Any):
    """One step of evaluation episodes run without resets: ``(total, alive)`` after it.

    An episode's reward counts up to and including its last step; an ended
    one (``alive`` False) adds nothing until every episode has ended.
    """
    total = total + xp.where(alive, reward, 0.0).astype(total.dtype)
    alive = alive & ~(terminated | truncated)
    return total, alive


def eval_result(total, num_sampled: int, xp: Any) -> EvalMetrics:
    """``total [..., 2E]`` (sampled episodes first) as ``EvalMetrics``."""
    return EvalMetrics(
        stochastic_return=xp.mean(total[..., :num_sampled], axis=-1).astype(xp.float32),
        greedy_return=xp.mean(total[..., num_sampled:], axis=-1).astype(xp.float32),
    )
