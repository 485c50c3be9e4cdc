"""TRPO's line search with the ``γ^t`` occupancy weights on, against a search written out in numpy.

The batch holds every (state, action) twice: once early in its episode
(``t = 0``, weight 1) with advantage ``A``, once late (``t = 40``, weight
``0.9^40 ≈ 0.015``) with advantage ``−10 A``. The occupancy-weighted
surrogate ``mean_i γ^{t_i} A_i (π/π_old − 1)`` is then ``0.85 ×`` the early
half's, and the unweighted one ``−9 ×`` it: a search that drops the weight
rejects every candidate the right one accepts. The KL it checks is the plain
mean over the batch's states (``trust_region``): at a large bound it rejects
the first candidates, and an occupancy-weighted KL would accept one earlier.
"""

from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from sottac_jax.actors import trust_region
from sottac_jax.actors.actor_rule import ActorBatch
from sottac_jax.actors.methods import actor_step
from sottac_jax.actors.step_transforms import StepOptions
from sottac_jax.core.policies import LinearSoftmax

POLICY = LinearSoftmax(obs_dim=3, num_actions=3)
GAMMA, LATE, FLIP = 0.9, 40, 10.0


def _problem(seed: int, obs_scale: float, n: int = 64):
    rng = np.random.default_rng(seed)
    params = {"theta": jnp.asarray(rng.normal(size=(4, 3)))}
    obs = obs_scale * rng.normal(size=(n, 3))
    probs = _softmax(params, obs)
    actions = np.array([rng.choice(3, p=p) for p in probs])
    adv = rng.normal(size=n)
    t = np.concatenate([np.zeros(n, int), np.full(n, LATE)])
    batch = ActorBatch(obs=jnp.asarray(np.concatenate([obs, obs])), actions=jnp.asarray(np.concatenate([actions] * 2)),
                       advantages=jnp.asarray(np.concatenate([adv, -FLIP * adv])),
                       q_values=jnp.asarray(rng.normal(size=2 * n) + 2.0), occupancy=jnp.asarray(GAMMA**t, jnp.float64))
    return params, batch


def _softmax(params, obs):
    x = np.concatenate([np.asarray(obs), np.ones((np.shape(obs)[0], 1))], axis=1)
    z = x @ np.asarray(params["theta"])
    z = z - z.max(axis=1, keepdims=True)
    return np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)


def _gain_and_kls(old, new, batch):
    """``(gain, kl, occupancy-weighted kl)`` of ``new`` against ``old`` on ``batch``, in numpy."""
    p, q = _softmax(old, batch.obs), _softmax(new, batch.obs)
    rows, a = np.arange(p.shape[0]), np.asarray(batch.actions)
    ratio = q[rows, a] / p[rows, a]
    w = np.asarray(batch.occupancy)
    per_state = np.sum(p * (np.log(p) - np.log(q)), axis=1)
    return np.mean(w * np.asarray(batch.advantages) * (ratio - 1.0)), np.mean(per_state), np.mean(w * per_state)


def _first_passing(candidates, delta, gain_of, kl_of):
    return next((k for k, c in enumerate(candidates) if gain_of(c) > 0 and kl_of(c) <= 1.5 * delta), None)


def _options(delta, line_search):
    return dict(damping=0.1, max_iters=30, cg_tol=1e-12, max_kl=delta, line_search=line_search)


@pytest.mark.parametrize("seed, obs_scale, delta, kl_decides", [(0, 1.0, 0.01, False), (2, 3.0, 0.5, True)],
                         ids=["full-step-passes", "kl-rejects-the-first"])
def test_the_line_search_weighs_the_surrogate_by_the_occupancy(seed, obs_scale, delta, kl_decides, x64):
    params, batch = _problem(seed, obs_scale)
    flat = lambda tree: np.asarray(jax.flatten_util.ravel_pytree(tree)[0])  # noqa: E731
    unravel = jax.flatten_util.ravel_pytree(params)[1]
    full, _ = jax.jit(lambda p, b: actor_step("trpo", POLICY.log_prob, p, b, **_options(delta, False)))(
        params, batch)  # β Δ, no search
    step = flat(full) - flat(params)
    candidates = [{"theta": unravel(jnp.asarray(flat(params) + 0.8**k * step))["theta"]}
                  for k in range(StepOptions().max_backtracks)]  # the search's default
    measured = [_gain_and_kls(params, c, batch) for c in candidates]
    unweighted = batch._replace(occupancy=jnp.ones_like(batch.occupancy))
    want = _first_passing(range(len(candidates)), delta, lambda k: measured[k][0], lambda k: measured[k][1])
    assert want is not None
    # The case tells the right search from the two wrong ones.
    assert all(_gain_and_kls(params, c, unweighted)[0] < 0 for c in candidates)  # no weight: nothing passes
    weighted_kl = _first_passing(range(len(candidates)), delta, lambda k: measured[k][0], lambda k: measured[k][2])
    assert (weighted_kl != want) == kl_decides and (want > 0) == kl_decides

    new, info = jax.jit(lambda p, b: actor_step("trpo", POLICY.log_prob, p, b, kl=POLICY.kl, **_options(delta, True)))(
        params, batch)
    # (The search's fractions 0.8^k are float32: 1e-7 relative.)
    np.testing.assert_allclose(flat(new), flat(candidates[want]), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(float(info["kl"]), measured[want][1], rtol=1e-6)
    search = jax.jit(lambda params, batch, step: trust_region.line_search(
        trust_region.surrogate_gain(POLICY.log_prob, params, batch.obs, batch.actions,
                                    batch.occupancy * batch.advantages),
        lambda p: trust_region.mean_kl(POLICY.kl, params, p, batch.obs), params, step, delta, 10))(
        params, batch, unravel(jnp.asarray(step)))
    np.testing.assert_allclose(float(search.fraction), 0.8**want, rtol=1e-6)
    np.testing.assert_allclose(float(search.gain), measured[want][0], rtol=1e-6)
