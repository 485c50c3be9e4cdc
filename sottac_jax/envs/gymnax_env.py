"""gymnax environments (CartPole-v1 and any other gymnax id) as ``JaxEnv``."""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp

from sottac_jax.envs.base import ActionSpace, EnvStep, RenderError, auto_reset, episode_states, unknown_id_hint


@dataclasses.dataclass(frozen=True, eq=False)
class GymnaxEnv:
    """Adapter over ``gymnax.make(env_id)``.

    ``transition`` is gymnax's ``step_env`` (no reset) with gymnax 1.0's
    time-limit flag ``is_truncated``; ``step`` adds the reset as gymnax's own
    ``step`` does, through ``base.auto_reset``. Resets are cheap (a few
    uniform draws), so the trainer draws them in bulk.
    """

    bulk_reset = True


    env_id: str
    env: Any
    params: Any
    name: str
    obs_dim: int
    action_space: ActionSpace
    max_episode_steps: int

    @classmethod
    def make(cls, env_id: str, name: str | None = None) -> "GymnaxEnv":
        import gymnax
        from gymnax.environments import spaces

        if env_id not in gymnax.registered_envs:
            hint = unknown_id_hint(env_id, gymnax.registered_envs, "gymnax ids")
            raise ValueError(f"unknown gymnax id {env_id!r}{hint}")
        env, params = gymnax.make(env_id)
        obs_shape = env.observation_space(params).shape
        if len(obs_shape) != 1:
            raise ValueError(f"gymnax:{env_id} has observations of shape {obs_shape}; only flat vectors are supported")
        space = env.action_space(params)
        if isinstance(space, spaces.Discrete):
            action_space = ActionSpace(discrete=True, num_actions=int(space.n))
        elif isinstance(space, spaces.Box) and len(space.shape) == 1:
            dim = int(space.shape[0])
            low = tuple(float(x) for x in jnp.broadcast_to(space.low, (dim,)))
            high = tuple(float(x) for x in jnp.broadcast_to(space.high, (dim,)))
            action_space = ActionSpace(discrete=False, action_dim=dim, low=low, high=high)
        else:
            raise ValueError(f"gymnax:{env_id} has an unsupported action space {space}")
        return cls(
            env_id=env_id,
            env=env,
            params=params,
            name=name or f"gymnax:{env_id}",
            obs_dim=int(obs_shape[0]),
            action_space=action_space,
            max_episode_steps=int(params.max_steps_in_episode),
        )

    def reset(self, key: chex.PRNGKey):
        obs, state = self.env.reset(key, self.params)
        # gymnax builds some fields from Python scalars (weakly typed); a stepped
        # state's are strong, and a scan carry must keep one type.
        state = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), state)
        return state, obs.astype(jnp.float32)

    def transition(self, key: chex.PRNGKey, state, action) -> EnvStep:
        if not self.action_space.discrete:
            action = jnp.clip(action, jnp.asarray(self.action_space.low), jnp.asarray(self.action_space.high))
        obs, state, reward, terminated, _ = self.env.step_env(key, state, action, self.params)
        terminated = jnp.asarray(terminated, bool)
        obs = obs.astype(jnp.float32)
        return EnvStep(
            state=state,
            obs=obs,
            reward=jnp.asarray(reward, jnp.float32),
            terminated=terminated,
            truncated=jnp.asarray(self.env.is_truncated(state, self.params), bool) & ~terminated,
            final_obs=obs,
        )

    def step(self, key: chex.PRNGKey, state, action) -> EnvStep:
        k_step, k_reset = jax.random.split(key)
        return auto_reset(self.transition(k_step, state, action), *self.reset(k_reset))


def registered_ids() -> list[str]:
    """Every id gymnax registers."""
    import gymnax

    return list(gymnax.registered_envs)


def render_episode(env: GymnaxEnv, act, seed: int, max_steps: int):
    """CartPole-v1's episode run in gymnax, each state ``(x, ẋ, θ, θ̇)`` drawn by gymnasium's CartPole
    renderer (the same dynamics, so the picture is the state); other gymnax envs have no renderer here."""
    import numpy as np

    if env.env_id != "CartPole-v1":
        raise RenderError(f"{env.name} cannot be rendered: of gymnax's envs only CartPole-v1 has a renderer here")
    import gymnasium

    from sottac_jax.envs.gymnasium_env import quiet_sdl

    states = episode_states(env, act, seed, max_steps)
    with quiet_sdl():
        single = gymnasium.make("CartPole-v1", render_mode="rgb_array")
        try:
            single.reset(seed=0)
            frames = []
            for s in states:
                single.unwrapped.state = np.array([float(s.x), float(s.x_dot), float(s.theta), float(s.theta_dot)])
                frames.append(single.render())
        finally:
            single.close()
    return frames
