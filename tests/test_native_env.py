"""Native MuJoCo envs (``sottac_jax.envs.mujoco.brax_tasks.env``): the registry's choice of physics, the envs' own
contract (same-step resets, seeds per env, exact saved state, evaluation episodes), and the episodes of a
fixed policy against brax's MJX env, compared statistically.

The task and the physics are tested apart (``test_tasks.py``: the task against brax's on the same state;
``test_native_physics.py``: the physics against MJX's for 10 env steps); here the two composed. From
different start noise (native draws its own, MJX brax's) and after the trajectories part (float64 against
float32), the two backends' episodes of one deterministic policy must still be draws of one distribution:
Welch's t-test on the returns and on the lengths, at the 1 % level.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from sottac_jax import envs
from sottac_jax.envs.brax_env import BraxEnv
from sottac_jax.envs.mujoco.brax_tasks.env import NativeEnv

LENGTH = {"reacher": 50, "humanoid": 1000}


@pytest.fixture(scope="module")
def reacher():
    return NativeEnv.make("reacher", episode_length=50)


def test_the_registry_chooses_the_physics():
    assert envs.resolve_physics("reacher") == ("native" if jax.default_backend() == "cpu" else "mjx")
    assert envs.resolve_physics("humanoid", "mjx") == "mjx"
    assert envs.resolve_physics("cartpole") is None and envs.resolve_physics("brax:ant") == "mjx"
    native, mjx = envs.get_spec("reacher", "native"), envs.get_spec("reacher", "mjx")
    assert native.host and native.physics == "native" and not mjx.host and mjx.physics == "mjx"
    assert envs.get_spec("reacher").physics == "mjx"  # without a physics: the registered (MJX) spec
    env = envs.get_spec("brax:humanoid", "native").make()
    assert isinstance(env, NativeEnv) and env.max_episode_steps == 1000 and env.name == "brax:humanoid"
    with pytest.raises(ValueError, match="unknown physics 'warp'; valid: auto, native, mjx"):
        envs.check_physics("reacher", "warp")
    with pytest.raises(ValueError, match="applies to the MuJoCo environments.*cartpole has its own simulator"):
        envs.check_physics("cartpole", "mjx")
    with pytest.raises(ValueError, match="no port of brax:ant; ported: reacher, humanoid, brax:reacher"):
        envs.check_physics("brax:ant", "native")


@pytest.mark.parametrize("name", ["reacher", "humanoid"])
def test_spaces_are_the_mjx_envs(name):
    native, mjx = NativeEnv.make(name, episode_length=LENGTH[name]), BraxEnv.make(name, episode_length=LENGTH[name])
    assert (native.obs_dim, native.action_space, native.max_episode_steps) == (
        mjx.obs_dim, mjx.action_space, mjx.max_episode_steps)


def test_an_episode_ends_in_the_step_that_resets_it(reacher):
    vec = reacher.vector_env(3, 1)
    try:
        obs = vec.reset([1, 2, 3])
        for t in range(1, 51):
            out = vec.step(np.full((3, 2), 0.3))
            assert out.obs.dtype == np.float32 and out.reward.dtype == np.float32
            assert not out.terminated.any()
            if t < 50:
                assert not out.truncated.any() and np.array_equal(out.obs, out.final_obs)
        assert out.truncated.all()  # the 50-step limit
        assert not np.array_equal(out.obs, out.final_obs)  # a new episode's first observation
        # the new episode draws its own start: not the first episode's (target and arm differ)
        assert np.abs(out.obs - obs).max() > 1e-3
        np.testing.assert_array_equal(vec._train.steps, 0)
    finally:
        vec.close()


def test_an_env_depends_on_its_seed_alone(reacher):
    """Env 1 of three seeded (5, 6, 7) is, bit for bit, one env seeded 6, through an episode's reset."""
    three, one = reacher.vector_env(3, 2), reacher.vector_env(1, 1)
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 3, 2))
    try:
        a, b = three.reset([5, 6, 7]), one.reset([6])
        np.testing.assert_array_equal(a[1:2], b)
        assert not np.array_equal(a[0], a[1])
        for t in range(60):
            x, y = three.step(actions[t]), one.step(actions[t, 1:2])
            for field in ("obs", "reward", "terminated", "truncated", "final_obs"):
                np.testing.assert_array_equal(getattr(x, field)[1:2], getattr(y, field), err_msg=f"{field} step {t}")
    finally:
        three.close()
        one.close()


@pytest.mark.parametrize("name", ["reacher", "humanoid"])
def test_a_saved_state_continues_bit_for_bit(name):
    """Saved mid-episode and restored into fresh envs, through ends and resets of episodes."""
    env = NativeEnv.make(name, episode_length=LENGTH[name])
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (70, 4, env.action_space.action_dim))
    first, second = env.vector_env(4, 2), env.vector_env(4, 1)
    try:
        first.reset([11, 12, 13, 14])
        for t in range(30):
            first.step(actions[t])
        saved = first.get_state()
        assert saved.dtype == np.uint32 and saved.shape == (4, env.state_width())
        straight = [first.step(actions[t]) for t in range(30, 70)]
        second.set_state(saved)
        resumed = [second.step(actions[t]) for t in range(30, 70)]
        assert any(s.truncated.any() or s.terminated.any() for s in straight)  # episodes ended and restarted
        for t, (x, y) in enumerate(zip(straight, resumed)):
            for field in x._fields:
                np.testing.assert_array_equal(getattr(x, field), getattr(y, field), err_msg=f"{field} step {t}")
        with pytest.raises(ValueError, match="state must have shape"):
            second.set_state(saved[:, :-1])
    finally:
        first.close()
        second.close()


def test_evaluation_episodes(reacher):
    vec = reacher.vector_env(2, 1)
    try:
        obs = vec.eval_reset([3, 4, 3])
        np.testing.assert_array_equal(obs[0], obs[2])  # one seed, one start
        again = vec.eval_reset([3, 4, 3])
        np.testing.assert_array_equal(obs, again)
        for t in range(1, 53):
            obs, reward, done = vec.eval_step(np.zeros((3, 2)))
            assert done.all() == (t >= 50) and done.any() == (t >= 50)
            if t > 50:
                np.testing.assert_array_equal(reward, 0.0)  # an ended episode earns nothing
    finally:
        vec.close()


# -- the two physics, statistically -------------------------------------------------------------------


def _policy(obs_dim: int, action_dim: int, seed: int = 3):
    """A fixed deterministic policy ``tanh(obs W)``, for numpy and jax.numpy alike."""
    w = np.random.default_rng(seed).normal(0.0, 0.3, (obs_dim, action_dim)).astype(np.float32)
    return lambda xp, obs: xp.tanh(obs @ xp.asarray(w))


def _native_episodes(env, policy, n: int):
    vec = env.vector_env(n)
    try:
        obs = vec.eval_reset(list(range(n)))
        total, length = np.zeros(n), np.zeros(n, int)
        alive = np.ones(n, bool)
        while alive.any():
            length += alive
            obs, reward, done = vec.eval_step(policy(np, obs))
            total += reward
            alive = ~done
    finally:
        vec.close()
    return total, length


def _mjx_episodes(env: BraxEnv, policy, n: int):
    def one(key):
        state, obs = env.reset(key)

        def cond(loop):
            return loop[4]

        def body(loop):
            state, obs, total, length, alive = loop
            out = env.transition(key, state, policy(jnp, obs))
            return (out.state, out.obs, total + jnp.where(alive, out.reward, 0.0), length + alive,
                    alive & ~(out.terminated | out.truncated))

        return jax.lax.while_loop(cond, body, (state, obs, 0.0, 0, True))[2:4]

    total, length = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(0), n))
    return np.asarray(total), np.asarray(length)


def _same_distribution(name: str, n: int):
    native, mjx = NativeEnv.make(name, episode_length=LENGTH[name]), BraxEnv.make(name, episode_length=LENGTH[name])
    policy = _policy(native.obs_dim, native.action_space.action_dim)
    (r_nat, l_nat), (r_mjx, l_mjx) = _native_episodes(native, policy, n), _mjx_episodes(mjx, policy, n)
    p_return = stats.ttest_ind(r_nat, r_mjx, equal_var=False).pvalue
    assert p_return > 0.01, f"{name} returns: native {r_nat.mean():.3f} ± {r_nat.std(ddof=1):.3f}, MJX " \
                            f"{r_mjx.mean():.3f} ± {r_mjx.std(ddof=1):.3f} over {n} episodes each (p = {p_return:.2g})"
    if np.ptp(np.concatenate([l_nat, l_mjx])) > 0:
        p_length = stats.ttest_ind(l_nat, l_mjx, equal_var=False).pvalue
        assert p_length > 0.01, (f"{name} lengths: native {l_nat.mean():.1f}, MJX {l_mjx.mean():.1f} "
                                 f"(p = {p_length:.2g})")
    else:
        assert (l_nat == LENGTH[name]).all() and (l_mjx == LENGTH[name]).all()
    return r_nat, r_mjx, l_nat, l_mjx


@pytest.mark.slow
def test_reacher_episodes_are_mjxs():
    _same_distribution("reacher", 64)


@pytest.mark.slow
def test_humanoid_episodes_are_mjxs():
    _same_distribution("humanoid", 64)
