"""brax's MuJoCo tasks on MuJoCo's C engine, every env of every lane stepped in one call on the host.

``NativeEnv.make("humanoid")`` describes the env (what the trainer needs to
build its policy and critic); ``NativeEnv.vector_env(B)`` builds a
``NativeVectorEnv``: ``B`` envs whose physics is ``NativePhysics`` (brax's
model, solver options and frame skip, stepped by ``mujoco.rollout`` in C
threads with the GIL released) and whose task — observation, reward,
termination, truncation, reset noise — is ``sottac_jax.envs.mujoco.brax_tasks``'s, the one
definition the MJX env is tested against, computed with numpy for all ``B``
envs at once. The host collector drives it as it drives gymnasium's envs
(``sottac_jax.training.collectors.HostCollector``): same-step resets, the true
last observation kept, a separate set of envs for evaluation.

Randomness: env ``i`` is seeded with one integer (``env_seeds``), and its
``k``-th reset draws its noise from ``numpy.random.default_rng((seed, k))``,
so a lane's envs depend on nothing else that runs, and an env's whole state
is its physics state, the fields of its last step, its step in the episode
and its reset count: ``get_state``/``set_state`` save and restore it exactly,
packed as ``uint32`` words (float64 and counters alike, so that neither a
checkpoint nor an all-gather with JAX's 32-bit default can round them).
"""

from __future__ import annotations

import dataclasses
import functools
from types import SimpleNamespace

import numpy as np

from sottac_jax.envs.mujoco.brax_tasks import NATIVE_ENVS, TASKS, model as brax_model, physics as native_physics
from sottac_jax.envs.base import ActionSpace
from sottac_jax.envs.host_vector import (StepResult, TrainAndEvalEnvs, end_eval_step, state_reader,
                                         usable_cores)
from sottac_jax.envs.mujoco.brax_tasks.physics import NativePhysics


@functools.lru_cache(maxsize=None)
def _model_and_frames(env_id: str):
    """brax's model of ``env_id`` with the native sensors, and its frame skip (built once per process)."""
    return native_physics.model_with_sensors(env_id), native_physics.frame_skip(env_id)


def _task(env_id: str, model):
    return TASKS[env_id].from_model(model)


@dataclasses.dataclass(frozen=True)
class NativeEnv:
    """brax's ``env_id`` task with ``episode_length``-step episodes on native MuJoCo physics.

    Actions are clipped to ``[-1, 1]`` as the MJX adapter clips them.
    """

    env_id: str
    name: str
    obs_dim: int
    action_space: ActionSpace
    max_episode_steps: int
    saves_state = True  # a MuJoCo state is saved exactly: a resumed run continues its episodes

    @classmethod
    def make(cls, env_id: str, name: str | None = None, episode_length: int = 1000) -> "NativeEnv":
        if env_id not in NATIVE_ENVS:
            raise ValueError(f"native physics has no port of brax env {env_id!r}; ported: {', '.join(NATIVE_ENVS)}")
        if not (isinstance(episode_length, int) and episode_length >= 1):
            raise ValueError(f"episode_length must be a positive integer, got {episode_length!r}")
        model, _ = _model_and_frames(env_id)
        with NativePhysics(model, 1, 1) as probe:
            fields = probe.reset(model.qpos0[None], np.zeros((1, model.nv)))
        obs = _task(env_id, model).observation(np, fields)
        dim = int(model.nu)
        return cls(env_id=env_id, name=name or f"brax:{env_id}", obs_dim=int(obs.shape[-1]),
                   action_space=ActionSpace(discrete=False, action_dim=dim, low=(-1.0,) * dim, high=(1.0,) * dim),
                   max_episode_steps=episode_length)

    def state_width(self) -> int:
        """The ``uint32`` words of one env's state (``NativeVectorEnv.get_state``)."""
        model, frames = _model_and_frames(self.env_id)
        probe = _Envs(_task(self.env_id, model), model, frames, 1, self.max_episode_steps, 1)
        try:
            return probe.state_width()
        finally:
            probe.close()

    def vector_env(self, num_envs: int, num_workers: int | None = None) -> "NativeVectorEnv":
        """``num_envs`` envs stepped by ``num_workers`` C threads (default: one per usable core)."""
        return NativeVectorEnv(self, num_envs, usable_cores() if num_workers is None else num_workers)


class NativeVectorEnv(TrainAndEvalEnvs):
    """``num_envs`` envs of a ``NativeEnv`` and, for evaluation, fresh ones (the ``HostVectorEnv`` interface).

    ``reset(seeds)`` seeds and resets the training envs; ``step(actions)``
    steps them, resetting an env in the step that ended its episode
    (``StepResult.final_obs`` keeps the true last observation);
    ``eval_reset``/``eval_step`` run one episode per seed in envs of their
    own. ``get_state``/``set_state`` hold the training envs' whole state.
    """

    def __init__(self, env: NativeEnv, num_envs: int, nthread: int = 1):
        model, frames = _model_and_frames(env.env_id)
        self.env = env
        self.num_envs = num_envs
        self.task = _task(env.env_id, model)
        self._nthread = nthread
        self._train = _Envs(self.task, model, frames, num_envs, env.max_episode_steps, nthread)
        self._eval: _Envs | None = None
        self._eval_alive = np.zeros((0,), bool)

    def reset(self, seeds) -> np.ndarray:
        """Seed and reset every training env; ``obs [num_envs, obs_dim]`` float32."""
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset needs one seed per env ({self.num_envs}), got {len(seeds)}")
        return self._train.reset(seeds)

    def step(self, actions):
        """``actions [num_envs, nu]`` -> ``StepResult`` (float32 observations and rewards)."""
        obs, reward, terminated, truncated, final_obs = self._train.step(actions)
        return StepResult(obs=obs, reward=reward, terminated=terminated, truncated=truncated, final_obs=final_obs)

    def eval_reset(self, seeds) -> np.ndarray:
        """Fresh envs, one per seed (each reset once from it); ``obs [len(seeds), obs_dim]``."""
        if self._eval is None or self._eval.num_envs != len(seeds):
            self.close_eval()
            model, frames = _model_and_frames(self.env.env_id)
            self._eval = _Envs(self.task, model, frames, len(seeds), self.env.max_episode_steps, self._nthread)
        self._eval_alive = np.ones((len(seeds),), bool)
        return self._eval.reset(seeds)

    def eval_step(self, actions):
        """Step the evaluation envs; ``(obs, reward, done)``, reward 0 for the envs whose episode had ended."""
        obs, reward, terminated, truncated, _ = self._eval.step(actions, auto_reset=False)
        return (obs, *end_eval_step(self._eval_alive, reward, terminated, truncated))

    @property
    def eval_fields(self) -> dict[str, np.ndarray]:
        """The evaluation envs' fields as of their last step (``qpos``, ``qvel``, ...: ``[len(seeds), ...]``)."""
        if self._eval is None or self._eval.fields is None:
            raise RuntimeError("no evaluation envs: call eval_reset(seeds) first")
        return self._eval.fields


def _words(x: np.ndarray) -> np.ndarray:
    """``[B, ...]`` float64 as ``[B, 2·k]`` uint32 (exact)."""
    return np.ascontiguousarray(x, np.float64).reshape(x.shape[0], -1).view(np.uint32)


class _Envs:
    """``B`` envs: their physics, the fields of their last step, step in the episode, seed and reset count."""

    def __init__(self, task, model, frames: int, num_envs: int, episode_length: int, nthread: int):
        self.task = task
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.physics = NativePhysics(model, frames, num_envs, nthread)
        self.fields: dict[str, np.ndarray] | None = None
        self.steps = np.zeros((num_envs,), np.int64)
        self.seeds = np.zeros((num_envs,), np.uint32)
        self.resets = np.zeros((num_envs,), np.uint32)
        self._shapes = task.reset_uniform_shapes()

    def _starts(self, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos, qvel) [B, ...]`` with the next reset of the envs ``which`` drawn (others zero)."""
        b = self.num_envs
        u = {name: np.zeros((b,) + shape) for name, shape in self._shapes.items()}
        for i in which:
            rng = np.random.default_rng((int(self.seeds[i]), int(self.resets[i])))
            for name, shape in self._shapes.items():
                u[name][i] = rng.random(shape)
            self.resets[i] += 1
        return self.task.reset_noise(np, u)

    def _obs(self, fields) -> np.ndarray:
        return self.task.observation(np, fields).astype(np.float32)

    def reset(self, seeds) -> np.ndarray:
        self.seeds = np.asarray([int(s) for s in seeds], np.uint32)
        self.resets[:] = 0
        self.steps[:] = 0
        self.fields = self.physics.reset(*self._starts(np.arange(self.num_envs)))
        return self._obs(self.fields)

    def step(self, actions, auto_reset: bool = True):
        """``(obs, reward, terminated, truncated, final_obs)``; ``obs`` is a new episode's first where one
        ended (``auto_reset``), ``final_obs`` the true last observation."""
        if self.fields is None:
            raise RuntimeError("step before reset: call reset(seeds) first")
        action = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
        if action.shape != (self.num_envs, self.physics.model.nu):
            raise ValueError(f"actions must have shape {(self.num_envs, self.physics.model.nu)}, got {action.shape}")
        before = self.fields
        after = self.physics.step(self.task.ctrl(np, action))
        reward, _ = self.task.reward(np, before, after, action)
        terminated = np.asarray(self.task.terminated(np, after), bool)
        self.steps += 1
        truncated = brax_model.truncated(np, self.steps, terminated, self.episode_length)
        final_obs = self._obs(after)
        obs = final_obs
        done = terminated | truncated
        if auto_reset and done.any():
            which = np.flatnonzero(done)
            after = self.physics.reset(*self._starts(which), env_mask=done)
            self.steps[which] = 0
            obs = final_obs.copy()
            obs[which] = self._obs({k: v[which] for k, v in after.items()})
        self.fields = after
        return obs, reward.astype(np.float32), terminated, truncated, final_obs

    def _parts(self):
        """The state's parts, each ``[B, k]`` uint32, in their order."""
        return ([self.physics.get_state().view(np.uint32)]
                + [_words(self.fields[name]) for name in sorted(self.fields)]
                + [self.steps.astype(np.uint32)[:, None], self.seeds[:, None], self.resets[:, None]])

    def state_width(self) -> int:
        """The ``uint32`` words of one env's state."""
        fields = sum(2 * int(np.prod(shape)) for shape in self.physics.field_shapes().values())
        return 2 * (self.physics.nstate + self.physics.model.nv) + fields + 3

    def get_state(self) -> np.ndarray:
        if self.fields is None:
            raise RuntimeError("get_state before reset: call reset(seeds) first")
        return np.concatenate(self._parts(), axis=1)

    def set_state(self, state) -> None:
        take = state_reader(state, (self.num_envs, self.state_width()))
        self.physics.set_state(take(2 * (self.physics.nstate + self.physics.model.nv)).view(np.float64))
        shapes = self.physics.field_shapes()
        self.fields = {name: take(2 * int(np.prod(shapes[name]))).view(np.float64).reshape((-1,) + shapes[name])
                       for name in sorted(shapes)}
        self.steps = take(1)[:, 0].astype(np.int64)
        self.seeds = take(1)[:, 0].copy()
        self.resets = take(1)[:, 0].copy()

    def close(self):
        self.physics.close()


def render_episode(env: NativeEnv, act, seed: int, max_steps: int) -> list:
    """One episode of native physics (an evaluation env seeded with ``seed``), its ``(q, qd)`` per step
    drawn by MuJoCo's renderer as brax draws its own states."""
    from sottac_jax.envs.brax_env import mujoco_frames

    vec = env.vector_env(1, 1)
    try:
        obs = vec.eval_reset([seed])
        states = [SimpleNamespace(q=vec.eval_fields["qpos"][0], qd=vec.eval_fields["qvel"][0])]
        for _ in range(max_steps):
            obs, _, done = vec.eval_step(np.asarray(act(np.asarray(obs[0], np.float32)))[None])
            states.append(SimpleNamespace(q=vec.eval_fields["qpos"][0], qd=vec.eval_fields["qvel"][0]))
            if done[0]:
                break
    finally:
        vec.close()
    model = SimpleNamespace(mj_model=native_physics.model_with_sensors(env.env_id))  # what brax's renderer reads
    return mujoco_frames(model, states, env.name)
