"""gymnasium environments (LunarLander-v3 and any other gymnasium id), stepped on the host.

A ``GymnasiumEnv`` is a picklable description of a gymnasium id (what the
trainer needs to build its policy and critic: ``obs_dim``, ``action_space``,
``max_episode_steps``) plus the constructors of the real environments. It is
not a ``JaxEnv``: the environments step in Python (Box2D for LunarLander),
batched by ``sottac_jax.training.collectors.HostCollector``, and only the update is jitted.

gymnasium 1.x facts this relies on (checked against 1.3.0):

- ``SyncVectorEnv``'s default ``AutoresetMode.NEXT_STEP`` answers the step
  after an episode end with a reset and reward 0: a fake transition. With
  ``AutoresetMode.SAME_STEP`` the env is reset inside the step that ended
  the episode; the returned observation is already the new episode's first
  one and the true last observation is ``info["final_obs"][i]`` (an object
  array, masked by ``info["_final_obs"]``).
- ``TimeLimit`` (added by ``gymnasium.make`` from the spec's
  ``max_episode_steps``) sets ``truncated``; a step can be both terminated
  and truncated, and then it counts as terminated (no bootstrap).
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import math
import os
from typing import Any

import numpy as np

from sottac_jax.envs.base import ActionSpace
from sottac_jax.envs.host_vector import EnvRecipe, HostVectorEnv, default_num_workers


def _gym():
    try:
        import gymnasium
    except ImportError as err:  # pragma: no cover - gymnasium is a dependency
        raise ImportError(f"gymnasium environments need gymnasium: pip install 'gymnasium[box2d]' ({err})") from err
    return gymnasium


def _unknown_id_hint(env_id: str) -> str:
    registry = _gym().envs.registration.registry
    if env_id in registry:
        hint = f"{env_id!r} is registered in gymnasium but could not be made"
    else:
        hint = f"{env_id!r} is not registered in gymnasium"
    close = [c for c in difflib.get_close_matches(env_id, list(registry), n=5, cutoff=0.6) if c != env_id]
    if close:
        hint += f"; close matches: {', '.join(close)}"
    return hint + " (gymnasium.pprint_registry() lists the ids; give one as gymnasium:<id>)"


@dataclasses.dataclass(frozen=True)
class GymnasiumEnv:
    """Description of ``gymnasium.make(env_id, **make_kwargs)``.

    ``action_start`` is the ``start`` of a ``Discrete`` space: the policy
    samples ``0 … num_actions − 1`` and the env receives ``action +
    action_start``. Box actions are clipped to the box before stepping (the
    Gaussian policy's samples are not squashed).
    """

    env_id: str
    name: str
    obs_dim: int
    action_space: ActionSpace
    max_episode_steps: int
    action_start: int = 0
    make_kwargs: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def make(cls, env_id: str, name: str | None = None, max_episode_steps: int | None = None,
             **make_kwargs) -> "GymnasiumEnv":
        """Describe ``env_id``; ``ValueError`` for an unknown id or unsupported spaces.

        ``max_episode_steps`` overrides the spec's time limit (required for an
        id whose spec has none: evaluation runs every episode to its end).
        """
        gym = _gym()
        from gymnasium import spaces

        if max_episode_steps is not None:
            make_kwargs["max_episode_steps"] = int(max_episode_steps)
        try:
            probe = gym.make(env_id, disable_env_checker=True, **make_kwargs)
        except gym.error.DependencyNotInstalled as err:
            raise ImportError(f"gymnasium:{env_id} needs an optional dependency: {err}") from err
        except gym.error.Error as err:
            raise ValueError(f"gymnasium id {env_id!r}: {err} ({_unknown_id_hint(env_id)})") from err
        try:
            obs_space, act_space = probe.observation_space, probe.action_space
            limit = probe.spec.max_episode_steps if probe.spec is not None else None
        finally:
            probe.close()
        if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
            raise ValueError(
                f"gymnasium:{env_id} has observation space {obs_space}; only flat Box observations are supported"
            )
        if isinstance(act_space, spaces.Discrete):
            action_space = ActionSpace(discrete=True, num_actions=int(act_space.n))
            start = int(act_space.start)
        elif isinstance(act_space, spaces.Box) and len(act_space.shape) == 1:
            low = tuple(float(x) for x in act_space.low)
            high = tuple(float(x) for x in act_space.high)
            if not all(math.isfinite(x) for x in low + high):
                raise ValueError(
                    f"gymnasium:{env_id} has an unbounded action box {act_space}; the Gaussian policy "
                    "scales its mean into [low, high] and needs finite bounds"
                )
            action_space = ActionSpace(discrete=False, action_dim=int(act_space.shape[0]), low=low, high=high)
            start = 0
        else:
            raise ValueError(
                f"gymnasium:{env_id} has action space {act_space}; only Discrete and 1-D Box are supported"
            )
        if limit is None:
            raise ValueError(
                f"gymnasium:{env_id} has no time limit in its spec; pass max_episode_steps=... to "
                "GymnasiumEnv.make (evaluation runs each episode to its end)"
            )
        return cls(
            env_id=env_id,
            name=name or f"gymnasium:{env_id}",
            obs_dim=int(obs_space.shape[0]),
            action_space=action_space,
            max_episode_steps=int(limit),
            action_start=start,
            make_kwargs=tuple(sorted(make_kwargs.items())),
        )

    def recipe(self):
        """This env as plain data (``sottac_jax.envs.host_vector.EnvRecipe``), for the host vector env."""
        space = self.action_space
        return EnvRecipe(
            env_id=self.env_id,
            make_kwargs=self.make_kwargs,
            obs_dim=self.obs_dim,
            discrete=space.discrete,
            action_dim=space.action_dim,
            action_start=self.action_start,
            low=space.low,
            high=space.high,
        )

    def make_single(self):
        """One ``gymnasium.Env`` (with its ``TimeLimit``); the spaces were checked by ``make``."""
        return self.recipe().make_single()

    def make_vector(self, num_envs: int):
        """``num_envs`` copies in a ``SyncVectorEnv`` that resets in the same step (``info["final_obs"]``)."""
        return self.recipe().make_vector(num_envs)

    def to_env_actions(self, actions: np.ndarray) -> np.ndarray:
        """Policy actions ``[n, ...]`` as the env takes them (offset or clipped)."""
        return self.recipe().to_env_actions(actions)

    # A Box2D world cannot be saved: a resumed run starts its training envs afresh.
    saves_state = False

    def vector_env(self, num_envs: int, num_workers: int | None = None):
        """``num_envs`` copies in a ``HostVectorEnv`` over ``num_workers`` processes (``None``: by the cores)."""
        workers = default_num_workers(num_envs) if num_workers is None else num_workers
        return HostVectorEnv(self, num_envs, workers)


def registered_ids() -> list[str]:
    """Every id gymnasium registers."""
    return list(_gym().envs.registration.registry)


@contextlib.contextmanager
def quiet_sdl():
    """pygame (gymnasium's renderer) starts SDL's audio and video drivers, and on a machine with
    neither SDL writes ALSA errors and "XDG_RUNTIME_DIR is invalid" to stderr each time. Frames
    drawn into an ``rgb_array`` need no device: SDL's dummy drivers, where ``SDL_AUDIODRIVER`` /
    ``SDL_VIDEODRIVER`` are not set, while the renderer runs."""
    added = [name for name in ("SDL_AUDIODRIVER", "SDL_VIDEODRIVER") if name not in os.environ]
    os.environ.update({name: "dummy" for name in added})
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


def render_episode(env: GymnasiumEnv, act, seed: int, max_steps: int) -> list[np.ndarray]:
    """One episode's frames: the env made with ``render_mode="rgb_array"``, reset from ``seed``,
    stepped with ``act(obs)`` (offset or clipped as in training) to its end or ``max_steps``."""
    gymnasium = _gym()
    recipe = env.recipe()
    with quiet_sdl():
        single = gymnasium.make(recipe.env_id, render_mode="rgb_array", **dict(recipe.make_kwargs))
        try:
            obs, _ = single.reset(seed=seed)
            frames = [single.render()]
            for _ in range(max_steps):
                action = recipe.to_env_actions(np.asarray(act(np.asarray(obs, np.float32)))[None])[0]
                obs, _, terminated, truncated, _ = single.step(action)
                frames.append(single.render())
                if terminated or truncated:
                    break
        finally:
            single.close()
    return frames
