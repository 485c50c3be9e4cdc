"""Host-stepped environments (gymnasium) bridged to the jitted, seed-vmapped update.

``HostDriver(config, env)`` is the ``sottac_jax.run.Driver`` for a
``GymnasiumEnv``. Per iteration, for all ``S`` seeds at once:

1. the host steps ``S × num_envs`` gymnasium envs for ``rollout_steps``
   steps; each step is one call of a jitted, seed-vmapped ``Trainer.act``
   (``obs [S, N, obs_dim] -> actions [S, N]``);
2. the host fills ``Transition [S, T, N, ...]`` and ``EpisodeStats [S]``;
3. one jitted ``vmap(Trainer.update)`` runs critic then actor on the batch.

What a batch contains is exactly what the JAX trainer's scan produces:
autoreset happens in the same step (gymnasium's ``AutoresetMode.SAME_STEP``),
so no reset transition enters a batch; ``next_obs`` is the true final
observation where an episode ended (``info["final_obs"]``), so truncation
bootstraps from it; ``time_index`` is the step within the episode.

Randomness is per seed and independent of what else runs: env ``i`` of a
seed is seeded with ``env_seeds(key, …)[i]`` (a ``numpy.random.SeedSequence``
of the seed's PRNG key), and the action keys come from ``TrainState.key``
split as the JAX trainer splits it. The same seed gives the same numbers,
run after run; alone or beside other seeds its rollouts are the same, and
only the jitted update's rounding may differ (XLA:CPU compiles a vmap of
another width differently: about 1 ulp in θ per step).

The envs can be stepped in worker processes (``num_workers``; the envs of all
seeds are split into contiguous shards, each a gymnasium ``SyncVectorEnv``)
or in this process (``num_workers=0``). Box2D holds the GIL, so threads would
not help; processes let the envs use every core while the jitted update
uses them in turn.
"""

from __future__ import annotations

import dataclasses
import multiprocessing.connection
import os
import pickle
import socket
import subprocess
import sys
import time
import traceback
import weakref
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax.config import TrainConfig
from sottac_jax.envs.gymnasium_env import GymnasiumEnv
from sottac_jax.train import EpisodeStats, EvalMetrics, IterationMetrics, Transition, make_train, normalize

TRAIN_STREAM = 0
EVAL_STREAM = 1
WORKERS_ENV_VAR = "SOTTAC_HOST_WORKERS"


def env_seeds(key_data, count: int, *stream: int) -> list[int]:
    """``count`` gymnasium seeds from one seed's raw PRNG key ``[2]`` and a stream id.

    ``stream`` is ``(TRAIN_STREAM,)`` for the training envs and
    ``(EVAL_STREAM, iteration)`` for the fresh envs of an evaluation.
    """
    entropy = [int(x) for x in np.asarray(key_data, np.uint32).reshape(-1)]
    words = np.random.SeedSequence(entropy, spawn_key=tuple(int(s) for s in stream)).generate_state(count)
    return [int(w) for w in words]


MIN_ENVS_PER_WORKER = 8


def default_num_workers(num_envs: int) -> int:
    """``$SOTTAC_HOST_WORKERS`` if set; else one worker per usable core, with at least
    ``MIN_ENVS_PER_WORKER`` envs each (the parent pays a round trip per worker and
    step); 0 (step in this process) where that leaves fewer than two workers."""
    if os.environ.get(WORKERS_ENV_VAR):
        return int(os.environ[WORKERS_ENV_VAR])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = min(cores, num_envs // MIN_ENVS_PER_WORKER)
    return workers if workers >= 2 else 0


class StepResult(NamedTuple):
    """One step of ``E`` envs: ``obs [E, obs_dim]`` is where the next action is
    taken (a new episode's first observation after an end), ``final_obs`` is
    the true ``s_{t+1}``; ``truncated`` excludes ``terminated``."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray


class _Shard:
    """A contiguous block of envs: a ``SyncVectorEnv`` for training, single envs for evaluation."""

    def __init__(self, env: GymnasiumEnv, num_envs: int):
        self.env = env
        self.num_envs = num_envs
        self.vec = env.make_vector(num_envs)
        self.eval_envs: list = []
        self.eval_alive = np.zeros((0,), bool)

    def reset(self, seeds: list[int]) -> np.ndarray:
        obs, _ = self.vec.reset(seed=list(seeds))
        return np.array(obs, np.float32)

    def step(self, actions: np.ndarray) -> StepResult:
        obs, reward, terminated, truncated, info = self.vec.step(self.env.to_env_actions(actions))
        obs = np.array(obs, np.float32)
        final_obs = obs.copy()
        if "_final_obs" in info:
            for i in np.flatnonzero(info["_final_obs"]):
                final_obs[i] = info["final_obs"][i]
        terminated = np.asarray(terminated, bool)
        return StepResult(
            obs=obs,
            reward=np.asarray(reward, np.float32),
            terminated=terminated,
            truncated=np.asarray(truncated, bool) & ~terminated,
            final_obs=final_obs,
        )

    def eval_reset(self, seeds: list[int]) -> np.ndarray:
        while len(self.eval_envs) < len(seeds):
            self.eval_envs.append(self.env.make_single())
        self.eval_alive = np.ones((len(seeds),), bool)
        obs = np.zeros((len(seeds), self.env.obs_dim), np.float32)
        for i, seed in enumerate(seeds):
            obs[i] = self.eval_envs[i].reset(seed=int(seed))[0]
        return obs

    def eval_step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step the envs whose episode goes on; ``(obs, reward, done)``, 0 reward for the others."""
        n = len(self.eval_alive)
        obs = np.zeros((n, self.env.obs_dim), np.float32)
        reward = np.zeros((n,), np.float64)
        env_actions = self.env.to_env_actions(actions)
        for i in np.flatnonzero(self.eval_alive):
            o, r, terminated, truncated, _ = self.eval_envs[i].step(env_actions[i])
            obs[i], reward[i] = o, r
            if terminated or truncated:
                self.eval_alive[i] = False
        return obs, reward, ~self.eval_alive.copy()

    def close(self):
        self.vec.close()
        for e in self.eval_envs:
            e.close()


def _action_layout(env: GymnasiumEnv) -> tuple[np.dtype, tuple[int, ...]]:
    space = env.action_space
    return (np.dtype(np.int32), ()) if space.discrete else (np.dtype(np.float32), (space.action_dim,))


def _pack_step(out: StepResult) -> bytes:
    """``[n, 2·obs_dim + 3]`` float32: obs, final_obs, reward, terminated, truncated (exact in float32)."""
    flags = np.stack([out.reward, out.terminated, out.truncated], axis=1).astype(np.float32)
    return np.concatenate([out.obs, out.final_obs, flags], axis=1).tobytes()


def _unpack_step(buf: bytes, obs_dim: int) -> StepResult:
    packed = np.frombuffer(buf, np.float32).reshape(-1, 2 * obs_dim + 3)
    return StepResult(
        obs=packed[:, :obs_dim],
        reward=packed[:, 2 * obs_dim],
        terminated=packed[:, 2 * obs_dim + 1] != 0,
        truncated=packed[:, 2 * obs_dim + 2] != 0,
        final_obs=packed[:, obs_dim : 2 * obs_dim],
    )


def _serve(fd: int):
    """A worker process: the first message is ``(env, num_envs)``, then shard method calls.

    ``step``, called every env step, travels as raw bytes (``b"S"`` + actions,
    answered by ``_pack_step``); everything else is pickled after ``b"P"``.
    """
    conn = multiprocessing.connection.Connection(fd)
    shard = None
    try:
        env, num_envs = pickle.loads(conn.recv_bytes())
        shard = _Shard(env, num_envs)
        dtype, shape = _action_layout(env)
        conn.send_bytes(b"P" + pickle.dumps((True, None)))
        while True:
            msg = conn.recv_bytes()
            try:
                if msg[:1] == b"S":
                    actions = np.frombuffer(msg, dtype, offset=1).reshape((num_envs,) + shape)
                    conn.send_bytes(b"S" + _pack_step(shard.step(actions)))
                    continue
                method, args = pickle.loads(msg[1:])
                if method == "close":
                    break
                conn.send_bytes(b"P" + pickle.dumps((True, getattr(shard, method)(*args))))
            except Exception:  # noqa: BLE001 - reported to the parent
                conn.send_bytes(b"P" + pickle.dumps((False, traceback.format_exc())))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        if shard is not None:
            shard.close()
        conn.close()


class _LocalShard:
    def __init__(self, env, num_envs):
        self.shard = _Shard(env, num_envs)
        self.result = None

    def send(self, method, *args):
        self.result = getattr(self.shard, method)(*args)

    def recv(self):
        return self.result

    def close(self):
        self.shard.close()


class _RemoteShard:
    """A shard in a child interpreter, spoken to over a socket pair.

    The child is a plain ``python -c`` (not a ``multiprocessing`` spawn, which
    would re-import the caller's ``__main__`` and so demand a main guard of
    every script), and it never forks the multithreaded JAX process.
    """

    def __init__(self, env, num_envs):
        parent, child = socket.socketpair()
        root = str(Path(__file__).resolve().parents[2])
        path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        code = f"from sottac_jax.envs.host import _serve; _serve({child.fileno()})"
        self.process = subprocess.Popen(
            [sys.executable, "-c", code],
            pass_fds=(child.fileno(),),
            env={**os.environ, "PYTHONPATH": path, "JAX_PLATFORMS": "cpu"},
        )
        child.close()
        self.conn = multiprocessing.connection.Connection(parent.detach())
        self.conn.send_bytes(pickle.dumps((env, num_envs)))
        self.action_dtype = _action_layout(env)[0]
        self.obs_dim = env.obs_dim

    def wait_ready(self):
        self.recv()

    def send(self, method, *args):
        if method == "step":
            (actions,) = args
            self.conn.send_bytes(b"S" + np.ascontiguousarray(actions, self.action_dtype).tobytes())
        else:
            self.conn.send_bytes(b"P" + pickle.dumps((method, args)))

    def recv(self):
        try:
            buf = self.conn.recv_bytes()
            if buf[:1] == b"S":
                return _unpack_step(buf[1:], self.obs_dim)
            ok, value = pickle.loads(buf[1:])
        except EOFError as err:
            raise RuntimeError(f"gymnasium worker exited (status {self.process.poll()})") from err
        if not ok:
            raise RuntimeError(f"gymnasium worker failed:\n{value}")
        return value

    def close(self):
        try:
            self.conn.send_bytes(b"P" + pickle.dumps(("close", ())))
        except OSError:
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.conn.close()


def _close_shards(shards):
    for shard in shards:
        shard.close()


class HostVectorEnv:
    """``num_envs`` copies of a gymnasium env over ``num_workers`` processes (0: this process).

    Envs are split into contiguous shards; ``step`` sends every shard its
    actions before waiting for any, so the shards step in parallel.
    """

    def __init__(self, env: GymnasiumEnv, num_envs: int, num_workers: int = 0):
        self.env = env
        self.num_envs = num_envs
        self.num_workers = num_workers
        if num_workers <= 0:
            bounds = [0, num_envs]
            self.shards = [_LocalShard(env, num_envs)]
        else:
            n = min(num_workers, num_envs)
            bounds = [round(i * num_envs / n) for i in range(n + 1)]
            self.shards = []
            try:
                for lo, hi in zip(bounds[:-1], bounds[1:]):
                    self.shards.append(_RemoteShard(env, hi - lo))
                for shard in self.shards:
                    shard.wait_ready()
            except BaseException:
                _close_shards(self.shards)
                raise
        self.slices = [slice(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:])]
        self._eval_slices = self.slices
        self._finalizer = weakref.finalize(self, _close_shards, self.shards)

    def close(self):
        self._finalizer()

    def _call(self, method, per_shard_args):
        for shard, args in zip(self.shards, per_shard_args):
            shard.send(method, *args)
        return [shard.recv() for shard in self.shards]

    def reset(self, seeds: list[int]) -> np.ndarray:
        """Seed and reset every env; ``obs [num_envs, obs_dim]``."""
        assert len(seeds) == self.num_envs
        return np.concatenate(self._call("reset", [(seeds[s],) for s in self.slices]))

    def step(self, actions: np.ndarray) -> StepResult:
        """``actions [num_envs, ...]`` (policy actions) -> ``StepResult``."""
        parts = self._call("step", [(actions[s],) for s in self.slices])
        return StepResult(*(np.concatenate(x) for x in zip(*parts)))

    def eval_reset(self, seeds: list[int]) -> np.ndarray:
        """Fresh single envs, one per seed, spread over the shards; ``obs [len(seeds), obs_dim]``."""
        n, k = len(seeds), len(self.shards)
        bounds = [round(i * n / k) for i in range(k + 1)]
        self._eval_slices = [slice(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:])]
        return np.concatenate(self._call("eval_reset", [(seeds[s],) for s in self._eval_slices]))

    def eval_step(self, actions: np.ndarray):
        """Step the evaluation envs still in their episode; ``(obs, reward, done)``."""
        parts = self._call("eval_step", [(actions[s],) for s in self._eval_slices])
        return tuple(np.concatenate(x) for x in zip(*parts))


class _PolicyView(NamedTuple):
    """The part of ``TrainState`` that acting reads (keeps per-step dispatch small)."""

    policy_params: Any
    obs_stats: Any


@dataclasses.dataclass
class HostTiming:
    """Seconds spent in each phase since the driver was built (for benchmarks)."""

    rollout_s: float = 0.0
    update_s: float = 0.0
    eval_s: float = 0.0
    env_steps: int = 0


def _lane_groups(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(unique, position)`` of lanes with identical ``rows [L, k]``: lane ``l`` is
    a copy of lane ``unique[position[l]]`` (the first lane with its row)."""
    rows = np.ascontiguousarray(rows).reshape(rows.shape[0], -1)
    _, first, position = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep lanes in their given order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order], rank[position.reshape(-1)]


class HostDriver:
    """``Driver`` for a host-stepped ``GymnasiumEnv``: all seeds' envs on the host, one jitted update.

    The env state (observations, running episode returns, lengths) lives here,
    not in ``TrainState`` (whose ``env`` is ``None``); ``init`` resets it.
    The number of lanes is that of the keys given to ``compile`` / ``init``
    (``sottac_jax.run`` may run a lone seed beside a copy of itself); lanes
    with the same key share their envs, which are stepped once with the
    first lane's actions, so a copy costs no env steps.
    """

    def __init__(self, config: TrainConfig, env: GymnasiumEnv, num_workers: int | None = None):
        self.config = config
        self.env = env
        self.trainer = make_train(config, env)
        self.num_lanes = len(config.seeds)
        self.num_workers = num_workers
        self.timing = HostTiming()
        self._vec: HostVectorEnv | None = None
        self._unique = self._position = None  # lane groups of the training envs
        self._obs = self._return = self._length = None  # [U, N, ...]: per unique lane
        trainer, horizon = self.trainer, config.rollout_steps

        def begin_rollout(state):
            # As the JAX trainer's iteration: one split for the rollout, one key per step.
            key, k_roll = jax.random.split(state.key)
            return state.replace(key=key), jax.random.split(k_roll, horizon)

        def act(view: _PolicyView, obs, step_key):
            k_act, _ = jax.random.split(step_key)
            return trainer.act(view, obs, k_act)

        def eval_act(view: _PolicyView, eval_key, iteration, t, obs, num_episodes: int):
            """``obs [2E, obs_dim]``: the first ``E`` act by sampling, the rest greedily."""
            key = jax.random.fold_in(jax.random.fold_in(eval_key, iteration), t)
            sampled = trainer.act(view, obs[:num_episodes], key)
            x = obs[num_episodes:]
            x = normalize(view.obs_stats, x) if config.normalize_obs else x
            greedy = jax.vmap(trainer.policy.mode, in_axes=(None, 0))(view.policy_params, x)
            return jnp.concatenate([sampled, greedy.astype(sampled.dtype)])

        self._begin = jax.jit(jax.vmap(begin_rollout))
        self._act = jax.jit(jax.vmap(act))
        self._update = jax.jit(jax.vmap(trainer.update), donate_argnums=0)
        # lax.map, as run.JaxDriver: batched orthogonal-initialiser QRs side by side can
        # deadlock XLA:CPU's intra-op pool on jaxlib 0.10.
        self._init = jax.jit(lambda keys: jax.lax.map(trainer.init_learner, keys))
        self._eval_act_fn = eval_act
        self._eval_act = {}

    # -- the Driver protocol -------------------------------------------------

    def compile(self, keys) -> float:
        """Start the env workers and compile init, act, update and evaluation's act for ``keys [L, 2]``."""
        start = time.perf_counter()
        keys = jnp.asarray(keys)
        self._set_lanes(np.asarray(keys))
        shapes = jax.eval_shape(self._init, keys)
        view = _PolicyView(shapes.policy_params, shapes.obs_stats)
        lanes, n, obs_dim = self.num_lanes, self.config.num_envs, self.env.obs_dim
        obs = jax.ShapeDtypeStruct((lanes, n, obs_dim), jnp.float32)
        step_key = jax.ShapeDtypeStruct(shapes.key.shape, shapes.key.dtype)
        traj, ep = self._batch_shapes()
        self._init = self._init.lower(keys).compile()
        self._begin = self._begin.lower(shapes).compile()
        self._act = self._act.lower(view, obs, step_key).compile()
        self._update = self._update.lower(shapes, traj, ep).compile()
        for e in {self.config.eval_episodes, self.config.final_eval_episodes}:
            self._eval_fn(e, shapes)
        return time.perf_counter() - start

    def init(self, keys):
        """Fresh learners for ``keys [L, 2]`` and freshly seeded, reset training envs."""
        keys = jnp.asarray(keys)
        key_data = np.asarray(keys)
        self._set_lanes(key_data)
        n = self.config.num_envs
        seeds = [x for k in key_data[self._unique] for x in env_seeds(k, n, TRAIN_STREAM)]
        obs = self._vec.reset(seeds)
        u = len(self._unique)
        self._obs = obs.reshape(u, n, -1)
        self._return = np.zeros((u, n), np.float64)
        self._length = np.zeros((u, n), np.int32)
        return self._init(keys)

    def chunk(self, state):
        """``iterations_per_chunk`` iterations; metrics ``[L, K]`` (numpy)."""
        rows = []
        for _ in range(self.config.iterations_per_chunk):
            state, traj, ep = self.rollout(state)
            t0 = time.perf_counter()
            state, metrics = self._update(state, traj, ep)
            jax.block_until_ready(state.policy_params)
            self.timing.update_s += time.perf_counter() - t0
            rows.append(metrics)
        stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs], axis=1), *rows)
        return state, IterationMetrics(*stacked)

    def evaluate(self, state, num_episodes: int) -> EvalMetrics:
        """Mean return of ``num_episodes`` fresh episodes per lane, sampled and greedy.

        The eval envs are seeded from the lane's ``eval_key`` and iteration
        (the same starts for both modes), the sampling keys from
        ``fold_in(fold_in(eval_key, iteration), t)``; each episode runs to its end.
        """
        t0 = time.perf_counter()
        lanes, e = self.num_lanes, num_episodes
        eval_keys = np.asarray(state.eval_key)
        iterations = np.asarray(state.iteration)
        unique, position = _lane_groups(np.concatenate([eval_keys.reshape(lanes, -1), iterations.reshape(lanes, 1)], 1))
        u = len(unique)
        seeds = []
        for lane in unique:
            starts = env_seeds(eval_keys[lane], e, EVAL_STREAM, int(iterations[lane]))
            seeds += starts + starts
        self._ensure_envs(len(self._unique) if self._unique is not None else u)
        obs = self._vec.eval_reset(seeds).reshape(u, 2 * e, -1)
        fn = self._eval_fn(e)
        view = _PolicyView(state.policy_params, state.obs_stats)
        total = np.zeros((u, 2 * e), np.float64)
        for t in range(self.env.max_episode_steps):
            actions = np.asarray(fn(view, state.eval_key, state.iteration, np.int32(t), obs[position]))[unique]
            obs, reward, done = self._vec.eval_step(actions.reshape((u * 2 * e,) + actions.shape[2:]))
            total += reward.reshape(u, 2 * e)
            obs = obs.reshape(u, 2 * e, -1)
            if done.all():
                break
        self.timing.eval_s += time.perf_counter() - t0
        total = total[position]
        return EvalMetrics(
            stochastic_return=total[:, :e].mean(axis=1).astype(np.float32),
            greedy_return=total[:, e:].mean(axis=1).astype(np.float32),
        )

    # -- the rollout ----------------------------------------------------------

    def rollout(self, state):
        """Step every lane's envs ``rollout_steps`` times with the current policy.

        Returns ``(state with its key advanced, Transition [L, T, N, ...],
        EpisodeStats [L])``; the batch is what ``update`` takes.
        """
        if self._obs is None:
            raise RuntimeError("call init(keys) before rollout/chunk")
        t0 = time.perf_counter()
        cfg = self.config
        unique, position = self._unique, self._position
        copies = len(unique) != self.num_lanes
        u, n, horizon, obs_dim = len(unique), cfg.num_envs, cfg.rollout_steps, self.env.obs_dim
        state, step_keys = self._begin(state)
        step_keys = np.asarray(step_keys)
        view = _PolicyView(state.policy_params, state.obs_stats)
        space = self.env.action_space
        act_shape = () if space.discrete else (space.action_dim,)
        # Fresh buffers every rollout: the update may still read the last ones.
        obs_buf = np.empty((u, horizon, n, obs_dim), np.float32)
        next_buf = np.empty((u, horizon, n, obs_dim), np.float32)
        act_buf = np.empty((u, horizon, n) + act_shape, np.int32 if space.discrete else np.float32)
        rew_buf = np.empty((u, horizon, n), np.float32)
        term_buf = np.empty((u, horizon, n), bool)
        trunc_buf = np.empty((u, horizon, n), bool)
        time_buf = np.empty((u, horizon, n), np.int32)
        ep_return = np.zeros((u,), np.float64)
        ep_length = np.zeros((u,), np.float64)
        ep_count = np.zeros((u,), np.int32)
        obs, ret, length = self._obs, self._return, self._length
        for t in range(horizon):
            obs_buf[:, t] = obs
            time_buf[:, t] = length
            actions = np.asarray(self._act(view, obs[position] if copies else obs, step_keys[:, t]))
            if copies:
                actions = actions[unique]
            act_buf[:, t] = actions
            out = self._vec.step(actions.reshape((u * n,) + act_shape))
            reward = out.reward.reshape(u, n)
            terminated = out.terminated.reshape(u, n)
            truncated = out.truncated.reshape(u, n)
            rew_buf[:, t], term_buf[:, t], trunc_buf[:, t] = reward, terminated, truncated
            next_buf[:, t] = out.final_obs.reshape(u, n, obs_dim)
            ret = ret + reward
            length = length + 1
            done = terminated | truncated
            if done.any():
                ep_return += np.where(done, ret, 0.0).sum(axis=1)
                ep_length += np.where(done, length, 0).sum(axis=1)
                ep_count += done.sum(axis=1, dtype=np.int32)
                ret = np.where(done, 0.0, ret)
                length = np.where(done, 0, length).astype(np.int32)
            obs = out.obs.reshape(u, n, obs_dim)
        self._obs, self._return, self._length = obs, ret, length
        traj = Transition(
            obs=obs_buf,
            action=act_buf,
            reward=rew_buf,
            terminated=term_buf,
            truncated=trunc_buf,
            next_obs=next_buf,
            time_index=time_buf,
        )
        ep = EpisodeStats(
            return_sum=ep_return.astype(np.float32),
            length_sum=ep_length.astype(np.float32),
            count=ep_count,
        )
        if copies:
            traj, ep = (jax.tree.map(lambda x: x[position], tree) for tree in (traj, ep))
        self.timing.rollout_s += time.perf_counter() - t0
        self.timing.env_steps += u * n * horizon
        return state, traj, ep

    @property
    def vector_env(self) -> HostVectorEnv | None:
        """The training/evaluation envs (``None`` before ``compile`` / ``init``)."""
        return self._vec

    def close(self):
        """Stop the env workers (also done when the driver is garbage-collected)."""
        if self._vec is not None:
            self._vec.close()
            self._vec = None

    # -- helpers --------------------------------------------------------------

    def _set_lanes(self, key_data: np.ndarray):
        self.num_lanes = int(key_data.shape[0])
        self._unique, self._position = _lane_groups(key_data)
        self._ensure_envs(len(self._unique))

    def _ensure_envs(self, unique_lanes: int):
        total = unique_lanes * self.config.num_envs
        if self._vec is not None and self._vec.num_envs != total:
            self.close()
        if self._vec is None:
            workers = default_num_workers(total) if self.num_workers is None else self.num_workers
            self._vec = HostVectorEnv(self.env, total, workers)

    def _batch_shapes(self):
        cfg, space = self.config, self.env.action_space
        lanes, horizon, n, obs_dim = self.num_lanes, cfg.rollout_steps, cfg.num_envs, self.env.obs_dim
        act_shape = () if space.discrete else (space.action_dim,)
        sds = jax.ShapeDtypeStruct
        traj = Transition(
            obs=sds((lanes, horizon, n, obs_dim), jnp.float32),
            action=sds((lanes, horizon, n) + act_shape, jnp.int32 if space.discrete else jnp.float32),
            reward=sds((lanes, horizon, n), jnp.float32),
            terminated=sds((lanes, horizon, n), jnp.bool_),
            truncated=sds((lanes, horizon, n), jnp.bool_),
            next_obs=sds((lanes, horizon, n, obs_dim), jnp.float32),
            time_index=sds((lanes, horizon, n), jnp.int32),
        )
        ep = EpisodeStats(sds((lanes,), jnp.float32), sds((lanes,), jnp.float32), sds((lanes,), jnp.int32))
        return traj, ep

    def _eval_fn(self, num_episodes: int, shapes=None):
        if num_episodes not in self._eval_act:
            fn = jax.jit(jax.vmap(
                lambda view, k, it, t, obs: self._eval_act_fn(view, k, it, t, obs, num_episodes),
                in_axes=(0, 0, 0, None, 0),
            ))
            if shapes is not None:
                view = _PolicyView(shapes.policy_params, shapes.obs_stats)
                obs = jax.ShapeDtypeStruct((self.num_lanes, 2 * num_episodes, self.env.obs_dim), jnp.float32)
                t = jax.ShapeDtypeStruct((), jnp.int32)
                fn = fn.lower(view, shapes.eval_key, shapes.iteration, t, obs).compile()
            self._eval_act[num_episodes] = fn
        return self._eval_act[num_episodes]
