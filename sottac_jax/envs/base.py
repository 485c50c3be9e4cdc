"""The environment interface the trainer consumes.

A ``JaxEnv`` is a single (unbatched) environment with pure ``reset`` and
``step``; the trainer vmaps it over envs and seeds and steps it inside
``lax.scan``. ``step`` resets automatically: the returned ``obs`` is where
the next action is taken, ``final_obs`` is the true ``s_{t+1}`` of this
transition (the last observation of the episode when it ended), and
``terminated`` / ``truncated`` are kept apart so that the critic bootstraps
through truncation and not through termination.

``transition`` is the same step without the reset (``obs == final_obs``);
``auto_reset`` is the one place where a finished episode is swapped for a
fresh one. An env whose resets are cheap sets ``bulk_reset``: the trainer
then draws a rollout's resets (``T × N`` of them) in one vectorised call
before its sequential loop, because one small random draw per step costs
XLA:CPU far more than the same draws made together.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Callable, NamedTuple, Protocol

import chex
import jax
import jax.numpy as jnp



class EnvStep(NamedTuple):
    """One transition of one env; scalars except the observations."""

    state: Any
    obs: chex.Array
    reward: chex.Array
    terminated: chex.Array
    truncated: chex.Array
    final_obs: chex.Array


@dataclasses.dataclass(frozen=True)
class ActionSpace:
    """Discrete ``num_actions`` or a box ``[low, high]^action_dim``."""

    discrete: bool
    num_actions: int = 0
    action_dim: int = 0
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()


class JaxEnv(Protocol):
    """A jittable, vmappable single environment."""

    name: str
    obs_dim: int
    action_space: ActionSpace
    max_episode_steps: int
    bulk_reset: bool

    def reset(self, key: chex.PRNGKey) -> tuple[Any, chex.Array]:
        """``key -> (state, obs [obs_dim])``."""

    def transition(self, key: chex.PRNGKey, state: Any, action: chex.Array) -> EnvStep:
        """One step without reset (``obs`` is ``final_obs``); ``key`` for stochastic dynamics."""

    def step(self, key: chex.PRNGKey, state: Any, action: chex.Array) -> EnvStep:
        """One step with automatic reset from ``reset(key)``."""


def auto_reset(stepped: EnvStep, fresh_state: Any, fresh_obs: chex.Array) -> EnvStep:
    """Where the episode of ``stepped`` ended, continue from the fresh state.

    ``final_obs`` keeps the true last observation. The fresh state is cast to
    reset state's dtypes, which a rollout's ``lax.scan`` carry starts from
    (brax's ``step`` can return wider dtypes than its ``reset``).
    """
    done = stepped.terminated | stepped.truncated
    state = jax.tree.map(lambda r, s: jnp.where(done, r, s).astype(r.dtype), fresh_state, stepped.state)
    return stepped._replace(state=state, obs=jnp.where(done, fresh_obs, stepped.obs))


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """What the registry knows about a named environment.

    ``make`` builds the env (importing its optional dependency then).
    ``return_threshold`` is the score at which the task counts as solved
    (``None`` where there is none). ``host`` marks environments that step on
    the host (gymnasium) rather than inside the jitted scan. ``q_baseline``
    is ACGN2's default shift of its ``Q̂`` weights, which must be
    non-negative for ``H2`` to be negative semi-definite (paper §3.2);
    ``q_baseline_reason`` says why it suits the env. ``side_by_side`` is
    whether its programs may run at once on several CPU devices: not MJX's,
    whose batched Cholesky calls on two devices at once deadlock XLA:CPU's
    shared thread pool (measured: a Humanoid sweep on two CPU devices hung at
    its first chunk), so a run of it takes one CPU device (``LaneMesh.for_lanes``).
    ``native`` builds the same task on native MuJoCo physics, stepped on the
    host (``sottac_jax.envs.mujoco.brax_tasks.env``), where it is ported; ``physics`` is
    which physics ``make`` builds (``None``: the env has no choice of physics).
    ``family`` names its row of the family table (``sottac_jax.envs.families``).
    """

    name: str
    make: Callable[[], Any]
    policy: str
    family: str = dataclasses.field(default="gymnax", kw_only=True)  # its row of envs.families.FAMILIES
    return_threshold: float | None
    host: bool = False
    side_by_side: bool = True
    description: str = ""
    q_baseline: str = "batch_min"
    q_baseline_reason: str = "rewards of unknown sign: Q̂ shifted so the batch minimum is 0"
    native: Callable[[], Any] | None = None
    physics: str | None = None


class RenderError(RuntimeError):
    """An env cannot be rendered here (the message says why)."""


def episode_states(env, act, seed: int, max_steps: int) -> list:
    """One episode's states in a ``JaxEnv``, stepped without resets from ``reset(PRNGKey(seed))``;
    ``act(obs) -> action``."""
    reset = jax.jit(env.reset)
    transition = jax.jit(env.transition)
    key = jax.random.PRNGKey(seed)
    state, obs = reset(key)
    states = [state]
    for t in range(max_steps):
        out = transition(jax.random.fold_in(key, t), state, act(obs))
        state, obs = out.state, out.obs
        states.append(state)
        if bool(out.terminated) or bool(out.truncated):
            break
    return states


LISTED = 30  # a registry of at most this many ids is listed whole when nothing is close


def unknown_id_hint(env_id: str, known, what: str) -> str:
    """What to say after "unknown ... ``env_id``": its close matches among ``known`` (difflib), or,
    where none is close and ``known`` is short, every one of them (``what`` names them: "gymnax ids")."""
    known = sorted(known)
    close = difflib.get_close_matches(env_id, known, n=5, cutoff=0.5)
    if close:
        return f"; close matches: {', '.join(close)}"
    return f"; {what}: {', '.join(known)}" if len(known) <= LISTED else ""
