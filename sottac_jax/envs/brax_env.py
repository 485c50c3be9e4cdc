"""brax environments on the MJX physics backend (reacher, humanoid, ...) as ``JaxEnv``.

brax's ``EpisodeWrapper`` counts steps and flags time-limit truncation in
``state.info["truncation"]``; ``state.done`` is then "terminated or
truncated". The automatic reset is done here rather than by brax's
``AutoResetWrapper``, which restarts every episode from the *first* reset
state of that env (one fixed initial state per env for the whole run) and
hides the final observation; here a finished env restarts from
``reset(key)`` with the step's own key, and ``final_obs`` keeps the true
last observation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import warnings
from typing import Any

import chex
import jax
import jax.numpy as jnp

from sottac_jax.envs.base import ActionSpace, EnvStep, RenderError, auto_reset, episode_states

# Known start-up noise of our dependencies, not ours to show on every run: MJX's
# optional Warp backend printing that it is not installed, and brax's notice
# that its own pipelines are unmaintained (we use its MJX backend).
_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")
warnings.filterwarnings(
    "ignore", message="Brax System, piplines and environments are not actively being maintained", category=UserWarning
)


def quiet_import(module: str):
    """``importlib.import_module(module)`` without the lines of ``_NOISE`` it prints (everything else is printed)."""
    import importlib

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        imported = importlib.import_module(module)
    for line in buf.getvalue().splitlines():
        if not line.startswith(_NOISE):
            print(line)
    return imported


def import_brax():
    """``brax.envs``, imported without the lines of ``_NOISE``."""
    return quiet_import("brax.envs")


def _brax_names() -> list[str]:
    brax_envs = import_brax()

    return sorted(brax_envs._envs)  # the registry get_environment reads (brax 0.14)


def _raw_key(key: chex.PRNGKey) -> chex.Array:
    """brax sizes its per-env scalars by ``rng.shape[:-1]``: it needs a raw ``uint32[2]`` key."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def _copy(tree):
    """A copy with fresh containers: brax envs update the ``state.info`` and
    ``state.metrics`` dicts in place (``EpisodeWrapper``'s inner scan happens to
    shield the caller today; this does not rely on it)."""
    return jax.tree.map(lambda x: x, tree)


@dataclasses.dataclass(frozen=True, eq=False)
class BraxEnv:
    """Adapter over ``EpisodeWrapper(brax.envs.get_environment(env_id, backend="mjx"))``.

    ``state`` is brax's ``State`` (pipeline state, obs, reward, done, metrics,
    info); ``reset`` and ``step`` return states of identical pytree structure
    and dtypes, so that ``step`` can be the body of a ``lax.scan``. Actions
    are clipped to brax's ``[-1, 1]``. An MJX reset is a forward pass of the
    physics, too heavy to draw ``T × N`` of in bulk: ``step`` resets per step.
    """

    bulk_reset = False

    env_id: str
    env: Any
    name: str
    obs_dim: int
    action_space: ActionSpace
    max_episode_steps: int

    @classmethod
    def make(cls, env_id: str, name: str | None = None, episode_length: int = 1000) -> "BraxEnv":
        brax_envs = import_brax()
        from brax.envs.wrappers import training

        names = _brax_names()
        if env_id not in names:
            raise ValueError(f"unknown brax environment {env_id!r}; brax environments: {', '.join(names)}")
        if not (isinstance(episode_length, int) and episode_length >= 1):
            raise ValueError(f"episode_length must be a positive integer, got {episode_length!r}")
        base_env = brax_envs.get_environment(env_id, backend="mjx")
        # brax's observation_size runs an eager reset (~40 s of op-by-op compiles on a CPU); tracing is enough.
        obs = jax.eval_shape(base_env.reset, jax.random.PRNGKey(0)).obs
        if not (hasattr(obs, "shape") and len(obs.shape) == 1):
            raise ValueError(f"brax:{env_id} has observations {obs}; only flat vectors are supported")
        dim = int(base_env.action_size)
        return cls(
            env_id=env_id,
            env=training.EpisodeWrapper(base_env, episode_length, action_repeat=1),
            name=name or f"brax:{env_id}",
            obs_dim=int(obs.shape[0]),
            action_space=ActionSpace(discrete=False, action_dim=dim, low=(-1.0,) * dim, high=(1.0,) * dim),
            max_episode_steps=episode_length,
        )

    def reset(self, key: chex.PRNGKey):
        """``key -> (state, obs [obs_dim])``."""
        state = self.env.reset(_raw_key(key))
        return state, state.obs.astype(jnp.float32)

    def transition(self, key: chex.PRNGKey, state, action) -> EnvStep:
        """One step, no reset (MJX dynamics are deterministic: ``key`` is unused)."""
        del key
        stepped = self.env.step(_copy(state), jnp.clip(action, -1.0, 1.0))
        done = stepped.done > 0
        truncated = stepped.info["truncation"] > 0
        obs = stepped.obs.astype(jnp.float32)
        return EnvStep(
            state=stepped,
            obs=obs,
            reward=jnp.asarray(stepped.reward, jnp.float32),
            terminated=done & ~truncated,
            truncated=truncated,
            final_obs=obs,
        )

    def step(self, key: chex.PRNGKey, state, action) -> EnvStep:
        """One step; a finished episode restarts from ``reset(key)``.

        The reset is computed on every step and selected where the episode
        ended (under ``vmap`` a ``lax.cond`` would run both branches anyway).
        """
        stepped = self.transition(key, state, action)
        # The reset runs after the step, not beside it: on jaxlib 0.10 batched LAPACK
        # calls (MJX's Cholesky) that run side by side can deadlock XLA:CPU's thread pool.
        key, stepped = jax.lax.optimization_barrier((key, stepped))
        return auto_reset(stepped, *self.reset(key))


def mujoco_frames(brax_sys, states, name: str) -> list:
    """Frames of ``states`` (brax pipeline states, or anything with their ``q`` and ``qd``) by MuJoCo's
    renderer (``brax.io.image``), which needs an OpenGL context (``MUJOCO_GL=egl`` headless)."""
    from brax.io import image

    try:
        return list(image.render_array(brax_sys, states, height=240, width=320))
    except Exception as err:  # noqa: BLE001 - whatever the GL layer raised, said plainly
        raise RenderError(f"{name} cannot be rendered here: MuJoCo's renderer found no OpenGL context "
                          f"({type(err).__name__}: {str(err).splitlines()[0][:160]}); headless machines need "
                          f"MUJOCO_GL=egl (MUJOCO_GL is {os.environ.get('MUJOCO_GL', 'unset')})") from None


def render_episode(env: BraxEnv, act, seed: int, max_steps: int) -> list:
    """The episode run in MJX, its states drawn by MuJoCo's renderer."""
    return mujoco_frames(env.env.sys, [s.pipeline_state for s in episode_states(env, act, seed, max_steps)], env.name)
