"""brax's own MJX rollout of ``reacher`` and ``humanoid``: recorded once, or compiled and run live.

``live_run(name)`` resets brax's env (mjx backend, under the ``EpisodeWrapper``
this project uses) from ``N_ENVS`` keys and steps it with random actions in
one jitted program, keeping every state it went through. ``test_tasks``
checks the task functions against its observations and rewards,
``test_native_physics`` MuJoCo's C engine against its pipeline states.

Compiling MJX's humanoid step takes most of a minute on a CPU, so the
default suite reads the arrays those tests use from a recording made by
this module (``brax_run(name)``: ``tests/data/brax_<name>.npz``, written by
``python tests/brax_rollouts.py``, float32 as MJX computes them). The
``slow`` suite runs the same tests on the live rollout too, and checks that
the recording is today's rollout (``test_tasks``): with brax, MuJoCo or
JAX upgraded, the recording is written again by that command.
"""

from __future__ import annotations

import functools
import sys
import types
from pathlib import Path

import numpy as np

XDIST_GROUP = "brax-rollouts"
# The project's episode lengths; env 0 starts its episode at step 0 (random actions make the humanoid fall
# within ~25 steps: termination is seen), envs 1 and 2 a few steps before the time limit (truncation is).
# At least 10 steps: native physics is compared with MJX over the first 10.
CASES = {"reacher": dict(horizon=10, episode_length=50), "humanoid": dict(horizon=40, episode_length=1000)}
STEPS_BEFORE_LIMIT = (None, 3, 1)
N_ENVS = len(STEPS_BEFORE_LIMIT)
SOURCES = ("recorded", "live")
DATA = Path(__file__).resolve().parent / "data"
# The pipeline-state fields the tests read: the tasks' and native physics' (``native_physics.FIELDS``).
PIPELINE_FIELDS = ("qpos", "qvel", "xpos", "xquat", "xipos", "ximat", "subtree_com", "cvel", "qfrc_actuator")


def recording(name: str) -> Path:
    return DATA / f"brax_{name}.npz"


def _rollout(env, horizon: int):
    """``keys [N, 2], actions [N, T, nu], steps [N] -> (states [N, T + 1, ...])``: reset, counted as
    ``steps`` into its episode, then ``T`` steps."""
    import jax
    import jax.numpy as jnp

    def one(key, actions, steps):
        first = env.reset(key)
        first.info["steps"] = steps.astype(first.info["steps"].dtype)

        def body(state, action):
            state = env.step(state, action)
            return state, state

        _, states = jax.lax.scan(body, first, actions)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, states)

    return jax.jit(jax.vmap(one))


def _inputs(name: str) -> dict:
    """The rollout's keys, actions and step counts, and the adapter and task (built, not compiled)."""
    import jax

    from sottac_jax.envs.mujoco.brax_tasks import model as brax_model
    from sottac_jax.envs.brax_env import BraxEnv

    case = CASES[name]
    adapter = BraxEnv.make(name, episode_length=case["episode_length"])
    keys = jax.random.split(jax.random.PRNGKey(7), N_ENVS)
    dim = adapter.action_space.action_dim
    actions = jax.random.uniform(jax.random.PRNGKey(8), (N_ENVS, case["horizon"], dim), minval=-1.0, maxval=1.0)
    length = case["episode_length"]
    steps0 = np.array([0 if s is None else length - s for s in STEPS_BEFORE_LIMIT])
    _, task = brax_model.load_model(name)
    steps = steps0[:, None] + np.arange(1, case["horizon"] + 1)  # [N, T]: of each step, in its episode
    return dict(name=name, adapter=adapter, task=task, keys=np.asarray(keys), actions=np.asarray(actions),
                steps0=steps0, steps=steps, **case)


def _arrays(states) -> dict[str, np.ndarray]:
    """What the tests read of brax's ``State [N, T + 1, ...]``, flat: ``obs``, ``reward``, ``done``,
    ``info/truncation``, ``metrics/<term>``, ``pipeline/<field>``."""
    out = {"obs": states.obs, "reward": states.reward, "done": states.done,
           "info/truncation": states.info["truncation"]}
    out.update({f"metrics/{k}": v for k, v in states.metrics.items()})
    out.update({f"pipeline/{k}": getattr(states.pipeline_state, k) for k in PIPELINE_FIELDS})
    return {k: np.asarray(v) for k, v in out.items()}


def _states(arrays: dict[str, np.ndarray]) -> types.SimpleNamespace:
    """The arrays of ``_arrays`` as a state the tests read like brax's (attributes, dicts)."""
    def part(prefix):
        return {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}

    return types.SimpleNamespace(obs=arrays["obs"], reward=arrays["reward"], done=arrays["done"],
                                 info=part("info/"), metrics=part("metrics/"),
                                 pipeline_state=types.SimpleNamespace(**part("pipeline/")))


@functools.cache
def live_run(name: str) -> dict:
    """brax's env ``name`` reset from ``N_ENVS`` keys and stepped with random actions in ``[-1, 1]``:
    ``states`` (the fields of ``_arrays`` ``[N, T + 1, ...]``, the reset first), ``actions [N, T, nu]``,
    ``steps [N, T]`` (each step's count in its episode), ``keys``, the adapter and the task."""
    import jax.numpy as jnp

    run = _inputs(name)
    states = _rollout(run["adapter"].env, run["horizon"])(jnp.asarray(run["keys"]), jnp.asarray(run["actions"]),
                                                          jnp.asarray(run["steps0"]))
    arrays = _arrays(states)
    return dict(run, source="live", arrays=arrays, states=_states(arrays))


@functools.cache
def recorded_run(name: str) -> dict:
    """``live_run(name)`` as recorded: the same inputs, the states read from ``recording(name)``."""
    run = _inputs(name)
    with np.load(recording(name)) as f:
        arrays = dict(f)
    for what in ("keys", "actions"):  # the recording is of these inputs
        np.testing.assert_array_equal(arrays.pop(f"input/{what}"), run[what], err_msg=f"{recording(name)}: {what}")
    return dict(run, source="recorded", arrays=arrays, states=_states(arrays))


def brax_run(name: str, source: str = "recorded") -> dict:
    return recorded_run(name) if source == "recorded" else live_run(name)


def fixture_params() -> list:
    """``(name, source)`` for every env: the recording in the default suite, the live rollout ``slow``."""
    import pytest

    return [pytest.param((name, source), id=f"{name}-{source}", marks=[pytest.mark.slow] if source == "live" else [])
            for name in CASES for source in SOURCES]


def record(name: str) -> Path:
    """Write ``live_run(name)``'s arrays (and its inputs, checked when read) to ``recording(name)``."""
    run = live_run(name)
    DATA.mkdir(exist_ok=True)
    path = recording(name)
    np.savez_compressed(path, **run["arrays"], **{"input/keys": run["keys"], "input/actions": run["actions"]})
    return path


if __name__ == "__main__":  # python tests/brax_rollouts.py [reacher humanoid]
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    for env_name in sys.argv[1:] or list(CASES):
        print(record(env_name))
