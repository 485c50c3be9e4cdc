"""Collectors: step environments with a learner's policy, produce its batches and evaluations.

Two collectors, one contract: a rollout gives ``Transition [T, N, ...]`` and
``EpisodeStats`` (the episodes that ended in it), an evaluation gives
``EvalMetrics`` over fresh episodes, sampled and greedy. The bookkeeping is
``sottac_jax.training.episodes``'s, the actions are ``learner.act`` /
``learner.eval_actions`` (observation normalisation included); a collector
only steps environments.

- The scan collector (``scan_start``, ``scan_rollout``, ``scan_round_returns``):
  pure, unbatched (one lane) functions for a ``JaxEnv`` (gymnax, brax/MJX),
  stepped inside ``lax.scan``.
- ``HostCollector``: the envs of every lane stepped on the host — gymnasium's
  (``sottac_jax.envs.host_vector``) or MuJoCo's C engine
  (``sottac_jax.envs.mujoco.env``; brax's tasks: ``sottac_jax.envs.mujoco.brax_tasks.env``) — one
  jitted, lane-vmapped ``act`` per step.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax.envs.host_vector import EVAL_STREAM, TRAIN_STREAM, ReportsSteps, env_seeds
from sottac_jax.training import learner
from sottac_jax.training.episodes import (
    EpisodeCarry,
    EpisodeStats,
    EvalMetrics,
    Transition,
    count_eval_step,
    count_step,
    eval_result,
)
from sottac_jax.training.lanes import LaneMesh, LaneProgram
from sottac_jax.training.learner import HParams, LearnerSpec, PolicyView


class EnvCarry(NamedTuple):
    """The scan collector's per-env state between steps; ``[N, ...]`` leaves."""

    state: Any
    obs: chex.Array
    episodes: EpisodeCarry


def _zero_stats(xp=jnp, shape=()) -> EpisodeStats:
    return EpisodeStats(xp.zeros(shape, xp.float32), xp.zeros(shape, xp.float32), xp.zeros(shape, xp.int32))


# -- the scan collector (JaxEnv) -------------------------------------------------------


def scan_start(spec: LearnerSpec, env) -> EnvCarry:
    """``num_envs`` envs at an episode's start, not yet reset: the rollout resets an env where
    its episode length is 0 (``scan_rollout``), so init needs no physics of its own.

    The state is zeros of ``env.reset``'s shapes and dtypes (it is never read);
    the episode counters are zeros."""
    n = spec.num_envs
    shapes = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), n))
    state, obs = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    return EnvCarry(state=state, obs=obs,
                    episodes=EpisodeCarry(jnp.zeros((n,), jnp.float32), jnp.zeros((n,), jnp.int32)))


def scan_rollout(spec: LearnerSpec, hp: HParams, env, state, carry: EnvCarry,
                 key: chex.PRNGKey) -> tuple[EnvCarry, Transition, EpisodeStats]:
    """``rollout_steps`` steps of ``num_envs`` envs from ``carry`` with ``state``'s policy.

    A step first resets the envs at an episode's start (episode length 0:
    fresh from ``scan_start``, or their episode ended at the step before),
    then acts and steps them without reset (``env.transition``): the one
    reset and the one step of the physics in the program, shared by the
    first step of a run and every automatic reset. ``EnvCarry`` keeps an
    ended episode's final state and observation until that reset.
    """
    horizon, n = spec.rollout_steps, spec.num_envs
    policy = spec.make_policy(hp)
    # All of the rollout's randomness is drawn here, [T, N, ...] at once: on
    # XLA:CPU one small draw per step inside the loop cost about as much as
    # the environments themselves.
    k_noise, k_env, k_reset = jax.random.split(key, 3)
    noise = policy.noise(k_noise, (horizon, n))
    env_keys = jax.random.split(k_env, (horizon, n))
    reset_keys = jax.random.split(k_reset, (horizon, n))
    # Cheap resets are drawn for every step in bulk; an MJX reset (a forward pass) is made in the step.
    fresh = jax.vmap(jax.vmap(env.reset))(reset_keys) if env.bulk_reset else None

    def step(loop, xs):
        carry, ep = loop
        noise_t, keys_t, reset_keys_t, fresh_t = xs
        if fresh_t is None:
            fresh_t = jax.vmap(env.reset)(reset_keys_t)
        start = carry.episodes.episode_length == 0
        env_state, obs = jax.tree.map(lambda f, c: jnp.where(_rows(start, c), f, c).astype(c.dtype), fresh_t,
                                      (carry.state, carry.obs))
        action = learner.act(spec, hp, state, obs, noise_t)
        out = jax.vmap(env.transition)(keys_t, env_state, action)
        episodes, ep = count_step(carry.episodes, ep, out.reward, out.terminated, out.truncated, jnp)
        transition = Transition(
            obs=obs,
            action=action,
            reward=out.reward,
            terminated=out.terminated,
            truncated=out.truncated,
            next_obs=out.final_obs,
            time_index=carry.episodes.episode_length,
        )
        # The carry keeps the reset's dtypes (brax's step can return wider ones).
        stepped = jax.tree.map(lambda c, x: x.astype(c.dtype), carry.state, out.state)
        return (EnvCarry(state=stepped, obs=out.obs, episodes=episodes), ep), transition

    xs = (noise, env_keys, reset_keys if fresh is None else None, fresh)
    (carry, ep), traj = jax.lax.scan(step, (carry, _zero_stats()), xs)
    return carry, traj, ep


def _rows(mask: chex.Array, x: chex.Array) -> chex.Array:
    """``mask [N]`` broadcast over the trailing axes of ``x [N, ...]``."""
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


def eval_rounds(config, num_episodes: int | None = None) -> int:
    """Rounds of ``config.eval_episodes`` episodes that ``num_episodes`` need (default: the most a
    run evaluates, periodic or final)."""
    n = max(config.eval_episodes, config.final_eval_episodes) if num_episodes is None else num_episodes
    return -(-n // config.eval_episodes)


def round_returns(returns, num_episodes: int, xp: Any = jnp):
    """``returns [..., R, 2, E]`` (``scan_round_returns``) as ``[..., 2n]`` for ``n = num_episodes``:
    the first ``n`` sampled episodes (round by round), then the first ``n`` greedy ones."""
    lead = returns.shape[:-3]
    by_kind = xp.swapaxes(returns, -3, -2).reshape(lead + (2, -1))[..., :num_episodes]
    return by_kind.reshape(lead + (2 * num_episodes,))


def scan_round_returns(spec: LearnerSpec, hp: HParams, env, state, episodes_per_round: int, max_rounds: int,
                       rounds: chex.Array) -> jax.Array:
    """Returns ``[R, 2, E]`` (``R = max_rounds``, ``E = episodes_per_round``) of ``rounds <= R`` rounds
    of fresh episodes: in each, ``E`` sampled and ``E`` greedy episodes from the same ``E`` starts;
    the rows of rounds not run are zeros.

    ``rounds`` is an argument of the program, not a constant: one evaluation
    program serves every episode count of a run (periodic and final), with
    one reset and one step of the physics. A round's episodes run side by
    side, each to its end or to ``max_episode_steps``; the round ends when
    every one has ended. The keys depend only on the lane's ``eval_key``,
    its iteration and the round, so a run's periodic evaluation is the first
    round of a final one at the same iteration.
    """
    policy = spec.make_policy(hp)
    e, steps = episodes_per_round, env.max_episode_steps
    key = jax.random.fold_in(state.eval_key, state.iteration)

    def one_round(r, out):
        k_reset, k_noise, k_env = jax.random.split(jax.random.fold_in(key, r), 3)
        starts = jax.random.split(k_reset, e)
        env_state, obs = jax.vmap(env.reset)(jnp.concatenate([starts, starts]))
        # Drawn in bulk for the longest episode, as in the rollout.
        noise = policy.noise(k_noise, (steps, 2 * e))
        env_keys = jax.random.split(k_env, (steps, 2 * e))

        def cond(loop):
            t, _, _, _, alive = loop
            return (t < steps) & jnp.any(alive)

        def body(loop):
            t, env_state, obs, total, alive = loop
            action = learner.eval_actions(spec, hp, state, obs, noise[t], e)
            # No resets: an ended episode is masked out until every one has ended.
            out = jax.vmap(env.transition)(env_keys[t], env_state, action)
            stepped = jax.tree.map(lambda c, x: x.astype(c.dtype), env_state, out.state)
            total, alive = count_eval_step(total, alive, out.reward, out.terminated, out.truncated, jnp)
            return t + 1, stepped, out.obs, total, alive

        init = (jnp.zeros((), jnp.int32), env_state, obs, jnp.zeros((2 * e,), jnp.float32), jnp.ones((2 * e,), bool))
        total = jax.lax.while_loop(cond, body, init)[3]
        return out.at[r].set(total.reshape(2, e))

    return jax.lax.fori_loop(0, rounds, one_round, jnp.zeros((max_rounds, 2, e), jnp.float32))


# -- the host collector (gymnasium) ----------------------------------------------------


@dataclasses.dataclass
class HostTiming:
    """Seconds spent in each phase since the collector was built (for benchmarks)."""

    rollout_s: float = 0.0
    update_s: float = 0.0
    eval_s: float = 0.0
    env_steps: int = 0


def lane_groups(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(unique, position)`` of lanes with identical ``rows [L, k]``: lane ``l`` is
    a copy of lane ``unique[position[l]]`` (the first lane with its row)."""
    rows = np.ascontiguousarray(rows).reshape(rows.shape[0], -1)
    _, first, position = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep lanes in their given order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order], rank[position.reshape(-1)]


def lane_identity(keys, hparams: HParams) -> np.ndarray:
    """``[L, k]`` rows that are equal exactly for lanes that compute the same thing."""
    keys = np.asarray(keys).reshape(np.shape(keys)[0], -1).view(np.uint32).astype(np.float64)
    hp = np.stack([np.asarray(x, np.float32).astype(np.float64) for x in hparams], axis=1)
    return np.concatenate([keys, hp], axis=1)


class ActPrograms(NamedTuple):
    """The host collector's lane programs: a rollout step's ``act`` and evaluation's, by episode count."""

    act: LaneProgram
    eval_act: dict[int, LaneProgram]


class HostCollector:
    """Every lane's host-stepped envs (under several processes, this process's lanes').

    ``env`` is a ``GymnasiumEnv`` or a ``NativeEnv``: what it gives is its
    ``vector_env(num_envs, num_workers)``; where it ``saves_state``,
    ``env_state``/``set_env_state`` hold every lane's envs exactly, so that a
    resumed run continues its episodes.

    Lanes that compute the same thing (the same key and hyperparameters:
    the copies that pad a lane axis) share their envs, which step once with
    the first such lane's actions, so a copy costs no env steps.

    Randomness is per lane and independent of what else runs: env ``i`` of a
    lane is seeded with ``env_seeds(lane key, …)[i]``, the action keys
    come from the learner's key as the scan collector splits it.
    """

    def __init__(self, spec: LearnerSpec, env, mesh: LaneMesh, num_workers: int | None = None):
        """``mesh`` is the driver's ``LaneMesh``: its ``jit`` compiles ``act``, and under
        several processes this collector steps the envs of this process's lanes only
        (``mesh.to_local`` / ``from_local`` between them and the programs)."""
        self.spec = spec
        self.mesh = mesh
        self.env = env
        self.num_workers = num_workers
        self.timing = HostTiming()
        self._vec = None  # env.vector_env(...)
        self._unique = self._position = None
        self._obs = None  # [U, N, obs_dim]
        self._episodes: EpisodeCarry | None = None  # [U, N]
        self._env_rows: list[dict[str, np.ndarray]] = []  # per rollout since the last take_env_metrics: {name: [L]}

        def act(hp, view, obs, step_key):
            k_act, _ = jax.random.split(step_key)
            policy = spec.make_policy(hp)
            return learner.act(spec, hp, view, obs, policy.noise(k_act, (obs.shape[0],)))

        def eval_act(hp, view, eval_key, iteration, t, obs, num_episodes: int):
            """``obs [2E, obs_dim]``: the first ``E`` act by sampling, the rest greedily."""
            key = jax.random.fold_in(jax.random.fold_in(eval_key, iteration), t)
            policy = spec.make_policy(hp)
            noise = policy.noise(key, (num_episodes,))
            noise = jnp.concatenate([noise, jnp.zeros_like(noise)])
            return learner.eval_actions(spec, hp, view, obs, noise, num_episodes)

        self._eval_act_lane = eval_act
        # ``_jitted`` traces on its first call (evaluation's program is built per episode
        # count when first asked for); ``compile`` sets ``_compiled`` for one lane layout.
        self._jitted = ActPrograms(act=mesh.jit(jax.vmap(act), (True, True, True, True)), eval_act={})
        self._compiled: ActPrograms | None = None

    def _jitted_eval_act(self, num_episodes: int) -> LaneProgram:
        if num_episodes not in self._jitted.eval_act:
            fn = jax.vmap(lambda hp, v, k, it, t, o: self._eval_act_lane(hp, v, k, it, t, o, num_episodes),
                          in_axes=(0, 0, 0, 0, None, 0))
            self._jitted.eval_act[num_episodes] = self.mesh.jit(fn, (True, True, True, True, False, True))
        return self._jitted.eval_act[num_episodes]

    def _act_program(self) -> LaneProgram:
        return self._jitted.act if self._compiled is None else self._compiled.act

    def _eval_act_program(self, num_episodes: int) -> LaneProgram:
        if self._compiled is not None and num_episodes in self._compiled.eval_act:
            return self._compiled.eval_act[num_episodes]
        return self._jitted_eval_act(num_episodes)

    def lower(self, hparams, view, step_keys, eval_episodes) -> dict:
        """``{"act": lowered, ("eval_act", episodes): lowered, ...}``: ``act`` and evaluation's ``act``
        for these lane shapes (``ShapeDtypeStruct`` s); ``set_compiled`` takes them compiled."""
        sds = jax.ShapeDtypeStruct
        lanes = step_keys.shape[0]
        key = sds((lanes,) + step_keys.shape[2:], step_keys.dtype)
        obs = sds((lanes, self.spec.num_envs, self.env.obs_dim), jnp.float32)
        lowered = {"act": self._jitted.act.lower(hparams, view, obs, key)}
        for e in eval_episodes:
            obs_e = sds((lanes, 2 * e, self.env.obs_dim), jnp.float32)
            it, t = sds((lanes,), jnp.int32), sds((), jnp.int32)
            lowered[("eval_act", e)] = self._jitted_eval_act(e).lower(hparams, view, key, it, t, obs_e)
        return lowered

    def set_compiled(self, compiled: dict) -> None:
        """Run the programs ``lower`` gave, compiled (``{name: compiled}``)."""
        self._compiled = ActPrograms(act=compiled["act"],
                                     eval_act={k[1]: v for k, v in compiled.items() if k != "act"})

    def batch_shapes(self, lanes: int) -> tuple[Transition, EpisodeStats]:
        """What ``rollout`` returns for ``lanes`` lanes, as ``ShapeDtypeStruct`` s:
        ``Transition [lanes, T, N, ...]`` and ``EpisodeStats [lanes]``."""
        horizon, n, obs_dim = self.spec.rollout_steps, self.spec.num_envs, self.env.obs_dim
        space = self.env.action_space
        act_shape = () if space.discrete else (space.action_dim,)
        sds = jax.ShapeDtypeStruct
        traj = Transition(
            obs=sds((lanes, horizon, n, obs_dim), np.float32),
            action=sds((lanes, horizon, n) + act_shape, np.int32 if space.discrete else np.float32),
            reward=sds((lanes, horizon, n), np.float32),
            terminated=sds((lanes, horizon, n), np.bool_),
            truncated=sds((lanes, horizon, n), np.bool_),
            next_obs=sds((lanes, horizon, n, obs_dim), np.float32),
            time_index=sds((lanes, horizon, n), np.int32),
        )
        ep = EpisodeStats(sds((lanes,), np.float32), sds((lanes,), np.float32), sds((lanes,), np.int32))
        return traj, ep

    def set_lanes(self, identity: np.ndarray):
        """Take the lanes of ``identity`` (``lane_identity`` rows, ``[L, k]``): the lanes with equal
        rows share one set of envs, and the env workers for one set per distinct row are
        started (again only when that number changes). ``reset`` does this first; a driver
        calls it before ``reset`` to start the workers while it compiles."""
        self._unique, self._position = lane_groups(identity)
        self._ensure_envs(len(self._unique))

    def reset(self, identity: np.ndarray, collector_keys: np.ndarray, iteration: int | None = None):
        """Seed and reset every lane's training envs from its raw key (``collector_keys [L, 2]``),
        and the iteration when a resumed run restarts them there."""
        self.set_lanes(identity)
        n = self.spec.num_envs
        stream = (TRAIN_STREAM,) if iteration is None else (TRAIN_STREAM, iteration)
        seeds = [x for k in np.asarray(collector_keys)[self._unique] for x in env_seeds(k, n, *stream)]
        u = len(self._unique)
        self._obs = self._vec.reset(seeds).reshape(u, n, -1)
        self._episodes = EpisodeCarry(np.zeros((u, n), np.float64), np.zeros((u, n), np.int32))

    def rollout(self, hparams, view: PolicyView, step_keys) -> tuple[Transition, EpisodeStats]:
        """``rollout_steps`` steps of every lane's envs; ``Transition [L, T, N, ...]``, ``EpisodeStats [L]``."""
        if self._obs is None:
            raise RuntimeError("reset the collector before a rollout")
        t0 = time.perf_counter()
        unique, position = self._unique, self._position
        lanes = len(position)
        copies = len(unique) != lanes
        u, n, horizon, obs_dim = len(unique), self.spec.num_envs, self.spec.rollout_steps, self.env.obs_dim
        mesh = self.mesh
        step_keys = mesh.to_local(step_keys)
        act_shape = () if self.env.action_space.discrete else (self.env.action_space.action_dim,)
        act = self._act_program()
        # Fresh buffers every rollout: the update may still read the last ones.
        traj = Transition(*(np.empty(s.shape, s.dtype) for s in self.batch_shapes(u)[0]))
        ep = EpisodeStats(np.zeros((u,), np.float64), np.zeros((u,), np.float64), np.zeros((u,), np.int32))
        obs, episodes = self._obs, self._episodes
        reports = isinstance(self._vec, ReportsSteps)
        sums = {name: np.zeros((u,)) for name in self._vec.info_names} if reports else {}
        for t in range(horizon):
            traj.obs[:, t] = obs
            traj.time_index[:, t] = episodes.episode_length
            lane_obs = mesh.from_local(obs[position] if copies else obs)
            actions = mesh.to_local(act(hparams, view, lane_obs, mesh.from_local(step_keys[:, t])))
            if copies:
                actions = actions[unique]
            traj.action[:, t] = actions
            out = self._vec.step(actions.reshape((u * n,) + act_shape))
            reward = out.reward.reshape(u, n)
            terminated = out.terminated.reshape(u, n)
            truncated = out.truncated.reshape(u, n)
            traj.reward[:, t], traj.terminated[:, t], traj.truncated[:, t] = reward, terminated, truncated
            traj.next_obs[:, t] = out.final_obs.reshape(u, n, obs_dim)
            episodes, ep = count_step(episodes, ep, reward, terminated, truncated, np)
            obs = out.obs.reshape(u, n, obs_dim)
            for name, value in (self._vec.step_info().items() if reports else ()):
                sums[name] += value.reshape(u, n).sum(axis=1)
        self._obs, self._episodes = obs, episodes
        if reports:  # diverged: a count per iteration; the rest: means over the iteration's steps, in float32
            # as every metric (and as lanes gathered over processes arrive: JAX's collectives carry float32)
            self._env_rows.append({name: (total if name == "diverged" else total / (horizon * n))[position]
                                   .astype(np.float32) for name, total in sums.items()})
        ep = EpisodeStats(ep.return_sum.astype(np.float32), ep.length_sum.astype(np.float32), ep.count)
        if copies:
            traj, ep = (jax.tree.map(lambda x: x[position], tree) for tree in (traj, ep))
        self.timing.rollout_s += time.perf_counter() - t0
        self.timing.env_steps += u * n * horizon
        return traj, ep

    def evaluate(self, hparams, view: PolicyView, eval_keys, iterations, identity, num_episodes: int) -> EvalMetrics:
        """Mean return of ``num_episodes`` fresh episodes per lane, sampled and greedy."""
        total = self.episode_returns(hparams, view, eval_keys, iterations, identity, num_episodes)
        return eval_result(total, num_episodes, np)

    def episode_returns(self, hparams, view: PolicyView, eval_keys, iterations, identity,
                        num_episodes: int) -> np.ndarray:
        """Returns ``[L, 2E]`` of ``E = num_episodes`` fresh episodes per lane, sampled then greedy.

        The eval envs are seeded from the lane's ``eval_key`` and iteration
        (the same starts for both modes), the sampling keys from
        ``fold_in(fold_in(eval_key, iteration), t)``; each episode runs to its end.
        """
        t0 = time.perf_counter()
        e = num_episodes
        mesh = self.mesh
        eval_keys, iterations = mesh.to_local((eval_keys, iterations))
        lanes = eval_keys.shape[0]
        rows = np.concatenate([identity, iterations.reshape(lanes, 1)], axis=1)
        unique, position = lane_groups(rows)
        u = len(unique)
        seeds = []
        for lane in unique:
            starts = env_seeds(eval_keys[lane], e, EVAL_STREAM, int(iterations[lane]))
            seeds += starts + starts
        self._ensure_envs(len(self._unique) if self._unique is not None else u)
        obs = self._vec.eval_reset(seeds).reshape(u, 2 * e, -1)
        fn = self._eval_act_program(e)
        lane_args = mesh.from_local((eval_keys, iterations))
        total = np.zeros((u, 2 * e), np.float64)
        alive = np.ones((u, 2 * e), bool)
        for t in range(self.env.max_episode_steps):
            actions = mesh.to_local(fn(hparams, view, *lane_args, np.int32(t), mesh.from_local(obs[position])))[unique]
            obs, reward, done = self._vec.eval_step(actions.reshape((u * 2 * e,) + actions.shape[2:]))
            done = done.reshape(u, 2 * e)
            total, alive = count_eval_step(total, alive, reward.reshape(u, 2 * e), done, np.zeros_like(done), np)
            obs = obs.reshape(u, 2 * e, -1)
            if not alive.any():
                break
        self.timing.eval_s += time.perf_counter() - t0
        return total[position]

    def take_env_metrics(self) -> dict[str, np.ndarray]:
        """``{name: [L, K]}`` of the ``K`` rollouts since the last call: the env's own numbers
        (``sottac_jax.envs.env_metric_names``; empty for an env that reports none)."""
        rows, self._env_rows = self._env_rows, []
        if not rows:
            return {}
        return {name: np.stack([r[name] for r in rows], axis=1) for name in rows[0]}

    # -- the envs' state (envs that save it: NativeEnv, MujocoEnv) ------------------------

    @property
    def saves_state(self) -> bool:
        """Whether the envs' state can be saved (``env_state``): a MuJoCo state can, a Box2D world cannot."""
        return self.env.saves_state

    def _carry_width(self) -> int:
        return self.env.obs_dim + 3  # obs (float32), episode return (float64), episode length (int32)

    def env_state_shape(self, lanes: int) -> jax.ShapeDtypeStruct:
        """``[lanes, N, W]`` uint32: what ``env_state`` returns."""
        width = self.env.state_width() + self._carry_width()
        return jax.ShapeDtypeStruct((lanes, self.spec.num_envs, width), np.uint32)

    def env_state(self) -> np.ndarray:
        """``[L, N, W]`` uint32: every lane's envs and this collector's episode carry, packed exactly."""
        u, n = len(self._unique), self.spec.num_envs
        envs = self._vec.get_state().reshape(u, n, -1)
        carry = [np.ascontiguousarray(self._obs, np.float32).view(np.uint32),
                 np.ascontiguousarray(self._episodes.episode_return, np.float64)[..., None].view(np.uint32),
                 np.ascontiguousarray(self._episodes.episode_length, np.int32)[..., None].view(np.uint32)]
        return np.concatenate([envs] + carry, axis=-1)[self._position]

    def set_env_state(self, identity: np.ndarray, state) -> None:
        """Continue from ``env_state``'s ``state [L, N, W]`` for the lanes of ``identity``."""
        self.set_lanes(identity)
        state = np.ascontiguousarray(np.asarray(state)[self._unique], np.uint32)
        u, n, obs_dim = len(self._unique), self.spec.num_envs, self.env.obs_dim
        envs, obs, ret, length = np.split(state, np.cumsum([state.shape[-1] - obs_dim - 3, obs_dim, 2]), axis=-1)
        self._vec.set_state(envs.reshape(u * n, -1))
        self._obs = obs.copy().view(np.float32)
        self._episodes = EpisodeCarry(ret.copy().view(np.float64)[..., 0], length.copy().view(np.int32)[..., 0])

    @property
    def vector_env(self):
        """The training/evaluation envs (``None`` before ``reset``)."""
        return self._vec

    def close(self):
        """Stop the env workers (also done when the collector is garbage-collected)."""
        if self._vec is not None:
            self._vec.close()
            self._vec = None

    def _ensure_envs(self, unique_lanes: int):
        total = unique_lanes * self.spec.num_envs
        if self._vec is not None and self._vec.num_envs != total:
            self.close()
        if self._vec is None:
            self._vec = self.env.vector_env(total, self.num_workers)
