"""Host-stepped gymnasium environments in vector form, for any number of worker processes.

JAX-free on purpose: the worker processes run this file alone (``runpy``,
not an import of the ``sottac_jax`` package, which starts JAX), so each
costs a Python interpreter with numpy and gymnasium and nothing more.

``HostVectorEnv`` holds ``num_envs`` copies of one environment, described by
an ``EnvRecipe`` (plain data), split over ``num_workers`` processes (0: this
process), each shard a gymnasium ``SyncVectorEnv`` that resets in the same
step (``AutoresetMode.SAME_STEP``), so that no fake reset transition enters
a batch and the true last observation of an episode is kept
(``StepResult.final_obs``). Evaluation uses single envs, one per episode.

Seeds are per lane and stream: env ``i`` of a lane is seeded with
``env_seeds(key, …)[i]``, a ``numpy.random.SeedSequence`` of the lane's raw
PRNG key, so a lane's envs do not depend on what else runs. Box2D holds the
GIL, so threads would not help; processes let the envs use every core while
the jitted update uses them in turn.
"""

from __future__ import annotations

import multiprocessing.connection
import os
import pickle
import signal
import socket
import subprocess
import sys
import traceback
import weakref
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np


class EnvRecipe(NamedTuple):
    """How to build and drive one gymnasium env: plain data, sent to workers as a tuple.

    ``action_start`` is the ``start`` of a ``Discrete`` space (the policy's
    ``0 … n − 1`` are offset by it); Box actions are clipped to ``[low, high]``.
    """

    env_id: str
    make_kwargs: tuple[tuple[str, Any], ...]
    obs_dim: int
    discrete: bool
    action_dim: int
    action_start: int
    low: tuple[float, ...]
    high: tuple[float, ...]

    def make_single(self):
        """One ``gymnasium.Env`` (with its ``TimeLimit``)."""
        import gymnasium

        return gymnasium.make(self.env_id, disable_env_checker=True, **dict(self.make_kwargs))

    def make_vector(self, num_envs: int):
        """``num_envs`` copies in a ``SyncVectorEnv`` that resets in the same step (``info["final_obs"]``)."""
        import gymnasium

        return gymnasium.vector.SyncVectorEnv(
            [self.make_single for _ in range(num_envs)],
            autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP,
            copy=False,
        )

    def to_env_actions(self, actions: np.ndarray) -> np.ndarray:
        """Policy actions ``[n, ...]`` as the env takes them (offset or clipped)."""
        if self.discrete:
            return np.asarray(actions, np.int64) + self.action_start
        return np.clip(np.asarray(actions, np.float32), np.asarray(self.low, np.float32),
                       np.asarray(self.high, np.float32))


def _recipe(env) -> EnvRecipe:
    return env if isinstance(env, EnvRecipe) else env.recipe()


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


def usable_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def default_num_workers(num_envs: int) -> int:
    """``$SOTTAC_HOST_WORKERS`` if set; else one worker per usable core, with at least
    ``MIN_ENVS_PER_WORKER`` envs each (the parent pays a round trip per worker and
    step); 0 (step in this process) where that leaves fewer than two workers."""
    if os.environ.get(WORKERS_ENV_VAR):
        return int(os.environ[WORKERS_ENV_VAR])
    workers = min(usable_cores(), num_envs // MIN_ENVS_PER_WORKER)
    return workers if workers >= 2 else 0


class HostEnvs(Protocol):
    """What the host collector drives (``HostVectorEnv``, ``NativeVectorEnv``, ``MujocoVectorEnv``):
    ``num_envs`` training envs that reset in the step that ends an episode, and fresh evaluation envs."""

    num_envs: int

    def reset(self, seeds) -> np.ndarray: ...

    def step(self, actions) -> "StepResult": ...

    def eval_reset(self, seeds) -> np.ndarray: ...

    def eval_step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def close(self) -> None: ...


@runtime_checkable
class SavesState(Protocol):
    """A host vector env whose training envs' whole state is saved exactly (``[num_envs, W]`` uint32)."""

    def get_state(self) -> np.ndarray: ...

    def set_state(self, state) -> None: ...


@runtime_checkable
class ReportsSteps(Protocol):
    """A host vector env that reports numbers of its last step besides the reward: ``step_info()`` is
    ``{name: [num_envs]}`` for each of ``info_names`` (``sottac_jax.envs.env_metric_names``)."""

    info_names: tuple[str, ...]

    def step_info(self) -> dict[str, np.ndarray]: ...


def end_eval_step(alive: np.ndarray, reward, terminated, truncated) -> tuple[np.ndarray, np.ndarray]:
    """A batched evaluation step of envs that do not reset: ``(reward, done)`` with reward 0 for the
    envs whose episode had ended before it; ``alive [E]`` is updated in place."""
    reward = np.where(alive, reward, 0.0)
    alive &= ~(np.asarray(terminated) | np.asarray(truncated))
    return reward, ~alive.copy()


def state_reader(state, shape: tuple[int, int]):
    """``take(words)``: the next ``words`` columns of ``state`` (a saved ``[B, W]`` uint32 state, checked
    to be ``shape``) in turn, each contiguous; ``ValueError`` saying both shapes otherwise."""
    state = np.ascontiguousarray(state, np.uint32)
    if state.shape != tuple(shape):
        raise ValueError(f"state must have shape {tuple(shape)}, got {state.shape}")
    at = 0

    def take(words: int) -> np.ndarray:
        nonlocal at
        out = np.ascontiguousarray(state[:, at:at + words])
        at += words
        return out

    return take


class TrainAndEvalEnvs:
    """A host vector env over two batches of one env in this process: ``_train`` (the training envs,
    whose state is saved) and ``_eval`` (the evaluation envs, built by ``eval_reset``, or ``None``)."""

    _train: Any
    _eval: Any = None

    def get_state(self) -> np.ndarray:
        """``[num_envs, W]`` uint32: every training env's whole state (``set_state`` restores it)."""
        return self._train.get_state()

    def set_state(self, state) -> None:
        self._train.set_state(state)

    def close_eval(self):
        if self._eval is not None:
            self._eval.close()
            self._eval = None

    def close(self):
        self._train.close()
        self.close_eval()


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

    def __init__(self, env: EnvRecipe, num_envs: int):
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

    def jax_loaded(self) -> bool:
        """Whether this process has imported JAX (a worker must not)."""
        return "jax" in sys.modules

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


def _action_layout(env: EnvRecipe) -> tuple[np.dtype, tuple[int, ...]]:
    return (np.dtype(np.int32), ()) if env.discrete else (np.dtype(np.float32), (env.action_dim,))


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
    # A Ctrl-C in the terminal reaches the whole process group; the parent decides
    # when to stop (after the chunk, with a checkpoint) and closes the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    conn = multiprocessing.connection.Connection(fd)
    shard = None
    try:
        fields, num_envs = pickle.loads(conn.recv_bytes())
        env = EnvRecipe(*fields)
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

    The child is a plain ``python -c`` running this file (not a
    ``multiprocessing`` spawn, which would re-import the caller's ``__main__``
    and so demand a main guard of every script); it never forks the
    multithreaded JAX process and never imports JAX.
    """

    def __init__(self, env, num_envs):
        parent, child = socket.socketpair()
        path = os.path.abspath(__file__)
        code = f"import runpy; runpy.run_path({path!r}, run_name='worker')['_serve']({child.fileno()})"
        self.process = subprocess.Popen([sys.executable, "-c", code], pass_fds=(child.fileno(),))
        child.close()
        self.conn = multiprocessing.connection.Connection(parent.detach())
        self.conn.send_bytes(pickle.dumps((tuple(env), num_envs)))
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

    def __init__(self, env, num_envs: int, num_workers: int = 0):
        env = _recipe(env)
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


