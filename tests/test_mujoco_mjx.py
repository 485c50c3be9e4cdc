"""Gymnasium's MuJoCo v5 tasks on MJX (``sottac_jax.envs.mujoco.mjx_env``) against the native float64 path.

MJX is float32 and its constraint solver is not the C engine's, so MJX and
the native env (``MujocoEnv.make(id).envs(1)``, Gymnasium's env bit for bit)
agree to a float32 tolerance for the first steps from the same state (the
native env's reset state, put into MJX's data). Measured, the max abs
difference of the observation after 1, 5 and 20 steps of the same random
actions (30% of the box): InvertedPendulum 2e-8, 8e-8 (terminated at step
14); InvertedDoublePendulum 2e-7, 6e-7 (terminated at 13); Reacher 2e-8,
8e-8, 4e-7; Pusher 2e-7, 1e-7, 1e-7; Swimmer 1e-7, 7e-7, 2e-7; Hopper 2e-7,
2e-7, 3e-6; HalfCheetah 1e-7, 5e-6, 6e-6; Walker2d 9e-6, 8e-6, 7e-5 (the
contact solver's differences, a few 1e-5 at most relative to ``1 + |obs|``,
not growing); rewards closer still. Ant agrees (2e-6) until its first
ground contact and not after: MJX's contact frame is turned about the normal
against the C engine's, and with Ant's pyramidal friction cone the friction
forces differ at once (|Δqvel| 0.2 at the contact, |Δobs| 0.3 two steps on).
``ATOL`` (InvertedPendulum), ``RTOL`` and ``RTOL_LONG`` leave a margin of
about 10x over what was measured.

One compiled program (InvertedPendulum: a ``lax.scan`` of ``jit(vmap(step))``,
about 35 s of compiling on a busy CPU) serves the default suite: step for
step against the native env, automatic resets, truncation at a short time
limit, a step both terminated and at the limit counted as terminated, the
true final observation, a bad state reset as ``mj_step`` resets it. The slow
suite compares every task MJX loads, up to 20 steps each (about 7 minutes of
compiling in all).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")
pytest.importorskip("gymnasium")

from sottac_jax.envs.mujoco import TASKS  # noqa: E402
from sottac_jax.envs.mujoco.env import MujocoEnv  # noqa: E402
from sottac_jax.envs.mujoco.mjx_env import UNSUPPORTED, MjxEnv, MjxState, loadable_ids, unsupported_ids  # noqa: E402

pytestmark = [pytest.mark.run, pytest.mark.xdist_group("mujoco_mjx")]  # one worker compiles the shared rollout

ATOL = 1e-5  # |MJX − native| of InvertedPendulum's observations and rewards, 5 steps from the same state
RTOL = 2e-4  # |MJX − native| / (1 + |native|) of any task's, up to 5 steps from the same state
RTOL_LONG = 5e-4  # the same up to 20 steps
# MJX's contact frame is not the C engine's (its tangents are turned about the normal), so with the
# pyramidal friction cone the two part at Ant's first ground contact: its comparison stops there.
UNTIL_CONTACT = ("Ant-v5",)

TASK = "InvertedPendulum-v5"
LIMIT = 5  # the short time limit of the rollout test
HORIZON = 12  # two truncations of env 0 (after steps 5 and 10) and two steps into its third episode
N_ENVS = 4
ACTION_SCALE = 0.05  # env 0's actions, a fraction of the box: its pole stays up through the rollout


def _native_start(env_id: str, seed: int, limit: int | None = None):
    """The native env of ``env_id`` reset from ``seed`` and its state ``(envs, obs, qpos, qvel)``."""
    envs = MujocoEnv.make(env_id, max_episode_steps=limit).envs(1)
    obs = envs.reset([seed])[0]
    return envs, obs, envs.physics.component("qpos")[0].copy(), envs.physics.component("qvel")[0].copy()


def _rollout_fn(env: MjxEnv):
    """``(key, qpos [N, nq], qvel [N, nv], steps [N], actions [T, N, nu])`` -> each step's ``EnvStep``
    fields but the state (``[T, N, ...]``), each step's steps in the episode, the last state and
    the step keys: one jitted program, ``jit(vmap(step))`` in a ``lax.scan``.

    The first state is ``qpos``, ``qvel`` not forwarded (the first step's ``mjx.forward`` does that;
    InvertedPendulum observes ``qpos`` and ``qvel`` alone): the program holds no physics but the
    step's, its reset's included, which keeps its compile to about half a minute."""

    def rollout(key, qpos, qvel, steps, actions):
        data = jax.vmap(lambda q, v: env.reset_data(q, v, forward=False))(qpos, qvel)
        keys = jax.random.split(key, actions.shape[:2])

        def step(state, xs):
            keys_t, actions_t = xs
            out = jax.vmap(env.step)(keys_t, state, actions_t)
            return out.state, (out._replace(state=None), out.state.steps)

        last, (outs, ep_steps) = jax.lax.scan(step, MjxState(data=data, steps=steps), (keys, actions))
        return outs, ep_steps, last, keys

    return jax.jit(rollout)


def _reset_obs(env: MjxEnv, key):
    """What ``env.reset(key)`` observes, without its physics: InvertedPendulum's ``qpos, qvel`` are the
    task's ``reset_state`` of ``U[0, 1)`` draws from ``split(key)`` (``mjx.forward`` leaves them)."""
    specs = env.task.reset_draws()
    assert all(kind == "uniform" for kind, _ in specs.values())
    draws = {name: jax.random.uniform(k, shape) for k, (name, (_, shape)) in
             zip(jax.random.split(key, len(specs)), specs.items())}
    return jnp.concatenate(env.task.reset_state(jnp, draws), axis=-1)


@pytest.fixture(scope="module")
def pendulum():
    """The InvertedPendulum rollout: env 0 from the native env's reset state (its actions small but
    for a push and a push back beyond the box), env 1 from a state whose pole falls in its first
    step, env 2 from the same state one step before its time limit, env 3 from a bad (NaN) state;
    with the native env's first episode of env 0's actions and ``reset(key)``'s observation of
    every step key."""
    env = MjxEnv.make(TASK, max_episode_steps=LIMIT)
    native, native_obs0, qpos0, qvel0 = _native_start(TASK, seed=7, limit=LIMIT)
    rng = np.random.default_rng(0)
    dim = env.action_space.action_dim
    low, high = np.asarray(env.action_space.low, np.float32), np.asarray(env.action_space.high, np.float32)
    actions = rng.uniform(-1, 1, (HORIZON, N_ENVS, dim)).astype(np.float32) * high
    actions[:, 0] *= ACTION_SCALE
    actions[:, 2] = actions[:, 1]
    actions[1, 0], actions[2, 0] = 1.5 * high, 1.5 * low  # beyond the box: clipped as the native vector env clips
    falling_qpos, falling_qvel = np.array([0.0, 0.19]), np.array([0.0, 3.0])
    qpos = np.stack([qpos0, falling_qpos, falling_qpos, np.zeros(2)]).astype(np.float32)
    qvel = np.stack([qvel0, falling_qvel, falling_qvel, np.array([np.nan, 0.0])]).astype(np.float32)
    steps = np.array([0, 0, LIMIT - 1, 0], np.int32)
    outs, ep_steps, last, keys = _rollout_fn(env)(jax.random.PRNGKey(0), qpos, qvel, steps, actions)
    reset_obs = np.asarray(jax.jit(jax.vmap(jax.vmap(lambda k: _reset_obs(env, k))))(keys))
    native_run = []
    for t in range(LIMIT):  # the native env's first episode (its resets draw from numpy, not comparable)
        _, reward, terminated, truncated, final_obs, _, _ = native.step(np.clip(actions[t, :1], low, high))
        native_run.append((final_obs[0], reward[0], terminated[0], truncated[0]))
    native.close()
    return env, native_obs0, jax.tree.map(np.asarray, outs), np.asarray(ep_steps), last, reset_obs, native_run


def test_make_matches_native_description():
    env = MjxEnv.make("Hopper-v5", name="hopper-mjx", ctrl_cost_weight=0.01)
    native = MujocoEnv.make("Hopper-v5", ctrl_cost_weight=0.01)
    assert env.name == "hopper-mjx"
    assert (env.obs_dim, env.action_space, env.max_episode_steps) == (native.obs_dim, native.action_space, 1000)
    assert env.task == native.task and env.bulk_reset is False
    with pytest.raises(ValueError, match="no option"):
        MjxEnv.make("Hopper-v5", no_such_option=1.0)
    with pytest.raises(ValueError, match="max_episode_steps"):
        MjxEnv.make("Hopper-v5", max_episode_steps=0)


def test_unsupported_tasks_raise_naming_the_loadable():
    """``UNSUPPORTED`` (the registry's constant) is what trying ``mjx.put_model`` finds: the two tasks on
    the PGS solver. Should an MJX release load them, this says so: then wire them for MJX too."""
    assert unsupported_ids() == UNSUPPORTED == ("Humanoid-v5", "HumanoidStandup-v5")
    loadable = loadable_ids()
    assert set(loadable) == set(TASKS) - set(UNSUPPORTED)
    for env_id in UNSUPPORTED:
        with pytest.raises(ValueError, match=f"MJX cannot load {env_id}") as err:
            MjxEnv.make(env_id)
        assert all(e in str(err.value) for e in loadable)


@pytest.mark.slow  # compiles MJX (~40 s): the default suite keeps make and the refusals
def test_reset_and_step_states_have_one_type(pendulum):
    """The scan carry keeps its type: ``reset`` and ``step`` give the same tree, shapes and dtypes."""
    env, *_, last, _, _ = pendulum
    state, obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    stepped = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), last)  # one env of N
    assert jax.tree.structure(stepped) == jax.tree.structure(state)
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: (a.shape, a.dtype) == (b.shape, b.dtype), stepped, state)))
    assert obs.shape == (env.obs_dim,) and obs.dtype == jnp.float32


@pytest.mark.slow  # compiles MJX (~40 s): the default suite keeps make and the refusals
def test_steps_as_the_native_env(pendulum):
    """Env 0 from the native env's reset state, step for step through its first episode (5 steps),
    actions beyond the box among them: observation, reward, termination, truncation."""
    env, native_obs0, outs, *_, native_run = pendulum
    for t, (final_obs, reward, terminated, truncated) in enumerate(native_run):
        np.testing.assert_allclose(outs.final_obs[t, 0], final_obs, rtol=0, atol=ATOL, err_msg=f"step {t + 1}")
        np.testing.assert_allclose(outs.reward[t, 0], reward, rtol=0, atol=ATOL, err_msg=f"step {t + 1}")
        assert not terminated and outs.terminated[t, 0] == terminated
        assert outs.truncated[t, 0] == truncated == (t == LIMIT - 1)
    assert abs(outs.final_obs[2, 0, 1]) > 0.05  # the pushes beyond the box moved the pole


@pytest.mark.slow  # compiles MJX (~40 s): the default suite keeps make and the refusals
def test_auto_reset_and_time_limit(pendulum):
    env, _, outs, ep_steps, _, reset_obs, _ = pendulum
    assert outs.obs.dtype == outs.final_obs.dtype == outs.reward.dtype == np.float32
    assert outs.terminated.dtype == outs.truncated.dtype == np.bool_
    # env 0: truncated at the limit (after steps 5 and 10), never terminated, then a fresh episode
    assert not outs.terminated[:, 0].any()
    np.testing.assert_array_equal(np.flatnonzero(outs.truncated[:, 0]), [LIMIT - 1, 2 * LIMIT - 1])
    np.testing.assert_array_equal(ep_steps[:, 0], [1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1, 2])
    # env 1: the pole falls at its first step: terminated, not truncated, reset
    assert outs.terminated[0, 1] and not outs.truncated[0, 1] and ep_steps[0, 1] == 0
    assert abs(outs.final_obs[0, 1, 1]) > 0.2 and outs.reward[0, 1] == 0.0
    # env 2: the same fall at the step that reaches the limit counts as terminated (no bootstrap)
    assert outs.terminated[0, 2] and not outs.truncated[0, 2] and ep_steps[0, 2] == 0
    np.testing.assert_array_equal(outs.final_obs[0, 2], outs.final_obs[0, 1])
    # env 3: MuJoCo resets a bad state before its next substep (mj_checkVel), and it goes on from there
    assert np.all(np.isfinite(outs.final_obs[:, 3])) and np.all(np.abs(outs.final_obs[0, 3]) < 0.05)
    assert not outs.terminated[0, 3] and outs.reward[0, 3] == 1.0
    # obs is reset(step key)'s where the episode ended (final_obs the step's own), the step's elsewhere
    done = outs.terminated | outs.truncated
    np.testing.assert_allclose(outs.obs[done], reset_obs[done], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(outs.obs[~done], outs.final_obs[~done])
    assert np.all(np.abs(outs.obs[done] - outs.final_obs[done]).max(axis=-1) > 1e-3)
    # a reset is qpos0 + U(±0.01), qvel0 + U(±0.01), a new draw per key
    fresh = reset_obs.reshape(-1, env.obs_dim)
    assert np.all(np.abs(fresh) <= 0.01) and len(np.unique(fresh[:, 0])) == len(fresh)
    # the episodes after a reset go on: every observation is finite, every reward 0 or 1
    assert np.all(np.isfinite(outs.obs)) and set(np.unique(outs.reward)) <= {0.0, 1.0}


def _compare(env_id: str, steps: int, seed: int = 3, action_scale: float = 0.3):
    """``[(step, max |Δobs| / (1 + |obs|), |Δreward| / (1 + |reward|))]`` of MJX against the native env
    from the native env's reset state, ``steps`` steps of the same random actions (until the native
    episode ends; for ``UNTIL_CONTACT``'s tasks until the native env's first contact force)."""
    env = MjxEnv.make(env_id)
    native, native_obs0, qpos, qvel = _native_start(env_id, seed)
    data = jax.jit(env.reset_data)(qpos.astype(np.float32), qvel.astype(np.float32))
    np.testing.assert_allclose(np.asarray(env.observe(data)), native_obs0, rtol=0, atol=ATOL)
    state = MjxState(data=data, steps=jnp.zeros((), jnp.int32))
    transition = jax.jit(env.transition)
    rng = np.random.default_rng(seed)
    low, high = np.asarray(env.action_space.low, np.float32), np.asarray(env.action_space.high, np.float32)
    diffs = []
    for t in range(1, steps + 1):
        action = (action_scale * rng.uniform(low, high)).astype(np.float32)
        _, reward, terminated, _, final_obs, _, _ = native.step(action[None])
        if env_id in UNTIL_CONTACT and np.any(native.fields["cfrc_ext"] != 0):
            break
        out = transition(jax.random.PRNGKey(0), state, jnp.asarray(action))
        state = out.state
        obs = np.max(np.abs(np.asarray(out.obs) - final_obs[0]) / (1 + np.abs(final_obs[0])))
        diffs.append((t, float(obs), float(abs(float(out.reward) - reward[0]) / (1 + abs(reward[0])))))
        assert bool(out.terminated) == bool(terminated[0]), f"{env_id} step {t}"
        if terminated[0]:
            break
    native.close()
    return diffs


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [e for e in TASKS if e not in UNSUPPORTED])
def test_every_loadable_task_steps_as_the_native_env(env_id):
    """Every task MJX loads, up to 20 steps from the native env's reset state: observation and reward
    within ``RTOL`` (relative to ``1 + |native|``) for 5 steps, ``RTOL_LONG`` for 20."""
    diffs = _compare(env_id, 20)
    assert len(diffs) >= 3, f"{env_id}: only {len(diffs)} steps compared"
    for t, obs, reward in diffs:
        tol = RTOL if t <= 5 else RTOL_LONG
        assert obs <= tol and reward <= tol, f"{env_id} step {t}: |Δobs| {obs:.2e}, |Δreward| {reward:.2e}"
