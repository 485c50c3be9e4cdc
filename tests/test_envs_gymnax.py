"""The gymnax adapter against gymnax itself: ``step`` (our ``transition`` plus
``base.auto_reset``) reproduces gymnax's auto-resetting ``step`` exactly."""

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax import envs


def test_step_matches_gymnax_step_across_episode_ends():
    env = envs.make_env("cartpole")
    key = jax.random.PRNGKey(0)
    state, obs = env.reset(key)
    ref_obs, ref_state = env.env.reset(key, env.params)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(ref_obs))
    ends = 0
    step = jax.jit(env.step)
    ref_step = jax.jit(lambda k, s, a: env.env.step(k, s, a, env.params))
    for t in range(300):
        key, k_a, k_s = jax.random.split(key, 3)
        action = jax.random.bernoulli(k_a, 0.9).astype(jnp.int32)  # mostly one way: short episodes
        out = step(k_s, state, action)
        r_obs, ref_state, r_rew, r_term, r_trunc, info = ref_step(k_s, ref_state, action)
        np.testing.assert_array_equal(np.asarray(out.obs), np.asarray(r_obs))
        np.testing.assert_array_equal(np.asarray(out.final_obs), np.asarray(info["final_observation"]))
        assert float(out.reward) == float(r_rew)
        assert bool(out.terminated) == bool(r_term)
        assert bool(out.truncated) == bool(r_trunc) and not bool(r_trunc & r_term)
        ends += int(out.terminated | out.truncated)
        state = out.state
    assert ends >= 10


def test_reset_and_step_states_have_one_type():
    """A scan carry must keep one type: no weakly typed leaves from gymnax's Python scalars."""
    env = envs.make_env("cartpole")
    state, _ = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    stepped = jax.eval_shape(env.step, jax.random.PRNGKey(1), state, jnp.zeros((), jnp.int32)).state
    assert jax.tree.structure(state) == jax.tree.structure(stepped)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(stepped)):
        assert (a.shape, a.dtype, a.weak_type) == (b.shape, b.dtype, b.weak_type)


def test_transition_does_not_reset():
    env = envs.make_env("cartpole")
    state, _ = env.reset(jax.random.PRNGKey(0))
    for _ in range(200):
        out = env.transition(jax.random.PRNGKey(0), state, jnp.ones((), jnp.int32))
        if out.terminated:
            break
        state = out.state
    assert bool(out.terminated)
    np.testing.assert_array_equal(np.asarray(out.obs), np.asarray(out.final_obs))
    assert abs(float(out.obs[2])) > 0.2  # the pole has fallen: not a fresh state


def test_an_unknown_gymnax_id_names_close_matches_or_every_id():
    import gymnax
    import pytest

    with pytest.raises(ValueError, match=r"unknown gymnax environment 'CartPol-v1'; close matches: CartPole-v1"):
        envs.check_env("gymnax:CartPol-v1")
    # Nothing is close to Nope-v0: the 27-odd gymnax ids are listed, every one.
    with pytest.raises(ValueError, match=r"unknown gymnax environment 'Nope-v0'; gymnax ids: Acrobot-v1, ") as err:
        envs.check_env("gymnax:Nope-v0")
    assert all(name in str(err.value) for name in gymnax.registered_envs)
    with pytest.raises(ValueError, match=r"unknown gymnax id 'Nope-v0'; gymnax ids: Acrobot-v1, "):
        envs.GymnaxEnv.make("Nope-v0")
    with pytest.raises(ValueError, match=r"unknown gymnax id 'Acrobat-v1'; close matches: Acrobot-v1"):
        envs.GymnaxEnv.make("Acrobat-v1")
