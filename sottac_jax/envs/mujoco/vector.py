"""The native MuJoCo tasks as a Gymnasium ``VectorEnv``, for code written against Gymnasium (CleanRL, ...).

``make_vec("Hopper-v5", num_envs=64)`` is ``num_envs`` of this project's
native envs (``MujocoEnvs``: Gymnasium's own tasks, to float64 round-off,
stepped in MuJoCo's C batch on ``num_threads`` threads) behind Gymnasium's
vector API: float64 observations and rewards, the actions as given (as
Gymnasium's env takes them, unclipped), ``TimeLimit``'s truncation, and
same-step autoreset (``metadata["autoreset_mode"]`` is
``AutoresetMode.SAME_STEP``): an env whose episode ended returns its next
episode's first observation, and ``info["final_obs"]`` (masked by
``info["_final_obs"]``) its true last one, as ``SyncVectorEnv`` with that
mode does. ``info`` holds Gymnasium's numbers per env (reward terms,
positions, velocities) and ``diverged`` (MuJoCo reset that simulation).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sottac_jax.envs.host_vector import usable_cores
from sottac_jax.envs.mujoco.env import MujocoEnv


class MujocoVectorGymEnv(VectorEnv):
    """``num_envs`` native envs of Gymnasium's ``env_id`` with keyword arguments ``options``."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env_id: str, num_envs: int, num_threads: int | None = None,
                 max_episode_steps: int | None = None, **options):
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.spec_env = MujocoEnv.make(env_id, max_episode_steps=max_episode_steps, **options)
        self.num_envs = num_envs
        self._envs = self.spec_env.envs(num_envs, num_threads or usable_cores())
        space = self.spec_env.action_space
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (self.spec_env.obs_dim,), np.float64)
        self.single_action_space = spaces.Box(np.asarray(space.low, np.float32), np.asarray(space.high, np.float32),
                                              dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset every env: ``seed`` an int (env ``i`` gets ``seed + i``, as Gymnasium's vector envs), one
        per env, or ``None`` (fresh entropy). ``options`` is not used (as Gymnasium's MuJoCo envs)."""
        if seed is None:
            seeds = [int(s) for s in self._rng.integers(0, 2**32, self.num_envs)]
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset needs one seed per env ({self.num_envs}) or one int, got {len(seeds)}")
        return self._envs.reset(seeds), {}

    def step(self, actions):
        obs, reward, terminated, truncated, final_obs, info, diverged = self._envs.step(np.asarray(actions))
        info = dict(info, diverged=diverged)
        done = terminated | truncated
        if done.any():
            final = np.empty(self.num_envs, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = final_obs[i]
            info.update(final_obs=final, _final_obs=done)
        return obs, reward, terminated, truncated, info

    def close_extras(self, **kwargs):
        self._envs.close()


def make_vec(env_id: str, num_envs: int, num_threads: int | None = None, **options) -> MujocoVectorGymEnv:
    """``num_envs`` native envs of ``env_id`` as a Gymnasium ``VectorEnv`` (see the module docstring)."""
    return MujocoVectorGymEnv(env_id, num_envs, num_threads, **options)


__all__ = ["MujocoVectorGymEnv", "make_vec"]
