"""TD(0) targets, value estimates and the critic loss on hand-built transitions."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sottac_jax.core import critics
from sottac_jax.core.critics import ValueCritic

GAMMA = 0.9

pytestmark = pytest.mark.usefixtures("x64")


def _linear_critic():
    """``V(s) = wᵀs + b`` with ``w = (1, −2)``, ``b = 0.5``."""
    critic = ValueCritic(obs_dim=2, hidden=())
    params = critic.init(jax.random.key(0))
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), params)
    leaves = params["params"]
    (name,) = leaves.keys()
    params = {"params": {name: {"kernel": jnp.asarray([[1.0], [-2.0]]), "bias": jnp.asarray([0.5])}}}
    return critic, params


def _value(obs):
    obs = np.asarray(obs)
    return obs @ np.array([1.0, -2.0]) + 0.5


# A hand-built batch of 4 transitions:
#   0: ordinary step
#   1: terminated (no bootstrap)
#   2: truncated: the episode's final observation is stored as s_{t+1}
#      (not the reset observation), and the target bootstraps from it
#   3: ordinary step
OBS_T = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [0.5, -0.5]])
OBS_TP1 = np.array([[1.0, 0.0], [3.0, -3.0], [4.0, 1.0], [0.0, 0.0]])
RESET_OBS = np.array([-7.0, 7.0])  # what an autoreset would have put in place of OBS_TP1[2]
R_T = np.array([1.0, 2.0, -1.0, 0.5])
TERMINATED = np.array([False, True, False, False])


def test_td_targets_by_hand(variant):
    v_tp1 = jnp.asarray([10.0, 20.0, 30.0, 40.0])
    out = variant(critics.td_targets, static_argnames="gamma")(
        jnp.asarray(R_T), jnp.asarray(TERMINATED), v_tp1, gamma=GAMMA
    )
    np.testing.assert_allclose(np.asarray(out), [1.0 + 9.0, 2.0, -1.0 + 27.0, 0.5 + 36.0], rtol=1e-12)
    # Float terminated flags behave the same.
    out_f = critics.td_targets(jnp.asarray(R_T), jnp.asarray(TERMINATED, jnp.float64), v_tp1, GAMMA)
    np.testing.assert_allclose(np.asarray(out_f), np.asarray(out), rtol=1e-12)


def test_td_targets_shape_checks():
    with pytest.raises(AssertionError):
        critics.td_targets(jnp.zeros(3), jnp.zeros(4, bool), jnp.zeros(3), GAMMA)
    with pytest.raises(AssertionError):
        critics.td_targets(jnp.zeros((3, 1)), jnp.zeros((3, 1), bool), jnp.zeros((3, 1)), GAMMA)


def test_linear_critic_is_affine():
    critic, params = _linear_critic()
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(5, 2)))
    np.testing.assert_allclose(np.asarray(critic.apply(params, obs)), _value(obs), rtol=1e-12)
    chex.assert_shape(critic.apply(params, obs[0]), ())


def test_estimates_bootstrap_on_truncation_not_termination(variant):
    critic, params = _linear_critic()

    @variant
    def run(params, obs_t, r_t, terminated_t, obs_tp1):
        return critics.estimates(critic, params, obs_t, r_t, terminated_t, obs_tp1, GAMMA)

    est = run(params, jnp.asarray(OBS_T), jnp.asarray(R_T), jnp.asarray(TERMINATED), jnp.asarray(OBS_TP1))
    v_t = _value(OBS_T)
    v_tp1 = _value(OBS_TP1)
    expected_q = np.array(
        [
            R_T[0] + GAMMA * v_tp1[0],
            R_T[1],  # terminated: no bootstrap, whatever V(s_{t+1}) is
            R_T[2] + GAMMA * v_tp1[2],  # truncated: bootstraps from the final observation
            R_T[3] + GAMMA * v_tp1[3],
        ]
    )
    np.testing.assert_allclose(np.asarray(est.v_t), v_t, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(est.q_t), expected_q, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(est.advantages), expected_q - v_t, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(est.advantages), np.asarray(est.q_t - est.v_t), rtol=1e-12)
    # The truncated target depends on the stored final observation, not on a reset one.
    assert abs(expected_q[2] - (R_T[2] + GAMMA * _value(RESET_OBS))) > 1.0
    # Hand values: V = [0.5, -0.5, 2.5, 2.0], V' = [1.5, 9.5, 2.5, 0.5].
    np.testing.assert_allclose(expected_q, [2.35, 2.0, 1.25, 0.95], rtol=1e-12)
    np.testing.assert_allclose(expected_q - v_t, [1.85, 2.5, -1.25, -1.05], rtol=1e-12)


def test_estimates_stop_gradients():
    critic, params = _linear_critic()

    def total(params):
        est = critics.estimates(
            critic, params, jnp.asarray(OBS_T), jnp.asarray(R_T), jnp.asarray(TERMINATED), jnp.asarray(OBS_TP1), GAMMA
        )
        return jnp.sum(est.v_t) + jnp.sum(est.q_t) + jnp.sum(est.advantages)

    grads = jax.grad(total)(params)
    for leaf in jax.tree.leaves(grads):
        np.testing.assert_array_equal(np.asarray(leaf), 0.0)


def test_critic_loss_value_and_semi_gradient():
    critic, params = _linear_critic()
    args = (jnp.asarray(OBS_T), jnp.asarray(R_T), jnp.asarray(TERMINATED), jnp.asarray(OBS_TP1), GAMMA)
    v_t = _value(OBS_T)
    target = np.array([2.35, 2.0, 1.25, 0.95])
    loss = critics.critic_loss(critic, params, *args)
    np.testing.assert_allclose(float(loss), 0.5 * np.mean((v_t - target) ** 2), rtol=1e-12)
    # Semi-gradient: ∇ = mean (V(s_t) − target) ∇V(s_t), the target held fixed.
    grads = jax.grad(critics.critic_loss, argnums=1)(critic, params, *args)
    (name,) = grads["params"].keys()
    err = v_t - target
    np.testing.assert_allclose(np.asarray(grads["params"][name]["kernel"])[:, 0], OBS_T.T @ err / 4, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(grads["params"][name]["bias"]), [np.mean(err)], rtol=1e-12)


def test_mlp_critic_shapes():
    critic = ValueCritic(obs_dim=3, hidden=(8, 8))
    params = critic.init(jax.random.key(1))
    chex.assert_shape(critic.apply(params, jnp.zeros((4, 5, 3))), (4, 5))
    chex.assert_shape(critic.apply(params, jnp.zeros(3)), ())
