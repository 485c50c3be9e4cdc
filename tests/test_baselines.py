"""TRPO, PPO, the trust-region step, GAE and the softmax MLP policy against exact references.

- the trust-region scale puts ``½ sᵀFs`` exactly at δ (dense Fisher, float64);
- TRPO's accepted step never exceeds ``1.5 δ`` in exact KL and never lowers
  the surrogate (recomputed here independently, in numpy);
- the line search's choice, and its zero step when nothing passes;
- PPO's clipped surrogate and its gradient against hand-computed values, and
  one PPO step against Adam's first step written out;
- GAE against a plain-Python loop over episodes that terminate and that are
  truncated, and exactly TD(0) at λ = 0;
- the policies' exact KL against direct sums and integrals, and its Hessian
  at equal parameters against the Fisher;
- the configuration errors, and one short learning run per new method.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ravel

from sottac_jax import envs
from sottac_jax.actors import methods, ppo, trust_region
from sottac_jax.actors.actor_rule import ActorBatch
from sottac_jax.actors.methods import actor_step
from sottac_jax.core import critics
from sottac_jax.core.policies import GaussianMLP, LinearSoftmax, SoftmaxMLP
from sottac_jax.defaults import default_config
from sottac_jax.runs.grid import seed_lanes
from sottac_jax.training.drivers import JaxDriver
from sottac_jax.training.lanes import LaneMesh, config_lanes

N = 16
SOFTMAX = LinearSoftmax(obs_dim=3, num_actions=3)


def _problem(seed=0, scale=0.5):
    rng = np.random.default_rng(seed)
    params = {"theta": jnp.asarray(scale * rng.normal(size=(4, 3)))}
    batch = ActorBatch(
        obs=jnp.asarray(rng.normal(size=(N, 3))),
        actions=jnp.asarray(rng.integers(0, 3, size=N)),
        advantages=jnp.asarray(rng.normal(size=N)),
        q_values=jnp.asarray(rng.normal(size=N) + 2.0),
        occupancy=jnp.ones(N),
    )
    return params, batch


def _solve(method):
    """The options of ``method``'s solve, to 1e-12 (none for a method without a curvature)."""
    if "damping" not in methods.get(method).fields:
        return {}
    return dict(damping=0.1 if method in ("npg", "trpo") else -1.0, max_iters=30, cg_tol=1e-12)


def _region(method="trpo", max_kl=0.01, line_search=False):
    """The options of ``method``'s trust-region step."""
    return dict(_solve(method), max_kl=max_kl, line_search=line_search)


def _np_softmax(params, obs):
    x = np.concatenate([np.asarray(obs), np.ones((obs.shape[0], 1))], axis=1)
    z = x @ np.asarray(params["theta"])
    z = z - z.max(axis=1, keepdims=True)
    return np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)


def _on_policy_problem(seed, n=256):
    """Like ``_problem``, but ``n`` samples whose actions are drawn from the policy, as in a rollout."""
    rng = np.random.default_rng(seed)
    params = {"theta": jnp.asarray(1.5 * rng.normal(size=(4, 3)))}
    obs = rng.normal(size=(n, 3))
    probs = _np_softmax(params, obs)
    actions = np.array([rng.choice(3, p=p) for p in probs])
    batch = ActorBatch(obs=jnp.asarray(obs), actions=jnp.asarray(actions), advantages=jnp.asarray(rng.normal(size=n)),
                       q_values=jnp.asarray(rng.normal(size=n) + 2.0), occupancy=jnp.ones(n))
    return params, batch


def _np_kl_and_gain(old, new, batch):
    p, q = _np_softmax(old, batch.obs), _np_softmax(new, batch.obs)
    kl = np.mean(np.sum(p * (np.log(p) - np.log(q)), axis=1))
    a = np.asarray(batch.actions)
    rows = np.arange(a.shape[0])
    ratio = q[rows, a] / p[rows, a]
    return kl, np.mean(np.asarray(batch.advantages) * (ratio - 1.0))


# --- the trust-region step ----------------------------------------------------


@pytest.mark.parametrize("method", ["trpo", "npg", "acgn2", "vanilla"])
def test_trust_region_scale_puts_the_quadratic_model_at_the_bound(method, x64):
    """½ sᵀ F s = δ exactly, F the dense empirical Fisher of the batch, for any method's direction;
    and the direction is the fixed-step rule's, only rescaled."""
    params, batch = _problem(1)
    delta = 0.02
    new, info = jax.jit(lambda p, b: actor_step(method, SOFTMAX.log_prob, p, b, **_region(method, delta)))(params,
                                                                                                          batch)
    step = ravel(new) - ravel(params)
    unravel = jax.flatten_util.ravel_pytree(params)[1]
    jac = jax.jacobian(lambda x: jax.vmap(SOFTMAX.log_prob, in_axes=(None, 0, 0))(unravel(x), batch.obs,
                                                                                    batch.actions))(ravel(params))
    fisher = np.asarray(jac.T @ jac) / N
    np.testing.assert_allclose(0.5 * step @ fisher @ step, delta, rtol=1e-10)
    fixed = "npg" if method == "trpo" else method
    new_fixed, _ = jax.jit(lambda p, b: actor_step(fixed, SOFTMAX.log_prob, p, b, step_size=1.0, **_solve(method)))(
        params, batch)
    direction = ravel(new_fixed) - ravel(params)
    np.testing.assert_allclose(step, float(info["step_scale"]) * direction, rtol=1e-9, atol=1e-14)


@functools.lru_cache(maxsize=None)
def _trpo_step(delta):
    options = _region("trpo", delta, line_search=True)
    return jax.jit(lambda p, b: actor_step("trpo", SOFTMAX.log_prob, p, b, kl=SOFTMAX.kl, **options))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("delta", [1e-3, 1e-2, 0.3, 3.0])
def test_trpo_step_keeps_the_kl_bound_and_never_lowers_the_surrogate(seed, delta, x64):
    params, batch = _on_policy_problem(seed)
    new, info = _trpo_step(delta)(params, batch)
    kl, gain = _np_kl_and_gain(params, new, batch)
    assert kl <= 1.5 * delta * (1 + 1e-9), (kl, delta)
    assert gain >= 0.0, gain
    np.testing.assert_allclose(float(info["kl"]), kl, rtol=1e-9, atol=1e-15)
    if delta <= 1e-2:  # the quadratic model is good here: the full step passes
        assert float(info["step_scale"]) > 0 and kl > 0.5 * delta, (kl, float(info["step_scale"]))


def test_line_search_takes_the_first_candidate_that_passes():
    params = {"w": jnp.asarray([1.0, -2.0])}
    full = {"w": jnp.asarray([2.0, 0.0])}
    # KL grows with the step's length: ‖p − params‖² / 10; 1.5 δ = 0.15 allows |f·2|² ≤ 1.5.
    kl = lambda p: jnp.sum((p["w"] - params["w"]) ** 2) / 10.0  # noqa: E731
    out = trust_region.line_search(lambda p: p["w"][0], kl, params, full, max_kl=0.1, max_backtracks=10)
    k = next(k for k in range(10) if (2 * 0.8**k) ** 2 / 10 <= 0.15)
    np.testing.assert_allclose(float(out.fraction), 0.8**k, rtol=1e-6)
    np.testing.assert_allclose(float(out.kl), (2 * 0.8**k) ** 2 / 10, rtol=1e-5)
    never = trust_region.line_search(lambda p: -1.0 + 0 * p["w"][0], kl, params, full, 0.1, 10)
    assert float(never.fraction) == 0.0 and float(never.gain) == 0.0


def test_trpo_without_an_improving_candidate_takes_no_step(x64):
    """The direction of −g lowers the surrogate at every length: no step."""
    params, batch = _problem(2)
    flipped = batch._replace(advantages=-batch.advantages)
    gain_fn = trust_region.surrogate_gain(SOFTMAX.log_prob, params, batch.obs, batch.actions, batch.advantages)
    # the step for the flipped advantages, judged on the true ones, never gains:
    new_flipped, _ = actor_step("trpo", SOFTMAX.log_prob, params, flipped, **_region("trpo", 0.01))
    direction = jax.tree.map(lambda a, b: a - b, new_flipped, params)
    out = trust_region.line_search(gain_fn, lambda p: trust_region.mean_kl(SOFTMAX.kl, params, p, batch.obs),
                                   params, direction, 0.01, 10)
    assert float(out.fraction) == 0.0
    new, info = actor_step("trpo", SOFTMAX.log_prob, params, batch, kl=SOFTMAX.kl,
                           **_region("trpo", 0.01, line_search=True))
    assert float(info["step_scale"]) > 0  # the true advantages' own step does pass


# --- PPO ----------------------------------------------------------------------


def test_clipped_surrogate_by_hand():
    ratio = np.array([1.5, 0.5, 1.1, 0.7])
    adv = jnp.asarray([1.0, 1.0, -1.0, -1.0])
    logp_old = jnp.asarray([-1.0, -0.5, -2.0, -0.3])
    logp = logp_old + jnp.log(jnp.asarray(ratio))
    # min(1.5, 1.2), min(0.5, 0.8), min(−1.1, −1.1), min(−0.7, −0.8)
    np.testing.assert_allclose(float(ppo.clipped_surrogate(logp, logp_old, adv, 0.2)),
                               (1.2 + 0.5 - 1.1 - 0.8) / 4, rtol=1e-6)
    grad = jax.grad(ppo.clipped_surrogate)(logp, logp_old, adv, 0.2)
    # d/dlogp (r A) = r A, zero where the clipped term is the minimum (samples 1 and 4)
    np.testing.assert_allclose(np.asarray(grad), [0.0, 0.5 / 4, -1.1 / 4, 0.0], rtol=1e-6)


def test_one_ppo_step_is_adams_first_step_on_the_policy_gradient(x64):
    """One epoch of one minibatch at θ_old: the ratio is 1 (inside the clip), so the
    gradient is the policy gradient with standardised advantages, and Adam's first
    update is ``lr · g / (|g| + ε)`` elementwise."""
    params, batch = _problem(3)
    lr = 0.01
    new, _, info = ppo.ppo_step(
        SOFTMAX, params, ppo.actor_optimizer(1e9).init(params), batch, jax.random.PRNGKey(0), lr, 0.2, 0.0,
        epochs=1, minibatches=1, max_grad_norm=1e9, normalize_advantages=True,
    )
    adv = np.asarray(batch.advantages)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    unravel = jax.flatten_util.ravel_pytree(params)[1]
    jac = np.asarray(jax.jacobian(lambda x: jax.vmap(SOFTMAX.log_prob, in_axes=(None, 0, 0))(
        unravel(x), batch.obs, batch.actions))(ravel(params)))
    g = jac.T @ adv / N
    np.testing.assert_allclose(ravel(new) - ravel(params), lr * g / (np.abs(g) + 1e-5), rtol=1e-9, atol=1e-15)
    assert int(info["adam_steps"]) == 1


def test_ppo_step_clips_the_gradient_norm(x64):
    params, batch = _problem(4)
    opt = ppo.actor_optimizer(1e-3)
    state = opt.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, state = opt.update(grads, state, params)
    # Adam's first moment after one step is (1 − β1) times the clipped gradient.
    mu = ravel(state[1].mu)
    np.testing.assert_allclose(np.linalg.norm(mu) / 0.1, 1e-3, rtol=1e-9)


# --- GAE ----------------------------------------------------------------------


def _gae_loop(r, term, trunc, v, v_next, gamma, lam):
    """GAE by the textbook recursion on δ, one env at a time, in plain Python."""
    T, n = r.shape
    adv = np.zeros((T, n))
    for e in range(n):
        running = 0.0
        for t in reversed(range(T)):
            delta = r[t, e] + gamma * (1.0 - term[t, e]) * v_next[t, e] - v[t, e]
            carry = 0.0 if (t == T - 1 or term[t, e] or trunc[t, e]) else running
            running = delta + gamma * lam * carry
            adv[t, e] = running
    return adv


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.95, 1.0])
def test_gae_against_a_plain_loop_with_termination_and_truncation(lam, x64, variant):
    rng = np.random.default_rng(5)
    T, n, gamma = 12, 3, 0.9
    r = rng.normal(size=(T, n))
    term = np.zeros((T, n), bool)
    trunc = np.zeros((T, n), bool)
    term[3, 0] = term[8, 1] = True
    trunc[5, 0] = trunc[2, 2] = trunc[9, 2] = True
    v = rng.normal(size=(T, n))
    # s_{t+1} is the next row's state except where the episode ended (then a final observation's value)
    v_next = np.concatenate([v[1:], rng.normal(size=(1, n))])
    ended = term | trunc
    v_next[ended] = rng.normal(size=ended.sum())
    g = variant(critics.lambda_returns)(jnp.asarray(r), jnp.asarray(term), jnp.asarray(trunc),
                                        jnp.asarray(v_next), gamma, lam)
    np.testing.assert_allclose(np.asarray(g) - v, _gae_loop(r, term, trunc, v, v_next, gamma, lam), rtol=1e-12,
                               atol=1e-12)


def test_gae_at_lambda_zero_is_td0_bit_for_bit():
    critic = critics.ValueCritic(obs_dim=4, hidden=(16, 16))
    params = critic.init(jax.random.PRNGKey(0))
    k = jax.random.split(jax.random.PRNGKey(1), 5)
    T, n = 32, 8
    obs, obs2 = jax.random.normal(k[0], (T, n, 4)), jax.random.normal(k[1], (T, n, 4))
    r = jax.random.normal(k[2], (T, n))
    term, trunc = jax.random.uniform(k[3], (T, n)) < 0.1, jax.random.uniform(k[4], (T, n)) < 0.1
    gae = jax.jit(critics.gae_estimates, static_argnums=0)(critic, params, obs, r, term, trunc, obs2, 0.99, 0.0)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    td = jax.jit(critics.estimates, static_argnums=0)(critic, params, flat(obs), flat(r), flat(term), flat(obs2),
                                                     0.99)
    for a, b in zip(gae, td):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --- policies -----------------------------------------------------------------


def test_softmax_mlp_is_a_normalised_near_uniform_softmax():
    policy = SoftmaxMLP(obs_dim=4, num_actions=3, hidden=(8, 8))
    params = policy.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (4,))
    probs = jnp.exp(jnp.stack([policy.log_prob(params, obs, a) for a in range(3)]))
    np.testing.assert_allclose(float(probs.sum()), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(probs), 1 / 3, atol=0.05)  # last layer scaled by 0.01
    np.testing.assert_allclose(float(policy.entropy(params, obs)), float(-(probs * jnp.log(probs)).sum()), rtol=1e-5)
    samples = jax.vmap(lambda k: policy.sample(params, obs, k))(jax.random.split(jax.random.PRNGKey(2), 20000))
    np.testing.assert_allclose(np.bincount(np.asarray(samples), minlength=3) / 20000, np.asarray(probs), atol=0.015)


@pytest.mark.parametrize("policy", [SOFTMAX, SoftmaxMLP(obs_dim=3, num_actions=3, hidden=(5,))])
def test_categorical_kl_is_the_direct_sum_and_its_hessian_the_fisher(policy, x64):
    p_old = jax.tree.map(lambda x: x + 0.3, policy.init(jax.random.PRNGKey(0)))
    p_new = jax.tree.map(lambda x: x * 1.7 - 0.1, p_old)
    obs = jnp.asarray([0.3, -1.2, 0.8])
    lp_old = jnp.stack([policy.log_prob(p_old, obs, a) for a in range(3)])
    lp_new = jnp.stack([policy.log_prob(p_new, obs, a) for a in range(3)])
    np.testing.assert_allclose(float(policy.kl(p_old, p_new, obs)),
                               float(jnp.sum(jnp.exp(lp_old) * (lp_old - lp_new))), rtol=1e-12)
    assert float(policy.kl(p_old, p_old, obs)) == pytest.approx(0.0, abs=1e-14)
    _assert_kl_hessian_is_fisher(policy, p_old, obs, [jnp.asarray(a) for a in range(3)], jnp.exp(lp_old))


@pytest.mark.parametrize("state_std", [True, False])
def test_gaussian_kl_against_numerical_integration(state_std, x64):
    policy = GaussianMLP(obs_dim=2, action_dim=1, hidden=(4,), std_min=0.05, std_max=2.0, init_std=0.5,
                         state_std=state_std)
    p_old = policy.init(jax.random.PRNGKey(0))
    p_new = jax.tree.map(lambda x: x + 0.2, p_old)
    obs = jnp.asarray([0.4, -0.9])
    grid = jnp.linspace(-8.0, 8.0, 40001)[:, None]
    log_probs = jax.jit(jax.vmap(policy.log_prob, in_axes=(None, None, 0)))
    lp_old, lp_new = log_probs(p_old, obs, grid), log_probs(p_new, obs, grid)
    integral = float(jnp.trapezoid(jnp.exp(lp_old) * (lp_old - lp_new), grid[:, 0]))
    np.testing.assert_allclose(float(policy.kl(p_old, p_new, obs)), integral, rtol=1e-6)


def test_free_std_is_one_parameter_per_action_dimension():
    policy = GaussianMLP(obs_dim=3, action_dim=2, hidden=(4,), init_std=0.3, state_std=False)
    params = policy.init(jax.random.PRNGKey(0))
    assert params["params"]["log_std"].shape == (2,)
    for seed in range(3):
        obs = jax.random.normal(jax.random.PRNGKey(seed), (3,))
        np.testing.assert_allclose(np.asarray(policy.mean_std(params, obs)[1]), 0.3, rtol=1e-6)
    grad = jax.grad(lambda p: policy.log_prob(p, jnp.ones(3), jnp.asarray([2.0, -2.0])))(params)
    assert np.all(np.asarray(grad["params"]["log_std"]) != 0.0)


def _assert_kl_hessian_is_fisher(policy, params, obs, actions, probs):
    """``∇²_θ' KL(π_θ ‖ π_θ')`` at ``θ' = θ`` is the exact Fisher ``Σ_a π(a) ∇log π ∇log πᵀ``."""
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    hess = jax.jit(jax.hessian(lambda x: policy.kl(params, unravel(x), obs)))(flat)
    score = jax.jit(jax.grad(lambda x, a: policy.log_prob(unravel(x), obs, a)))
    scores = jnp.stack([score(flat, a) for a in actions])
    fisher = (scores * probs[:, None]).T @ scores
    np.testing.assert_allclose(np.asarray(hess), np.asarray(fisher), atol=1e-10)


# --- configuration ------------------------------------------------------------


@pytest.mark.parametrize("overrides, message", [
    # trpo's own check answers first, with its line search on or off
    (dict(method="trpo", max_kl=0.0), "trpo steps to the KL bound"),
    (dict(method="trpo", max_kl=0.0, line_search=False), "trpo steps to the KL bound"),
    (dict(method="acgn2", line_search=True), "line_search backtracks from the trust-region step"),
    (dict(method="ppo", max_kl=0.01), "max_kl=0.01 is not read by ppo: only vanilla, npg, acgn1, acgn2, trpo"),
    (dict(method="ppo", line_search=True), "line_search=True is not read by ppo"),
    (dict(method="npg", max_kl=-0.1), "max_kl must be >= 0"),
    (dict(gae_lambda=1.5), "gae_lambda must lie in"),
    (dict(method="ppo", actor_minibatches=3), "actor_minibatches .* must divide the batch"),
    (dict(method="ppo", clip_eps=0.0), "clip_eps must be a positive"),
    (dict(policy="deep"), "unknown policy 'deep'"),
    (dict(critic_target="mc"), "unknown critic_target 'mc'; valid: td0, lambda_return"),
    (dict(advantage_critic="next"), "unknown advantage_critic 'next'; valid: updated, previous"),
    (dict(value_norm=True), "value_norm .* needs critic_target lambda_return, got 'td0'"),
])
def test_bad_configurations_say_what_is_wrong(overrides, message):
    with pytest.raises(ValueError, match=message):
        default_config("cartpole", overrides.pop("method", "acgn2"), **overrides).validate()


def test_linear_policy_on_continuous_actions_is_refused():
    from sottac_jax.training.learner import LearnerSpec

    config = default_config("reacher", "npg", policy="linear")
    fake_env = dataclasses.make_dataclass("E", ["obs_dim", "action_space"])(
        4, envs.ActionSpace(discrete=False, action_dim=2, low=(-1.0, -1.0), high=(1.0, 1.0)))
    with pytest.raises(ValueError, match="policy linear is the linear softmax, for discrete actions"):
        LearnerSpec.from_config(config, fake_env)


# --- learning -----------------------------------------------------------------


@pytest.mark.parametrize("method, overrides, steps, threshold", [
    ("trpo", {}, 49_152, 150.0),
    pytest.param("trpo", dict(critic_target="lambda_return", value_norm=True), 49_152, 150.0,
                 marks=pytest.mark.slow),  # the critic's options are checked value by value in the default suite
    ("ppo", dict(policy="mlp"), 49_152, 150.0),
])
@pytest.mark.run
def test_new_methods_learn_cartpole(method, overrides, steps, threshold):
    config = default_config("cartpole", method, seeds=(42, 7), total_steps=steps, eval_episodes=8, **overrides)
    driver = JaxDriver(config.validate(), envs.make_env("cartpole"), LaneMesh())
    state = driver.init(config_lanes(config, seed_lanes(config.seeds)))
    for _ in range(config.num_chunks):
        state, metrics = driver.chunk(state)
    assert np.all(np.asarray(metrics.finite))
    ev = driver.evaluate(state, 16)
    assert np.all(np.asarray(ev.stochastic_return)[:2] > threshold), ev


def _lambda_return_problem(method="trpo", **overrides):
    """A 6-step, 2-env rollout with one termination and one truncation, and a
    λ-return critic's spec and hyperparameters (γ = λ = 0.9)."""
    from sottac_jax.training import learner
    from sottac_jax.training.episodes import Transition

    config = default_config("cartpole", method, critic_target="lambda_return", critic_epochs=1,
                            critic_minibatches=1, critic_hidden=(8,), gae_lambda=0.9, gamma=0.9, critic_lr=0.01,
                            **overrides)
    env = dataclasses.make_dataclass("E", ["obs_dim", "action_space"])(2, envs.ActionSpace(discrete=True,
                                                                                           num_actions=2))
    spec = learner.LearnerSpec.from_config(config.validate(), env)
    rng = np.random.default_rng(0)
    T, n = 6, 2
    term, trunc = np.zeros((T, n), bool), np.zeros((T, n), bool)
    term[2, 0], trunc[4, 1] = True, True
    # a rollout: s_{t+1} is the next row's state except where an episode ended
    obs = rng.normal(size=(T, n, 2))
    next_obs = np.concatenate([obs[1:], rng.normal(size=(1, n, 2))])
    next_obs[term | trunc] = rng.normal(size=(int((term | trunc).sum()), 2))
    traj = Transition(obs=jnp.asarray(obs), action=jnp.asarray(rng.integers(0, 2, size=(T, n)), jnp.int32),
                      reward=jnp.asarray(3.0 * rng.normal(size=(T, n))), terminated=jnp.asarray(term),
                      truncated=jnp.asarray(trunc), next_obs=jnp.asarray(next_obs),
                      time_index=jnp.zeros((T, n), jnp.int32))
    return spec, learner.HParams.from_config(config), traj


@pytest.mark.parametrize("scale", [None, 3.0])
def test_lambda_return_critic_regresses_on_the_returns_of_the_critic_before_the_update(scale, x64):
    """One epoch of one minibatch: the loss it reports is ``½ mean (V − G^λ)²`` at the critic
    before the step, ``G^λ`` from the loop's GAE + V, and its Adam step is that loss's.
    With ``value_norm``'s σ = ``scale``, the value is σ·V, so ``G^λ`` comes from σ·V and the
    network regresses on ``G^λ / σ``."""
    import optax

    from sottac_jax.training import learner

    spec, hp, traj = _lambda_return_problem()
    obs, next_obs = np.asarray(traj.obs), np.asarray(traj.next_obs)
    term, trunc = np.asarray(traj.terminated), np.asarray(traj.truncated)
    params = jax.tree.map(lambda x: x.astype(jnp.float64), spec.critic.init(jax.random.PRNGKey(0)))
    opt = optax.adam(0.01)
    new, _, reported, returns = jax.jit(functools.partial(learner.critic_update, spec))(
        hp._replace(gamma=jnp.float64(0.9), gae_lambda=jnp.float64(0.9), critic_lr=jnp.float64(0.01)),
        params, opt.init(params), traj, jax.random.PRNGKey(1), None if scale is None else jnp.float64(scale))
    sigma = 1.0 if scale is None else scale
    v = sigma * np.asarray(spec.critic.apply(params, jnp.asarray(obs)))
    v_next = sigma * np.asarray(spec.critic.apply(params, jnp.asarray(next_obs)))
    targets = _gae_loop(np.asarray(traj.reward), term, trunc, v, v_next, 0.9, 0.9) + v
    np.testing.assert_allclose(np.asarray(returns), targets, rtol=1e-10)
    loss = lambda p: 0.5 * jnp.mean((spec.critic.apply(p, jnp.asarray(obs)) - targets / sigma) ** 2)  # noqa: E731
    np.testing.assert_allclose(float(reported), float(loss(params)), rtol=1e-10)
    grads = ravel(jax.grad(loss)(params))
    updates, _ = opt.update(jax.grad(loss)(params), opt.init(params), params)
    expected = ravel(optax.apply_updates(params, updates))
    clear = np.abs(grads) > 1e-6  # Adam's first step is ±lr where |g| ≫ ε: compare those
    np.testing.assert_allclose(ravel(new)[clear], expected[clear], rtol=1e-8)


def test_value_norm_merges_this_batchs_returns_and_makes_the_update_invariant_to_the_rewards_scale():
    """``update`` with ``value_norm``: σ is the std of the returns merged so far and
    this batch's λ-returns are merged after the step. Rewards (and the returns seen)
    ×10 then give the same critic (its targets ``G^λ/σ`` are unchanged) and the same
    policy (``G^λ − σ·V`` is ×10, and TRPO standardises it); with the advantages
    taken from the unscaled network they would not be."""
    from sottac_jax.training import learner
    from sottac_jax.training.episodes import EpisodeStats

    spec, hp, traj = _lambda_return_problem(value_norm=True, reward_scale=1.0)
    ep = EpisodeStats(return_sum=jnp.float32(0), length_sum=jnp.float32(0), count=jnp.int32(0))
    seen = np.array([[5.0], [-1.0], [11.0], [2.0]])  # earlier returns: σ² is (about) their variance

    @jax.jit  # one program for both scales (eager, the update's CG loop dispatches op by op)
    def one_update(c):
        state = learner.init(spec, hp, jax.random.PRNGKey(0))
        state = state.replace(return_stats=learner.update_stats(state.return_stats, (c * seen).astype(jnp.float32)))
        new_state, _ = learner.update(spec, hp, state, traj._replace(reward=c * traj.reward), ep)
        return state, new_state

    state, new_state = one_update(1.0)
    sigma = learner.value_scale(spec, state)
    assert float(sigma) == pytest.approx(np.std(seen), rel=1e-4)
    *_, returns = learner.critic_update(spec, hp, state.critic_params, state.critic_opt_state, traj,
                                        jax.random.split(state.key)[1], sigma)
    merged = learner.update_stats(state.return_stats, returns.reshape(-1, 1))
    np.testing.assert_allclose(np.asarray(new_state.return_stats.var), np.asarray(merged.var), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new_state.return_stats.mean), np.asarray(merged.mean), rtol=1e-6)

    _, scaled = one_update(10.0)
    for a, b in [(new_state.critic_params, scaled.critic_params), (new_state.policy_params, scaled.policy_params)]:
        np.testing.assert_allclose(ravel(b), ravel(a), rtol=2e-4, atol=1e-6)
    moved = ravel(new_state.policy_params) - ravel(state.policy_params)
    assert np.linalg.norm(moved) > 1e-3  # the actor took a step


@pytest.mark.parametrize("method", ["trpo", "ppo"])
def test_a_rule_reports_its_own_diagnostics_and_its_state_is_carried(method):
    """The step's metrics are exactly the method's declared diagnostics, each finite (PPO has no
    solver residual and no curvature, TRPO no Adam steps: absent, not filled in); its Adam state is
    the rule's state in the learner's, updated by the step; the curvature methods keep none."""
    from sottac_jax.training import learner
    from sottac_jax.training.episodes import EpisodeStats

    # (only PPO reads actor_minibatches: another method refuses it)
    spec, hp, traj = _lambda_return_problem(method, **(dict(actor_minibatches=4) if method == "ppo" else {}))
    ep = EpisodeStats(return_sum=jnp.float32(0), length_sum=jnp.float32(0), count=jnp.int32(0))
    state = learner.init(spec, hp, jax.random.PRNGKey(0))
    new_state, metrics = jax.jit(lambda s: learner.update(spec, hp, s, traj, ep))(state)
    # (as a set: jit returns a dict's keys sorted; metrics.csv's order is learner.iteration_columns')
    assert set(metrics.actor) == set(methods.get(method).diagnostics)
    absent = {"solver_residual", "curvature", "rejected"} if method == "ppo" else {"adam_steps", "clip_fraction"}
    assert not absent & set(metrics.actor)
    for name, value in metrics.actor.items():
        assert np.isfinite(np.asarray(value)), (name, value)
    if method == "ppo":
        assert int(metrics.actor["adam_steps"]) == spec.actor_epochs * 4
        moments = lambda s: ravel(s.actor_state[1].mu)  # noqa: E731
        assert np.all(moments(state) == 0) and np.any(moments(new_state) != 0)
    else:
        assert state.actor_state == () and new_state.actor_state == ()
