"""One compiled MJX rollout per brax env, shared by the tests that need brax's own trajectory.

``brax_run(name)`` resets brax's ``reacher`` or ``humanoid`` (mjx backend,
under the ``EpisodeWrapper`` this project uses) from ``N_ENVS`` keys and
steps it with random actions in one jitted program, keeping every state it
went through. ``test_tasks`` checks the task functions against its
observations and rewards, ``test_native_physics`` MuJoCo's C engine against
its pipeline states. Compiling MJX's humanoid step takes most of a minute on
a CPU: the result is kept for the process (``functools.cache``), and the
modules that use it share one xdist group (``XDIST_GROUP``), so that one
worker builds it once.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

XDIST_GROUP = "brax-rollouts"
# The project's episode lengths; env 0 starts its episode at step 0 (random actions make the humanoid fall
# within ~25 steps: termination is seen), envs 1 and 2 a few steps before the time limit (truncation is).
# At least 10 steps: native physics is compared with MJX over the first 10.
CASES = {"reacher": dict(horizon=10, episode_length=50), "humanoid": dict(horizon=40, episode_length=1000)}
STEPS_BEFORE_LIMIT = (None, 3, 1)
N_ENVS = len(STEPS_BEFORE_LIMIT)


def _rollout(env, horizon: int):
    """``keys [N, 2], actions [N, T, nu], steps [N] -> (states [N, T + 1, ...])``: reset, counted as
    ``steps`` into its episode, then ``T`` steps."""

    def one(key, actions, steps):
        first = env.reset(key)
        first.info["steps"] = steps.astype(first.info["steps"].dtype)

        def body(state, action):
            state = env.step(state, action)
            return state, state

        _, states = jax.lax.scan(body, first, actions)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, states)

    return jax.jit(jax.vmap(one))


@functools.cache
def brax_run(name: str) -> dict:
    """brax's env ``name`` reset from ``N_ENVS`` keys and stepped with random actions in ``[-1, 1]``:
    ``states`` (brax ``State`` fields ``[N, T + 1, ...]``, the reset first), ``actions [N, T, nu]``,
    ``steps [N, T]`` (each step's count in its episode), ``keys``, the adapter and the task."""
    from sottac_jax.envs import tasks
    from sottac_jax.envs.brax_env import BraxEnv

    case = CASES[name]
    adapter = BraxEnv.make(name, episode_length=case["episode_length"])
    keys = jax.random.split(jax.random.PRNGKey(7), N_ENVS)
    dim = adapter.action_space.action_dim
    actions = jax.random.uniform(jax.random.PRNGKey(8), (N_ENVS, case["horizon"], dim), minval=-1.0, maxval=1.0)
    length = case["episode_length"]
    steps0 = np.array([0 if s is None else length - s for s in STEPS_BEFORE_LIMIT])
    states = _rollout(adapter.env, case["horizon"])(keys, actions, jnp.asarray(steps0))
    _, task = tasks.load_model(name)
    steps = steps0[:, None] + np.arange(1, case["horizon"] + 1)  # [N, T]: of each step, in its episode
    return dict(name=name, adapter=adapter, task=task, keys=keys, actions=actions, states=states, steps=steps,
                **case)
