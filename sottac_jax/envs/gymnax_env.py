"""gymnax environments (CartPole-v1 and any other gymnax id) as ``JaxEnv``."""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax.numpy as jnp

from sottac_jax.envs.base import ActionSpace, EnvStep


@dataclasses.dataclass(frozen=True, eq=False)
class GymnaxEnv:
    """Adapter over ``gymnax.make(env_id)``.

    gymnax 1.0's ``step`` returns ``(obs, state, reward, terminated,
    truncated, info)``, resets automatically, and puts the pre-reset
    observation in ``info["final_observation"]``.
    """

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
            raise ValueError(
                f"unknown gymnax id {env_id!r}; gymnax ids: {', '.join(sorted(gymnax.registered_envs))}"
            )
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
        return state, obs.astype(jnp.float32)

    def step(self, key: chex.PRNGKey, state, action) -> EnvStep:
        if not self.action_space.discrete:
            action = jnp.clip(action, jnp.asarray(self.action_space.low), jnp.asarray(self.action_space.high))
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, self.params)
        return EnvStep(
            state=state,
            obs=obs.astype(jnp.float32),
            reward=jnp.asarray(reward, jnp.float32),
            terminated=jnp.asarray(terminated, bool),
            truncated=jnp.asarray(truncated, bool) & ~jnp.asarray(terminated, bool),
            final_obs=info["final_observation"].astype(jnp.float32),
        )
