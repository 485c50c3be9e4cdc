"""PPO's epochs: every minibatch's ratio is against the policy fixed before the first epoch.

``ppo.ppo_step`` against its epochs written out here: the same permutations
(``jax.random.split(key, epochs)``, one ``permutation`` of the batch per
epoch), the clipped surrogate of ``π_θ / π_old`` with ``π_old`` the policy
the step started from, global-norm clipping and Adam by hand. A step size
large enough to push samples outside ``[1 − ε, 1 + ε]`` after the first
update makes a ratio taken against the updated policy (always 1, never
clipped) give other parameters.
"""

from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from sottac_jax.actors import ppo
from sottac_jax.actors.actor_rule import ActorBatch
from sottac_jax.core.policies import LinearSoftmax

POLICY = LinearSoftmax(obs_dim=3, num_actions=3)
N, CLIP, LR, ENTROPY = 32, 0.2, 0.1, 0.01
B1, B2, EPS = 0.9, 0.999, 1e-5


def _problem(seed=0):
    rng = np.random.default_rng(seed)
    params = {"theta": jnp.asarray(0.5 * rng.normal(size=(4, 3)))}
    batch = ActorBatch(obs=jnp.asarray(rng.normal(size=(N, 3))), actions=jnp.asarray(rng.integers(0, 3, size=N)),
                       advantages=jnp.asarray(rng.normal(size=N)), q_values=jnp.asarray(rng.normal(size=N)),
                       occupancy=jnp.asarray(0.9 ** rng.integers(0, 20, size=N), jnp.float64))
    return params, batch


def _log_probs(theta, obs, actions):
    x = jnp.concatenate([obs, jnp.ones((obs.shape[0], 1), obs.dtype)], axis=1)
    return jax.nn.log_softmax(x @ theta)[jnp.arange(obs.shape[0]), actions]


def _entropy(theta, obs):
    x = jnp.concatenate([obs, jnp.ones((obs.shape[0], 1), obs.dtype)], axis=1)
    logp = jax.nn.log_softmax(x @ theta)
    return -jnp.sum(jnp.exp(logp) * logp, axis=1)


def _reference(params, batch, key, epochs, minibatches, max_grad_norm):
    """The epochs by hand; also how many samples were clipped after the first update."""
    theta0 = params["theta"]
    logp_old = _log_probs(theta0, batch.obs, batch.actions)  # fixed for every epoch

    def objective(theta, idx):
        adv = batch.advantages[idx]
        adv = batch.occupancy[idx] * (adv - adv.mean()) / (adv.std() + 1e-8)
        ratio = jnp.exp(_log_probs(theta, batch.obs[idx], batch.actions[idx]) - logp_old[idx])
        clipped = jnp.clip(ratio, 1 - CLIP, 1 + CLIP)
        return jnp.mean(jnp.minimum(ratio * adv, clipped * adv)) + ENTROPY * jnp.mean(_entropy(theta, batch.obs[idx]))

    # (jitted: eager, jax.grad traces the objective anew on every minibatch)
    grad, log_probs = jax.jit(jax.grad(objective)), jax.jit(_log_probs)
    theta, m, v, count, clipped_later = theta0, jnp.zeros_like(theta0), jnp.zeros_like(theta0), 0, 0
    for epoch_key in jax.random.split(key, epochs):
        perm = np.asarray(jax.random.permutation(epoch_key, N)).reshape(minibatches, -1)
        for idx in perm:
            if count:
                ratio = np.exp(np.asarray(log_probs(theta, batch.obs[idx], batch.actions[idx]) - logp_old[idx]))
                clipped_later += int(np.sum(np.abs(ratio - 1) > CLIP))
            g = -grad(theta, idx)  # the loss is minus the objective
            g = g * jnp.minimum(1.0, max_grad_norm / jnp.linalg.norm(g))
            count += 1
            m, v = B1 * m + (1 - B1) * g, B2 * v + (1 - B2) * g**2
            m_hat, v_hat = m / (1 - B1**count), v / (1 - B2**count)
            theta = theta - LR * m_hat / (jnp.sqrt(v_hat) + EPS)
    return theta, clipped_later


@pytest.mark.parametrize("epochs, minibatches, max_grad_norm", [(3, 1, 1e9), (2, 4, 0.5)],
                         ids=["full-batch-epochs", "minibatches-clipped-norm"])
def test_every_epoch_takes_the_ratio_against_the_policy_before_the_step(epochs, minibatches, max_grad_norm, x64):
    params, batch = _problem()
    key = jax.random.PRNGKey(3)
    opt_state = ppo.actor_optimizer(max_grad_norm).init(params)
    step = jax.jit(lambda p, s, b, k: ppo.ppo_step(POLICY, p, s, b, k, LR, CLIP, ENTROPY, epochs=epochs,
                                                   minibatches=minibatches, max_grad_norm=max_grad_norm,
                                                   normalize_advantages=True))
    new, _, info = step(params, opt_state, batch, key)
    want, clipped_later = _reference(params, batch, key, epochs, minibatches, max_grad_norm)
    assert clipped_later > 0  # the ratio against θ_old matters here: later updates see clipped samples
    np.testing.assert_allclose(np.asarray(new["theta"]), np.asarray(want), rtol=1e-9, atol=1e-12)
    assert int(info["adam_steps"]) == epochs * minibatches
    # Every minibatch is N / minibatches samples, and the first update's ratios are all 1 (none clipped).
    np.testing.assert_allclose(float(info["clip_fraction"]), clipped_later / (epochs * N), rtol=1e-12)
    assert set(info) == set(ppo.DIAGNOSTICS)
