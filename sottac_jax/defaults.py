"""Default hyperparameters per (environment, method), chosen by measurement.

``default_config(env, method)`` starts from ``TrainConfig``'s field defaults
and applies the overrides below; command-line flags override both. The
tables in docs/results/ were produced with exactly these values (at the commits they name).
"""

from __future__ import annotations

from sottac_jax.config import TrainConfig

# Overrides of TrainConfig's field defaults, keyed by (env, method).
DEFAULTS: dict[tuple[str, str], dict] = {
    # CartPole (measured; docs/results/cartpole.md; the env's shared critic is in
    # ENV_DEFAULTS). Five-seed sweeps at the 409,600-step budget (eval every
    # chunk), aiming at a five-seed mean training curve at 475 within 100 k
    # steps: with TD(0) advantages only NPG got there (57 k); GAE 0.95 brought
    # ACGN2 from 102 k to 39 k (α 12), ACGN1 from 252 k to 84 k (α 18) and
    # vanilla from 223 k to 92 k (α 45), every final 499-500.
    # ACGN2 wants a large, decaying step and the paper's γ^t weight. With
    # rewards scaled by 0.1, λ = −0.03 is the λ = −0.3 of unscaled rewards
    # (0.1·H2 + λI = 0.1·(H2 + 10λI)).
    ("cartpole", "acgn2"): dict(actor_lr=12.0, damping=-0.03, actor_schedule="linear", gae_lambda=0.95),
    # NPG, ACGN1 and vanilla do better without γ^t. Vanilla and ACGN1 also do
    # better with a slower critic (at 1e-2, two or three of five seeds fell back
    # to ~200) that takes 32 steps per batch rather than 16.
    ("cartpole", "acgn1"): dict(
        actor_lr=18.0,
        damping=-0.3,
        actor_schedule="linear",
        occupancy_weight=False,
        critic_lr=3e-3,
        critic_minibatches=32,
        gae_lambda=0.95,
    ),
    ("cartpole", "npg"): dict(actor_lr=1.0, damping=0.01, actor_schedule="linear", occupancy_weight=False),
    ("cartpole", "vanilla"): dict(
        actor_lr=45.0, actor_schedule="linear", occupancy_weight=False, critic_lr=3e-3, critic_minibatches=32,
        gae_lambda=0.95,
    ),
    # TRPO's published KL bound 0.01 got to 475 at 127 k; 0.05 at 70 k (0.1: 90 k, one seed
    # later fell to ~80). PPO on the linear softmax: Adam 3e-3 at 37 k (3e-4: > 400 k).
    ("cartpole", "trpo"): dict(max_kl=0.05),
    ("cartpole", "ppo"): dict(actor_lr=3e-3),
    # LunarLander (measured at 1M steps; README; the env's shared settings are
    # in ENV_DEFAULTS). ACGN2's H2 step is about half Newton, half gradient at
    # |λ| = 10; its Q weights are shifted to the batch minimum (the rewards are
    # not: shifting them pays for staying alive). A five-seed mean moves by ~100
    # with the last bits of rounding, so ACGN2's and vanilla's steps were chosen
    # on ten seeds (the paper's five and 1–5): ACGN2 lr 20 65.6 ± 72.4, lr 40
    # 9.4 ± 108.2; vanilla lr 2 33.2 ± 77.9, lr 1 −13.1 ± 88.9. Over 36 seeds
    # (and 6–31) ACGN2 56.9 ± 96.8, vanilla 40.9 ± 98.5: Welch t 0.7, no clear
    # gap. Smaller |λ| did worse on seeds 32–47: λ −3 lr 12 −3.1 ± 70.0,
    # λ −1 lr 12 −6.5 ± 81.9. NPG (chosen on five seeds) over the same 36:
    # 61.9 ± 83.8, not clearly above either.
    ("lunarlander", "acgn2"): dict(actor_lr=20.0, damping=-10.0),
    ("lunarlander", "acgn1"): dict(actor_lr=0.3, damping=-1.0, max_iters=36),
    ("lunarlander", "npg"): dict(actor_lr=0.3, damping=0.1, max_iters=36),
    ("lunarlander", "vanilla"): dict(actor_lr=2.0),
    # PPO with the softmax MLP and an entropy bonus of 0.01 (CleanRL's for discrete
    # actions). Two-seed sweeps at 1 M (docs/results/baselines.md): GAE 0.98 over
    # 0.95 (150 against 78), then Adam 1e-3 over 3e-4, 6e-4 and 1.5e-3 (221, 150,
    # 198, 198); the λ-return critic did worse than TD(0) (100–123). With the env's eight
    # critic minibatches: 263.4 ± 6.2 over the five, every seed above 250.
    ("lunarlander", "ppo"): dict(policy="mlp", entropy_coef=0.01, gae_lambda=0.98, actor_lr=1e-3),
    # TRPO on the linear softmax, the paper's five seeds at 1 M (docs/results/baselines.md):
    # GAE 0.98 over its default 0.95, 134.5 ± 33.9 against 91.6 ± 49.9 (one critic
    # minibatch); with the env's eight, 221.2 ± 30.2.
    ("lunarlander", "trpo"): dict(gae_lambda=0.98),
    # Reacher (measured: two-seed sweeps, then the paper's five at 998,400 steps;
    # README). Vanilla and ACGN1 at α = 3, λ = −1 drove the std to its maximum
    # (≈ −70, worse than random); ACGN1 at |λ| ≤ 10 collapsed on a seed when
    # A1 + A2's curvature along the step neared |λ|.
    # ACGN2's direction with the trust-region step (KL bound 0.01, line search) and GAE 0.95:
    # −4.93 ± 0.43 over the paper's five seeds, against −7.72 ± 0.49 at the fixed step α 3
    # (Mann–Whitney one-sided p 0.006; docs/results/baselines.md). α is then unused.
    ("reacher", "acgn2"): dict(actor_lr=3.0, damping=-1.0, max_kl=0.01, line_search=True, gae_lambda=0.95),
    ("reacher", "acgn1"): dict(actor_lr=10.0, damping=-30.0, actor_schedule="linear"),
    ("reacher", "npg"): dict(actor_lr=5.0, damping=0.1),
    ("reacher", "vanilla"): dict(actor_lr=0.3),
    # Humanoid (measured: two-seed probes at 311,296 steps, then the paper's
    # five; README). Humanoid's Q̂ is in the hundreds, so H2 and g are ~50x
    # Reacher's: at λ = −1 ACGN2's first step was rejected, and its fallback
    # α g/|λ| (norm 19) halved the policy's entropy and the return with it
    # (131 at 311 k). At λ = −300 the fallback is small and the solve is
    # Newton-like once |H2| ≫ 300. ACGN1 likewise needs |λ| = 300.
    # ACGN2 now takes the trust-region step (KL bound 0.01, line search) with GAE (0.95, then 0.9 below) and
    # standardised advantages, λ −100 (two-seed probe of −1, −10, −100: 449, 459, 462 at
    # 311 k, against 358 for the fixed step α 10, λ −300): 556.9 ± 14.6 over the paper's
    # five seeds at 1 M (docs/results/baselines.md). α is then unused.
    # The critic of ACGN2, TRPO and PPO regresses on the λ-returns, as published TRPO's and PPO's
    # do. Over the five seeds at 1 M, against TD(0): ACGN2 682.7 ± 18.4 (556.9 ± 14.6), TRPO
    # 689.4 ± 14.6 (619.1 ± 15.5), PPO 660.2 ± 41.4 (546.5 ± 33.0); for each, every seed above
    # every TD(0) seed (Mann–Whitney one-sided p 0.004; docs/results/baselines.md).
    # GAE λ 0.9 (advantages and critic targets) for ACGN2 and TRPO, over the five seeds at 1 M:
    # ACGN2 708.0 ± 26.4 against 682.7 ± 18.4 at 0.95, TRPO 734.6 ± 78.7 against 689.4 ± 14.6
    # (each inconclusive, Mann–Whitney one-sided p 0.11 and 0.16; chosen on the same seeds the
    # other variants were measured on; docs/results/baselines.md). On five fresh seeds TRPO's 0.9
    # gave 696.5 ± 23.8 against 716.5 ± 93.3; over ten seeds 715.6 against 702.9, inconclusive
    # (Mann–Whitney two-sided p 0.39); ACGN2's 0.9 gave 713.3 ± 35.7 against 704.9 ± 18.5, over
    # ten seeds 710.7 against 693.8, inconclusive (p 0.27). 0.9 stays for its higher ten-seed means.
    ("humanoid", "acgn2"): dict(actor_lr=10.0, damping=-100.0, max_kl=0.01, line_search=True, gae_lambda=0.9,
                                normalize_advantages=True, critic_target="lambda_return"),
    ("humanoid", "trpo"): dict(critic_target="lambda_return", gae_lambda=0.9),
    # PPO's critic 256-256 (its actor stays 64-64): 687.8 ± 49.0 against 660.2 ± 41.4 over the five
    # seeds (inconclusive, Mann–Whitney two-sided p 0.55), then 736.8 ± 22.4 against 652.7 ± 28.8 on
    # five fresh seeds (p 0.008); over the ten, 712.3 against 656.5 (p 0.014; docs/results/baselines.md).
    ("humanoid", "ppo"): dict(critic_target="lambda_return", critic_hidden=(256, 256)),
    ("humanoid", "acgn1"): dict(actor_lr=3.0, damping=-300.0, actor_schedule="linear"),
    ("humanoid", "npg"): dict(actor_lr=1.0, damping=0.1),
    ("humanoid", "vanilla"): dict(actor_lr=0.01),
}

# Applied to every method of an env, under the per-method overrides.
ENV_DEFAULTS: dict[str, dict] = {
    # A 16-16 critic taking 16 Adam steps of 128 samples (one pass) per batch,
    # on rewards scaled by 0.1 so that V (up to 1/(1−γ) = 100 unscaled) is
    # within reach of Adam's steps: as sample-efficient as four passes of a
    # 64-64 critic on raw rewards, at a tenth of the cost.
    "cartpole": dict(
        total_steps=400_000,
        critic_hidden=(16, 16),
        critic_lr=1e-2,
        critic_epochs=1,
        critic_minibatches=16,
        reward_scale=0.1,
        eval_every=2,  # every 16,384 x 2 steps: evaluation was ~15% of the run at every chunk
    ),
    # No γ^t occupancy weight: late landing states would get almost no weight.
    # 32 envs per seed (batch 4096) gave every method steadier curvature and
    # gradients than 16, and halves the per-step cost of the host loop.
    # Eight critic minibatches (80 Adam steps per batch, not 10 full-batch ones): over the
    # paper's five seeds at 1 M, NPG 93.9 → 190.2, ACGN1 −23.1 → 212.3, ACGN2 29.9 → 196.1,
    # vanilla 30.1 → 47.3, PPO 191.9 → 263.4, TRPO 134.5 → 221.2 (docs/results/baselines.md).
    "lunarlander": dict(
        total_steps=1_000_000,
        num_envs=32,
        critic_minibatches=8,
        normalize_obs=True,
        occupancy_weight=False,
        actor_schedule="linear",
        eval_every=4,
    ),
    # γ = 0.95 and no γ^t: a 50-step episode, whose reward is the distance now.
    # 998,400 steps is the largest whole number of chunks (8 × 3,200) within 1 M.
    "reacher": dict(
        total_steps=998_400,
        num_envs=64,
        rollout_steps=50,
        gamma=0.95,
        occupancy_weight=False,
        normalize_obs=True,
        eval_every=4,
    ),
    # 311,296 steps (19 chunks of 8 × 2,048) is within the 1 M budget
    # and already past twice the random return for every method; no γ^t, as
    # for the other long-episode envs (late states of a 1000-step episode
    # would get weight γ^t ≈ 0).
    "humanoid": dict(
        total_steps=311_296,
        num_envs=32,
        rollout_steps=64,
        occupancy_weight=False,
        normalize_obs=True,
        eval_every=4,
    ),
}

# What defines the published algorithms, on every env (under the (env, method)
# overrides): TRPO as Tianshou's mujoco_trpo.py and Schulman et al. (KL bound
# 0.01, CG damping 0.1, GAE 0.95, advantages standardised over the batch,
# backtracking); PPO as CleanRL's ppo_continuous_action.py (Adam 3e-4 decayed
# to 0, clip 0.2, 10 epochs of 32 minibatches, gradient norm 0.5, GAE 0.95,
# advantages standardised per minibatch).
METHOD_DEFAULTS: dict[str, dict] = {
    "trpo": dict(damping=0.1, max_kl=0.01, line_search=True, gae_lambda=0.95, normalize_advantages=True),
    "ppo": dict(
        actor_lr=3e-4,
        actor_schedule="linear",
        gae_lambda=0.95,
        normalize_advantages=True,
        clip_eps=0.2,
        actor_epochs=10,
        actor_minibatches=32,
        max_grad_norm=0.5,
    ),
}

# Method defaults for environments without tuned values.
METHOD_FALLBACKS: dict[str, dict] = {
    "acgn2": dict(actor_lr=1.0, damping=-1.0),
    "acgn1": dict(actor_lr=1.0, damping=-1.0),
    "npg": dict(actor_lr=1.0, damping=0.1),
    "vanilla": dict(actor_lr=1.0),
}


def default_overrides(env: str, method: str) -> dict:
    """The merged overrides for ``(env, method)``: the registry's ACGN2 Q shift,
    then the env's shared values, then the method's definition, then the
    (env, method) ones."""
    from sottac_jax import envs

    out = {"q_baseline": envs.get_spec(env).q_baseline} if method == "acgn2" else {}
    out.update(ENV_DEFAULTS.get(env, {}))
    out.update(METHOD_DEFAULTS.get(method, {}))
    out.update(DEFAULTS.get((env, method), METHOD_FALLBACKS.get(method, {})))
    return out


def default_config(env: str = "cartpole", method: str = "acgn2", **overrides) -> TrainConfig:
    """``TrainConfig`` for ``(env, method)`` with the tuned defaults, then ``overrides``."""
    fields = default_overrides(env, method)
    fields.update(overrides)
    return TrainConfig(env=env, method=method, **fields)
