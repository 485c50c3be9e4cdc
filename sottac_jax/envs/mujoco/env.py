"""Gymnasium's MuJoCo tasks stepped batched in MuJoCo's C engine: every env of every lane in one call.

``MujocoEnv.make("Hopper-v5", **options)`` describes the env (what the trainer
needs: ``obs_dim``, the action box — the actuators' control range, as
Gymnasium's — and the registered time limit); ``vector_env(B)`` builds
``MujocoVectorEnv``, ``B`` envs whose physics is one ``MjBatch`` (MuJoCo's C
batch, persistent data, threads with the GIL released) and whose task is the
task module's, computed with numpy for all ``B`` envs at once.

``MujocoEnvs`` is the batched env itself, Gymnasium's to float64 round-off:
``step`` is ``ctrl = action`` held for ``frame_skip`` ``mj_step`` s, then
``mj_rnePostConstraint`` where the task reads ``cfrc_ext``, then the task's
observation, reward, termination and Gymnasium's ``info`` numbers; the time
limit truncates as ``TimeLimit`` does. An env whose episode ended is reset
in the same step (``final_obs`` keeps the true last observation). An env
whose simulation diverged was reset by MuJoCo inside ``mj_step``, as in
Gymnasium's env; its episode goes on from there, and ``diverged`` counts it.

Randomness: env ``i`` is seeded with one integer, and its ``k``-th reset
draws from ``numpy.random.default_rng((seed, k))``, so its episodes depend
on nothing else that runs; its whole state is the simulation's
``mjSTATE_INTEGRATION`` row (warm start included), the fields of its last
step (what the next reward's "before" reads), its step in the episode, its
seed and its reset count: ``get_state``/``set_state`` save and restore it
exactly, packed as ``uint32`` words.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from sottac_jax.envs.base import ActionSpace
from sottac_jax.envs.host_vector import (StepResult, TrainAndEvalEnvs, end_eval_step, state_reader,
                                         usable_cores)
from sottac_jax.envs.mujoco import TASKS
from sottac_jax.envs.mujoco.batch import MjBatch
from sottac_jax.envs.mujoco.task import check_options, load_model, make_task

STATE_COMPONENTS = ("qpos", "qvel", "ctrl")  # task fields read from the state rows (exact) rather than outputs


def check_task_id(env_id: str) -> type:
    if env_id not in TASKS:
        raise ValueError(f"no native port of {env_id!r}; ported: {', '.join(TASKS)}")
    return TASKS[env_id]


def registered_limit(env_id: str) -> int:
    """Gymnasium's registered time limit of ``env_id`` (``max_episode_steps``)."""
    import gymnasium

    limit = gymnasium.spec(env_id).max_episode_steps
    if limit is None:  # pragma: no cover - every MuJoCo v5 id has one
        raise ValueError(f"{env_id} has no registered time limit")
    return int(limit)


@functools.lru_cache(maxsize=None)
def _task_and_model(env_id: str, options: tuple):
    task = make_task(TASKS[env_id], **dict(options))
    return task, load_model(task.xml_file)


@dataclasses.dataclass(frozen=True)
class MujocoEnv:
    """Gymnasium's ``env_id`` (v5) with keyword arguments ``options`` on native MuJoCo physics."""

    env_id: str
    name: str
    obs_dim: int
    action_space: ActionSpace
    max_episode_steps: int
    options: tuple = ()
    saves_state = True  # the integration state is saved exactly: a resumed run continues its episodes

    @classmethod
    def make(cls, env_id: str, name: str | None = None, max_episode_steps: int | None = None,
             **options) -> "MujocoEnv":
        """Describe ``env_id`` with Gymnasium's keyword arguments ``options`` (checked: ``ValueError``
        naming what is allowed) and ``max_episode_steps`` (default: the registered limit)."""
        check_task_id(env_id)
        if max_episode_steps is None:
            max_episode_steps = registered_limit(env_id)
        if not (isinstance(max_episode_steps, int) and not isinstance(max_episode_steps, bool)
                and max_episode_steps >= 1):
            raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
        key = tuple(sorted(check_options(TASKS[env_id], options).items()))  # lists as tuples: hashable
        task, model = _task_and_model(env_id, key)
        low = tuple(float(v) for v in np.float32(model.actuator_ctrlrange[:, 0]))
        high = tuple(float(v) for v in np.float32(model.actuator_ctrlrange[:, 1]))
        space = ActionSpace(discrete=False, action_dim=int(model.nu), low=low, high=high)
        return cls(env_id=env_id, name=name or env_id, obs_dim=task.observation_size(model), action_space=space,
                   max_episode_steps=max_episode_steps, options=key)

    @property
    def task(self):
        return _task_and_model(self.env_id, self.options)[0]

    def envs(self, num_envs: int, nthread: int = 1) -> "MujocoEnvs":
        """``num_envs`` batched envs (float64, Gymnasium's ``info``), stepped on ``nthread`` threads."""
        task, model = _task_and_model(self.env_id, self.options)
        return MujocoEnvs(task, model, num_envs, self.max_episode_steps, nthread)

    def state_width(self) -> int:
        """The ``uint32`` words of one env's state (``MujocoVectorEnv.get_state``)."""
        envs = self.envs(1)
        try:
            return envs.state_width()
        finally:
            envs.close()

    def vector_env(self, num_envs: int, num_workers: int | None = None) -> "MujocoVectorEnv":
        """``num_envs`` envs stepped by ``num_workers`` C threads (default: one per usable core)."""
        return MujocoVectorEnv(self, num_envs, usable_cores() if num_workers is None else max(num_workers, 1))


class MujocoEnvs:
    """``num_envs`` envs of ``task`` on one ``MjBatch`` (see the module docstring)."""

    def __init__(self, task, model, num_envs: int, episode_length: int, nthread: int = 1):
        self.task = task
        self.model = model
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.physics = MjBatch(model, num_envs, nthread)
        self._outputs = {name: self.physics.field(name) for name in task.fields if name not in STATE_COMPONENTS}
        self.fields: dict[str, np.ndarray] | None = None
        self.steps = np.zeros((num_envs,), np.int64)
        self.seeds = np.zeros((num_envs,), np.uint32)
        self.resets = np.zeros((num_envs,), np.uint32)
        self.diverged = 0  # simulations MuJoCo reset because their state went bad, since the first reset
        self._draws = task.reset_draws()

    def _read(self, which=None) -> dict[str, np.ndarray]:
        """Copies of the fields the task reads, of every env or of the envs ``which``."""
        rows = slice(None) if which is None else which
        out = {name: self.physics.component(name)[rows].copy() for name in self.task.fields
               if name in STATE_COMPONENTS}
        out.update({name: view[rows].copy() for name, view in self._outputs.items()})
        return out

    def _reset(self, which: np.ndarray) -> None:
        """Draw the next reset of the envs ``which`` and start them there (Gymnasium's ``reset``)."""
        draws = {name: np.zeros((len(which),) + shape) for name, (_, shape) in self._draws.items()}
        for row, i in enumerate(which):
            rng = np.random.default_rng((int(self.seeds[i]), int(self.resets[i])))
            for name, (kind, shape) in self._draws.items():
                draws[name][row] = rng.random(shape) if kind == "uniform" else rng.standard_normal(shape)
            self.resets[i] += 1
        qpos, qvel = self.task.reset_state(np, draws)
        self.physics.reset(which, qpos, qvel)
        self.steps[which] = 0

    def reset(self, seeds) -> np.ndarray:
        """Seed every env (one integer each) and reset it; ``obs [B, obs_dim]`` float64."""
        seeds = [int(s) for s in seeds]
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset needs one seed per env ({self.num_envs}), got {len(seeds)}")
        self.seeds = np.asarray(seeds, np.uint32)
        self.resets[:] = 0
        self._reset(np.arange(self.num_envs))
        self.fields = self._read()
        return self.task.observation(np, self.fields)

    def step(self, actions, auto_reset: bool = True):
        """``actions [B, nu]`` -> ``(obs, reward, terminated, truncated, final_obs, info, diverged)``.

        ``truncated`` is ``TimeLimit``'s (the limit reached, terminated or not);
        ``info`` Gymnasium's numbers ``[B]``; ``diverged [B]`` the envs MuJoCo
        reset inside this step. With ``auto_reset``, ``obs`` is a new
        episode's first where one ended; ``final_obs`` is always the step's own.
        """
        if self.fields is None:
            raise RuntimeError("step before reset: call reset(seeds) first")
        action = np.asarray(actions)
        if action.shape != (self.num_envs, self.model.nu):
            raise ValueError(f"actions must have shape {(self.num_envs, self.model.nu)}, got {action.shape}")
        before = self.fields
        diverged = self.physics.step(action, self.task.frame_skip, self.task.rne_post)
        after = self._read()
        final_obs = self.task.observation(np, after)
        reward, info = self.task.reward(np, before, after, action)
        terminated = np.asarray(self.task.terminated(np, after), bool)
        self.steps += 1
        truncated = self.steps >= self.episode_length
        self.diverged += int(diverged.sum())
        obs = final_obs
        done = terminated | truncated
        fields = after
        if auto_reset and done.any():
            which = np.flatnonzero(done)
            self._reset(which)
            fresh = self._read(which)
            fields = {name: v.copy() for name, v in after.items()}  # new arrays: info's values may be views
            for name, v in fields.items():
                v[which] = fresh[name]
            obs = final_obs.copy()
            obs[which] = self.task.observation(np, fresh)
        self.fields = fields
        return obs, np.asarray(reward, np.float64), terminated, truncated, final_obs, info, diverged

    # -- the exact state -----------------------------------------------------------------

    def _field_shapes(self) -> dict[str, tuple[int, ...]]:
        shapes = {name: (self.physics.component(name).shape[1],) for name in self.task.fields
                  if name in STATE_COMPONENTS}
        shapes.update({name: view.shape[1:] for name, view in self._outputs.items()})
        return shapes

    def state_width(self) -> int:
        """The ``uint32`` words of one env's state."""
        fields = sum(2 * int(np.prod(shape)) for shape in self._field_shapes().values())
        return 2 * self.physics.nstate + fields + 3

    def get_state(self) -> np.ndarray:
        """``[B, W]`` uint32: each env's integration state, last fields, step, seed and reset count."""
        if self.fields is None:
            raise RuntimeError("get_state before reset: call reset(seeds) first")
        words = [np.ascontiguousarray(self.physics.state).view(np.uint32)]
        words += [np.ascontiguousarray(self.fields[n], np.float64).reshape(self.num_envs, -1).view(np.uint32)
                  for n in sorted(self.fields)]
        words += [self.steps.astype(np.uint32)[:, None], self.seeds[:, None], self.resets[:, None]]
        return np.concatenate(words, axis=1)

    def set_state(self, state) -> None:
        """Continue from ``get_state``'s ``state``: the next step is bit for bit the saved run's."""
        take = state_reader(state, (self.num_envs, self.state_width()))
        self.physics.state[:] = take(2 * self.physics.nstate).view(np.float64)
        shapes = self._field_shapes()
        self.fields = {n: take(2 * int(np.prod(shapes[n]))).view(np.float64).reshape((-1,) + shapes[n])
                       for n in sorted(shapes)}
        self.steps = take(1)[:, 0].astype(np.int64)
        self.seeds = take(1)[:, 0].copy()
        self.resets = take(1)[:, 0].copy()

    def close(self) -> None:
        self.physics.close()


class MujocoVectorEnv(TrainAndEvalEnvs):
    """The training envs and fresh evaluation envs of a ``MujocoEnv`` (the ``HostVectorEnv`` interface).

    Actions are clipped to the action box (the policy's samples are not
    squashed), as the host path clips them for Gymnasium's own env; the
    learner gets float32 observations and rewards, and ``truncated`` excludes
    ``terminated`` (a step that is both counts as terminated: no bootstrap).
    """

    def __init__(self, env: MujocoEnv, num_envs: int, nthread: int = 1):
        self.env = env
        self.num_envs = num_envs
        self._nthread = nthread
        self._train = env.envs(num_envs, nthread)
        self._eval: MujocoEnvs | None = None
        self._eval_alive = np.zeros((0,), bool)
        self._low = np.asarray(env.action_space.low, np.float32)
        self._high = np.asarray(env.action_space.high, np.float32)
        self.info_names = ("diverged",) + self._train.task.metric_names
        self._info: dict[str, np.ndarray] = {}

    def step_info(self) -> dict[str, np.ndarray]:
        """``{name: [num_envs]}`` of the last training step: whether MuJoCo reset the simulation
        (``diverged``), then Gymnasium's ``info`` numbers (``task.metric_names``)."""
        return self._info

    def _clip(self, actions) -> np.ndarray:
        return np.clip(np.asarray(actions, np.float32), self._low, self._high)

    def reset(self, seeds) -> np.ndarray:
        return self._train.reset(seeds).astype(np.float32)

    def step(self, actions) -> StepResult:
        obs, reward, terminated, truncated, final_obs, info, diverged = self._train.step(self._clip(actions))
        self._info = {"diverged": diverged.astype(np.float64),
                      **{name: np.asarray(info[name], np.float64) for name in self._train.task.metric_names}}
        return StepResult(obs=obs.astype(np.float32), reward=reward.astype(np.float32), terminated=terminated,
                          truncated=truncated & ~terminated, final_obs=final_obs.astype(np.float32))

    def eval_reset(self, seeds) -> np.ndarray:
        """Fresh envs, one per seed (each reset once from it); ``obs [len(seeds), obs_dim]``."""
        if self._eval is None or self._eval.num_envs != len(seeds):
            self.close_eval()
            self._eval = self.env.envs(len(seeds), self._nthread)
        self._eval_alive = np.ones((len(seeds),), bool)
        return self._eval.reset(seeds).astype(np.float32)

    def eval_step(self, actions):
        """Step the evaluation envs; ``(obs, reward, done)``, reward 0 for the envs whose episode had ended."""
        obs, reward, terminated, truncated, _, _, _ = self._eval.step(self._clip(actions), auto_reset=False)
        return (obs.astype(np.float32), *end_eval_step(self._eval_alive, reward, terminated, truncated))



def render_episode(env: MujocoEnv, act, seed: int, max_steps: int) -> list[np.ndarray]:
    """One episode of an evaluation env seeded with ``seed`` (``act(obs)``, clipped as in training), each
    state drawn by Gymnasium's own renderer of the task: its env made with ``render_mode="rgb_array"``,
    the state put in with ``mj_setState`` and ``mj_forward``. Needs an OpenGL context (``MUJOCO_GL=egl``
    headless)."""
    import os

    import gymnasium
    import mujoco

    from sottac_jax.envs.base import RenderError

    vec = env.vector_env(1, 1)
    try:
        obs = vec.eval_reset([seed])
        rows = [vec._eval.physics.state[0].copy()]
        for _ in range(max_steps):
            obs, _, done = vec.eval_step(np.asarray(act(np.asarray(obs[0], np.float32)))[None])
            rows.append(vec._eval.physics.state[0].copy())
            if done[0]:
                break
    finally:
        vec.close()
    options = {k: v for k, v in env.options}
    single = gymnasium.make(env.env_id, render_mode="rgb_array", max_episode_steps=env.max_episode_steps, **options)
    try:
        single.reset(seed=seed)
        model, data = single.unwrapped.model, single.unwrapped.data
        frames = []
        for row in rows:
            mujoco.mj_setState(model, data, row, mujoco.mjtState.mjSTATE_INTEGRATION)
            mujoco.mj_forward(model, data)
            frames.append(single.render())
    except Exception as err:  # noqa: BLE001 - whatever the GL layer raised, said plainly
        raise RenderError(f"{env.name} cannot be rendered here: MuJoCo's renderer failed ({type(err).__name__}: "
                          f"{str(err).splitlines()[0][:160] if str(err) else ''}); headless machines need "
                          f"MUJOCO_GL=egl (MUJOCO_GL is {os.environ.get('MUJOCO_GL', 'unset')})") from None
    finally:
        single.close()
    return frames


__all__ = ["MujocoEnv", "MujocoEnvs", "MujocoVectorEnv", "check_task_id", "registered_limit", "render_episode"]
