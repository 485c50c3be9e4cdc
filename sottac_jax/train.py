"""Two-timescale actor-critic training as pure functions.

``make_train(config, env)`` returns a ``Trainer`` whose functions are pure
and unbatched (one seed); the caller ``jit(vmap(...))``-s them over a stacked
``TrainState``, one lane per seed. One iteration:

1. roll out ``num_envs`` envs for ``rollout_steps`` steps with the current
   policy (vmapped env inside ``lax.scan``);
2. critic first, on the fast timescale: ``critic_epochs`` Adam passes of
   semi-gradient TD(0) over the batch;
3. one actor step (``sottac_jax.methods.actor_step``) with the updated
   critic's ``Â`` and ``Q̂``, so that the critic is quasi-static during it
   (the two-timescale argument that drops ``H12``, paper §3.3).

``update`` (steps 2–3 on a given batch) is shared with host-stepped
environments (gymnasium), which collect the batch outside ``jit``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex
import flax.struct
import jax
import jax.numpy as jnp
import optax

from sottac_jax import critics, methods
from sottac_jax.config import TrainConfig
from sottac_jax.envs.base import auto_reset
from sottac_jax.policies import GaussianMLP, LinearSoftmax

Params = Any


class RunningStats(NamedTuple):
    """Running mean and variance of observations ``[obs_dim]`` (Chan et al. merge)."""

    mean: chex.Array
    var: chex.Array
    count: chex.Array


def init_stats(obs_dim: int) -> RunningStats:
    return RunningStats(
        mean=jnp.zeros((obs_dim,), jnp.float32),
        var=jnp.ones((obs_dim,), jnp.float32),
        count=jnp.asarray(1e-4, jnp.float32),
    )


def update_stats(stats: RunningStats, obs: chex.Array) -> RunningStats:
    """Merge a batch ``obs [N, obs_dim]`` into the running moments."""
    n = jnp.asarray(obs.shape[0], jnp.float32)
    mean_b = jnp.mean(obs, axis=0)
    var_b = jnp.var(obs, axis=0)
    total = stats.count + n
    delta = mean_b - stats.mean
    mean = stats.mean + delta * n / total
    m2 = stats.var * stats.count + var_b * n + delta**2 * stats.count * n / total
    return RunningStats(mean=mean, var=m2 / total, count=total)


def normalize(stats: RunningStats, obs: chex.Array) -> chex.Array:
    return jnp.clip((obs - stats.mean) / jnp.sqrt(stats.var + 1e-8), -10.0, 10.0)


class EnvCarry(NamedTuple):
    """Per-env state between steps; ``[N, ...]`` leaves."""

    state: Any
    obs: chex.Array
    episode_return: chex.Array
    episode_length: chex.Array


class Transition(NamedTuple):
    """A rollout, ``[T, N, ...]``.

    ``next_obs`` is the true ``s_{t+1}`` (the final observation where the
    episode ended); ``time_index`` is ``t``, the step within the episode.
    """

    obs: chex.Array
    action: chex.Array
    reward: chex.Array
    terminated: chex.Array
    truncated: chex.Array
    next_obs: chex.Array
    time_index: chex.Array


class EpisodeStats(NamedTuple):
    """Training episodes completed during one rollout (scalars)."""

    return_sum: chex.Array
    length_sum: chex.Array
    count: chex.Array


@flax.struct.dataclass
class TrainState:
    """Everything one seed's run carries; a pytree, stacked over seeds."""

    policy_params: Params
    critic_params: Params
    critic_opt_state: Any
    obs_stats: RunningStats
    env: EnvCarry
    key: chex.PRNGKey
    eval_key: chex.PRNGKey
    iteration: chex.Array
    env_steps: chex.Array
    mean_return: chex.Array
    episode_length: chex.Array


class IterationMetrics(NamedTuple):
    """Per-iteration metrics (scalars per seed; ``[K]`` from a chunk).

    ``mean_return`` / ``episode_length`` are over the training episodes
    completed in the iteration (the previous value when none completed).
    """

    env_steps: chex.Array
    mean_return: chex.Array
    episode_length: chex.Array
    episodes: chex.Array
    critic_loss: chex.Array
    grad_norm: chex.Array
    step_norm: chex.Array
    rejected: chex.Array
    cg_iterations: chex.Array
    cg_residual: chex.Array
    curvature: chex.Array
    entropy: chex.Array
    actor_lr: chex.Array
    finite: chex.Array


class EvalMetrics(NamedTuple):
    """Mean return of fresh episodes: sampled actions and greedy actions."""

    stochastic_return: chex.Array
    greedy_return: chex.Array


class Trainer(NamedTuple):
    """Pure, single-seed functions of a run (vmap them over seeds)."""

    config: TrainConfig
    env: Any
    policy: Any
    critic: critics.ValueCritic
    init: Callable[[chex.PRNGKey], TrainState]
    init_learner: Callable[[chex.PRNGKey], TrainState]
    train_chunk: Callable[[TrainState], tuple[TrainState, IterationMetrics]]
    rollout: Callable[[TrainState, chex.PRNGKey], tuple[EnvCarry, Transition, EpisodeStats]]
    update: Callable[[TrainState, Transition, EpisodeStats], tuple[TrainState, IterationMetrics]]
    act: Callable[[TrainState, chex.Array, chex.PRNGKey], chex.Array]
    evaluate: Callable[[TrainState, int], EvalMetrics]


def make_policy(config: TrainConfig, env):
    """Linear softmax for discrete actions (paper §4.1), Gaussian MLP otherwise (§4.2)."""
    space = env.action_space
    if space.discrete:
        return LinearSoftmax(obs_dim=env.obs_dim, num_actions=space.num_actions)
    return GaussianMLP(
        obs_dim=env.obs_dim,
        action_dim=space.action_dim,
        action_low=space.low,
        action_high=space.high,
        hidden=tuple(config.policy_hidden),
        std_min=config.std_min,
        std_max=config.std_max,
        init_std=config.init_std,
    )


def actor_schedule(config: TrainConfig) -> optax.Schedule:
    if config.actor_schedule == "linear":
        return optax.linear_schedule(config.actor_lr, 0.0, config.num_iterations)
    return optax.constant_schedule(config.actor_lr)


def _all_finite(tree) -> chex.Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def make_train(config: TrainConfig, env) -> Trainer:
    """Build the pure functions of a run of ``config`` on ``env`` (a ``JaxEnv``
    for the scan-stepped environments; any object with ``obs_dim``,
    ``action_space`` and ``max_episode_steps`` for host-stepped ones, whose
    ``init``, ``train_chunk`` and ``evaluate`` are then not used)."""
    config.validate()
    actor_config = config.actor
    policy = make_policy(config, env)
    critic = critics.ValueCritic(obs_dim=env.obs_dim, hidden=tuple(config.critic_hidden))
    critic_opt = optax.adam(config.critic_lr)
    lr_schedule = actor_schedule(config)
    n_envs, horizon, gamma = config.num_envs, config.rollout_steps, config.gamma
    log_prob = policy.log_prob

    def act(state: TrainState, obs: chex.Array, key: chex.PRNGKey) -> chex.Array:
        """Sample actions ``[N, ...]`` for raw observations ``obs [N, obs_dim]``."""
        return act_from_noise(state, obs, policy.noise(key, (obs.shape[0],)))

    def act_from_noise(state: TrainState, obs: chex.Array, noise: chex.Array) -> chex.Array:
        sample = jax.vmap(policy.sample_from_noise, in_axes=(None, 0, 0))
        return sample(state.policy_params, normalize_obs(state, obs), noise)

    def normalize_obs(state: TrainState, obs):
        return normalize(state.obs_stats, obs) if config.normalize_obs else obs

    def init_learner(key: chex.PRNGKey) -> TrainState:
        """Everything but the environments (``env=None``): for host-stepped envs."""
        k_pi, k_v, _, k_run, k_eval = jax.random.split(key, 5)
        critic_params = critic.init(k_v)
        return TrainState(
            policy_params=policy.init(k_pi),
            critic_params=critic_params,
            critic_opt_state=critic_opt.init(critic_params),
            obs_stats=init_stats(env.obs_dim),
            env=None,
            key=k_run,
            eval_key=k_eval,
            iteration=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
            mean_return=jnp.zeros((), jnp.float32),
            episode_length=jnp.zeros((), jnp.float32),
        )

    def init(key: chex.PRNGKey) -> TrainState:
        """A fresh run of one seed: parameters, optimiser and ``num_envs`` reset envs."""
        k_env = jax.random.split(key, 5)[2]
        env_state, obs = jax.vmap(env.reset)(jax.random.split(k_env, n_envs))
        carry = EnvCarry(
            state=env_state,
            obs=obs,
            episode_return=jnp.zeros((n_envs,), jnp.float32),
            episode_length=jnp.zeros((n_envs,), jnp.int32),
        )
        return init_learner(key).replace(env=carry)

    def rollout(state: TrainState, key: chex.PRNGKey) -> tuple[EnvCarry, Transition, EpisodeStats]:
        # All of the rollout's randomness is drawn here, [T, N, ...] at once: on
        # XLA:CPU one small draw per step inside the loop cost about as much as
        # the environments themselves.
        k_noise, k_env, k_reset = jax.random.split(key, 3)
        noise = policy.noise(k_noise, (horizon, n_envs))
        env_keys = jax.random.split(k_env, (horizon, n_envs))
        fresh = jax.vmap(jax.vmap(env.reset))(jax.random.split(k_reset, (horizon, n_envs))) if env.bulk_reset else None

        def step(carry, xs):
            env_carry, ep = carry
            noise_t, keys_t, fresh_t = xs
            action = act_from_noise(state, env_carry.obs, noise_t)
            if env.bulk_reset:
                stepped = jax.vmap(env.transition)(keys_t, env_carry.state, action)
                out = jax.vmap(auto_reset)(stepped, *fresh_t)
            else:
                out = jax.vmap(env.step)(keys_t, env_carry.state, action)
            ret = env_carry.episode_return + out.reward
            length = env_carry.episode_length + 1
            done = out.terminated | out.truncated
            ep = EpisodeStats(
                return_sum=ep.return_sum + jnp.sum(jnp.where(done, ret, 0.0)),
                length_sum=ep.length_sum + jnp.sum(jnp.where(done, length, 0)).astype(jnp.float32),
                count=ep.count + jnp.sum(done).astype(jnp.int32),
            )
            transition = Transition(
                obs=env_carry.obs,
                action=action,
                reward=out.reward,
                terminated=out.terminated,
                truncated=out.truncated,
                next_obs=out.final_obs,
                time_index=env_carry.episode_length,
            )
            env_carry = EnvCarry(
                state=out.state,
                obs=out.obs,
                episode_return=jnp.where(done, 0.0, ret),
                episode_length=jnp.where(done, 0, length),
            )
            return (env_carry, ep), transition

        zero = EpisodeStats(jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))
        (env_carry, ep), traj = jax.lax.scan(step, (state.env, zero), (noise, env_keys, fresh))
        return env_carry, traj, ep

    def critic_update(params, opt_state, obs, reward, terminated, next_obs, key):
        """``critic_epochs`` Adam passes of TD(0) over a batch of ``[T, N, ...]`` arrays.

        Each pass shuffles the rollout's ``T`` time steps and splits them into
        ``critic_minibatches`` minibatches, each holding every env's transitions
        at its time steps: a permutation of ``T`` rather than of ``T × N``
        samples, because XLA:CPU sorts (which ``permutation`` is) cost more than
        the critic's own gradients at this size.
        """
        loss_grad = jax.value_and_grad(
            lambda p, o, r, d, o2: critics.critic_loss(critic, p, o, r, d, o2, gamma)
        )
        n_mb = config.critic_minibatches
        data = (obs, reward, terminated, next_obs)

        def epoch(carry, epoch_key):
            params, opt_state = carry
            batch = data
            if n_mb > 1:
                perm = jax.random.permutation(epoch_key, obs.shape[0])
                batch = jax.tree.map(lambda x: x[perm], batch)
            batch = jax.tree.map(lambda x: x.reshape((n_mb, -1) + x.shape[2:]), batch)

            def minibatch(carry, mb):
                params, opt_state = carry
                loss, grads = loss_grad(params, *mb)
                updates, opt_state = critic_opt.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), loss

            (params, opt_state), losses = jax.lax.scan(minibatch, (params, opt_state), batch)
            return (params, opt_state), jnp.mean(losses)

        (params, opt_state), losses = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(key, config.critic_epochs)
        )
        return params, opt_state, losses[-1]

    def update(state: TrainState, traj: Transition, ep: EpisodeStats) -> tuple[TrainState, IterationMetrics]:
        """Critic then actor on one batch ``traj [T, N, ...]``."""
        key, k_critic = jax.random.split(state.key)
        raw_obs = traj.obs.reshape((-1, traj.obs.shape[-1]))
        # Normalised with the statistics of earlier batches (this one is merged in below).
        traj = traj._replace(
            obs=normalize_obs(state, traj.obs),
            next_obs=normalize_obs(state, traj.next_obs),
            reward=traj.reward * config.reward_scale,
        )
        critic_params, critic_opt_state, critic_loss = critic_update(
            state.critic_params,
            state.critic_opt_state,
            traj.obs,
            traj.reward,
            traj.terminated,
            traj.next_obs,
            k_critic,
        )
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), traj)
        obs_t, obs_tp1, r_t = flat.obs, flat.next_obs, flat.reward
        est = critics.estimates(critic, critic_params, obs_t, r_t, flat.terminated, obs_tp1, gamma)
        if config.occupancy_weight:
            occupancy = jnp.power(gamma, flat.time_index.astype(jnp.float32))
        else:
            occupancy = jnp.ones_like(r_t)
        batch = methods.ActorBatch(
            obs=obs_t, actions=flat.action, advantages=est.advantages, q_values=est.q_t, occupancy=occupancy
        )
        actor_lr = lr_schedule(state.iteration)
        policy_params, info = methods.actor_step(actor_config, log_prob, state.policy_params, batch, actor_lr)
        entropy = jnp.mean(jax.vmap(policy.entropy, in_axes=(None, 0))(state.policy_params, obs_t))
        obs_stats = update_stats(state.obs_stats, raw_obs) if config.normalize_obs else state.obs_stats

        completed = ep.count > 0
        mean_return = jnp.where(completed, ep.return_sum / jnp.maximum(ep.count, 1), state.mean_return)
        episode_length = jnp.where(completed, ep.length_sum / jnp.maximum(ep.count, 1), state.episode_length)
        env_steps = state.env_steps + config.batch_size
        finite = _all_finite((policy_params, critic_params))
        new_state = state.replace(
            policy_params=policy_params,
            critic_params=critic_params,
            critic_opt_state=critic_opt_state,
            obs_stats=obs_stats,
            key=key,
            iteration=state.iteration + 1,
            env_steps=env_steps,
            mean_return=mean_return,
            episode_length=episode_length,
        )
        metrics = IterationMetrics(
            env_steps=env_steps,
            mean_return=mean_return,
            episode_length=episode_length,
            episodes=ep.count,
            critic_loss=critic_loss,
            grad_norm=info.grad_norm,
            step_norm=info.step_norm,
            rejected=info.rejected,
            cg_iterations=info.solver_iterations,
            cg_residual=info.solver_residual,
            curvature=info.curvature,
            entropy=entropy,
            actor_lr=jnp.asarray(actor_lr, jnp.float32),
            finite=finite,
        )
        return new_state, metrics

    def iteration(state: TrainState, _) -> tuple[TrainState, IterationMetrics]:
        key, k_roll = jax.random.split(state.key)
        env_carry, traj, ep = rollout(state, k_roll)
        return update(state.replace(key=key, env=env_carry), traj, ep)

    def train_chunk(state: TrainState) -> tuple[TrainState, IterationMetrics]:
        """``iterations_per_chunk`` iterations in one ``lax.scan``."""
        return jax.lax.scan(iteration, state, None, length=config.iterations_per_chunk)

    def evaluate(state: TrainState, num_episodes: int) -> EvalMetrics:
        """Mean return of ``num_episodes`` fresh episodes, sampled and greedy.

        Both sets run side by side in one loop, each episode to its end or to
        ``max_episode_steps``; the loop stops when every episode has ended.
        The keys depend only on the seed and the iteration.
        """
        key = jax.random.fold_in(state.eval_key, state.iteration)
        k_reset, k_noise, k_env = jax.random.split(key, 3)
        n, steps = 2 * num_episodes, env.max_episode_steps
        greedy = jnp.arange(n) >= num_episodes
        env_state, obs = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        # Drawn in bulk for the longest episode, as in the rollout.
        noise = policy.noise(k_noise, (steps, n))
        env_keys = jax.random.split(k_env, (steps, n))

        def cond(carry):
            t, _, _, _, alive = carry
            return (t < steps) & jnp.any(alive)

        def body(carry):
            t, env_state, obs, total, alive = carry
            sampled = act_from_noise(state, obs, noise[t])
            modes = jax.vmap(policy.mode, in_axes=(None, 0))(state.policy_params, normalize_obs(state, obs))
            action = jnp.where(greedy.reshape((n,) + (1,) * (modes.ndim - 1)), modes, sampled)
            # No resets: an ended episode is masked out until every one has ended.
            out = jax.vmap(env.transition)(env_keys[t], env_state, action)
            total = total + jnp.where(alive, out.reward, 0.0)
            alive = alive & ~(out.terminated | out.truncated)
            return t + 1, out.state, out.obs, total, alive

        init = (jnp.zeros((), jnp.int32), env_state, obs, jnp.zeros((n,), jnp.float32), jnp.ones((n,), bool))
        total = jax.lax.while_loop(cond, body, init)[3]
        return EvalMetrics(
            stochastic_return=jnp.mean(total[:num_episodes]), greedy_return=jnp.mean(total[num_episodes:])
        )

    return Trainer(
        config=config,
        env=env,
        policy=policy,
        critic=critic,
        init=init,
        init_learner=init_learner,
        train_chunk=train_chunk,
        rollout=rollout,
        update=update,
        act=act,
        evaluate=evaluate,
    )
