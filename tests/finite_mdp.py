"""Exact oracle for small finite MDPs under a tabular softmax policy.

Everything is closed form and differentiable in ``θ`` (call it in float64):

    P_π[s, s'] = Σ_a π(a|s) P(s'|s, a),   r_π[s] = Σ_a π(a|s) r(s, a)
    V = (I − γ P_π)⁻¹ r_π,   Q = r + γ P V,   J = p0ᵀ V
    d = p0ᵀ (I − γ P_π)⁻¹   (unnormalised: Σ_s d(s) = 1 / (1 − γ))
    ρ(s, a) = d(s) π(a|s)

so that ``∇J = Σ ρ Q ∇log π`` holds exactly, without a ``1 − γ`` factor.
The policy is ``LinearSoftmax(S, A, bias=False)`` on one-hot states:
``θ ∈ R^{S×A}`` and ``π(·|s) = softmax(θ[s])``.

The reference matrices are dense, over ``θ`` raveled row-major (the order of
``jax.flatten_util.ravel_pytree({"theta": θ})``), and are built from per-pair
Jacobians and Hessians of log π and Q, independently of
``sottac_jax.core.curvature``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax.core.policies import LinearSoftmax


@dataclasses.dataclass(frozen=True)
class FiniteMDP:
    """``transitions [S, A, S]``, ``rewards [S, A]``, ``initial [S]``, ``gamma``."""

    transitions: np.ndarray
    rewards: np.ndarray
    initial: np.ndarray
    gamma: float

    @property
    def num_states(self) -> int:
        return self.rewards.shape[0]

    @property
    def num_actions(self) -> int:
        return self.rewards.shape[1]

    @property
    def num_pairs(self) -> int:
        return self.num_states * self.num_actions


def random_mdp(
    seed: int,
    num_states: int = 4,
    num_actions: int = 3,
    gamma: float = 0.9,
    reward_range: tuple[float, float] = (0.0, 1.0),
) -> FiniteMDP:
    rng = np.random.default_rng(seed)
    transitions = rng.dirichlet(np.ones(num_states), size=(num_states, num_actions))
    rewards = rng.uniform(*reward_range, size=(num_states, num_actions))
    initial = rng.dirichlet(np.ones(num_states))
    return FiniteMDP(transitions, rewards, initial, gamma)


def policy(mdp: FiniteMDP) -> LinearSoftmax:
    return LinearSoftmax(obs_dim=mdp.num_states, num_actions=mdp.num_actions, bias=False)


def policy_log_prob(params, obs, action):
    """``log π(a|s)`` of the tabular policy; ``obs`` is the one-hot state ``[S]``."""
    return jax.nn.log_softmax(obs @ params["theta"])[action]


def random_params(mdp: FiniteMDP, seed: int, scale: float = 1.0) -> dict:
    """``{"theta": [S, A]}`` as a float64 numpy array (valid whatever JAX's precision)."""
    rng = np.random.default_rng(seed)
    return {"theta": scale * rng.normal(size=(mdp.num_states, mdp.num_actions))}


def probs(params) -> jax.Array:
    """``π [S, A]``."""
    return jax.nn.softmax(params["theta"], axis=-1)


def _resolvent(mdp: FiniteMDP, params) -> tuple[jax.Array, jax.Array]:
    """``(I − γ P_π)`` and ``π``."""
    pi = probs(params)
    p_pi = jnp.einsum("sa,sat->st", pi, jnp.asarray(mdp.transitions))
    return jnp.eye(mdp.num_states) - mdp.gamma * p_pi, pi


def state_values(mdp: FiniteMDP, params) -> jax.Array:
    """``V [S]``."""
    system, pi = _resolvent(mdp, params)
    r_pi = jnp.sum(pi * jnp.asarray(mdp.rewards), axis=-1)
    return jnp.linalg.solve(system, r_pi)


def q_values(mdp: FiniteMDP, params) -> jax.Array:
    """``Q [S, A]``."""
    v = state_values(mdp, params)
    return jnp.asarray(mdp.rewards) + mdp.gamma * jnp.einsum("sat,t->sa", jnp.asarray(mdp.transitions), v)


def objective(mdp: FiniteMDP, params) -> jax.Array:
    """``J(θ) = p0ᵀ V``."""
    return jnp.dot(jnp.asarray(mdp.initial), state_values(mdp, params))


def state_occupancy(mdp: FiniteMDP, params) -> jax.Array:
    """``d [S] = p0ᵀ (I − γ P_π)⁻¹``."""
    system, _ = _resolvent(mdp, params)
    return jnp.linalg.solve(system.T, jnp.asarray(mdp.initial))


def occupancy(mdp: FiniteMDP, params) -> jax.Array:
    """``ρ [S, A] = d(s) π(a|s)``."""
    return state_occupancy(mdp, params)[:, None] * probs(params)


def all_pairs(mdp: FiniteMDP) -> tuple[jax.Array, jax.Array]:
    """Every ``(s, a)`` once, state-major: ``obs [S·A, S]`` one-hot, ``actions [S·A]``."""
    states = np.repeat(np.arange(mdp.num_states), mdp.num_actions)
    actions = np.tile(np.arange(mdp.num_actions), mdp.num_states)
    obs = np.eye(mdp.num_states)[states]
    return jnp.asarray(obs), jnp.asarray(actions)


def _log_probs_flat(theta_flat: jax.Array, shape) -> jax.Array:
    return jax.nn.log_softmax(theta_flat.reshape(shape), axis=-1)


@dataclasses.dataclass(frozen=True)
class ExactCurvature:
    """Dense exact quantities at one ``θ``; matrices are ``[S·A, S·A]``."""

    objective: np.ndarray
    gradient: np.ndarray
    hessian: np.ndarray
    h1: np.ndarray
    h2: np.ndarray
    h12: np.ndarray
    a1: np.ndarray
    a2: np.ndarray
    fisher: np.ndarray
    score: np.ndarray  # ∇log π(a|s) [S, A, S·A]
    q: np.ndarray
    v: np.ndarray
    rho: np.ndarray


def exact_curvature(mdp: FiniteMDP, params) -> ExactCurvature:
    """All exact quantities at ``params``, computed in float64 (numpy out)."""
    with jax.enable_x64(True):
        arrays = _exact_curvature(
            jnp.asarray(mdp.transitions),
            jnp.asarray(mdp.rewards),
            jnp.asarray(mdp.initial),
            jnp.asarray(params["theta"], jnp.float64),
            mdp.gamma,
        )
        return ExactCurvature(**{k: np.asarray(v) for k, v in arrays.items()})


@functools.partial(jax.jit, static_argnames="gamma")
def _exact_curvature(transitions, rewards, initial, theta, gamma):
    mdp = FiniteMDP(transitions, rewards, initial, gamma)
    shape = theta.shape
    flat = theta.reshape(-1)

    def as_params(x):
        return {"theta": x.reshape(shape)}

    score = jax.jacobian(lambda x: _log_probs_flat(x, shape))(flat)  # [S, A, D]
    hess_logp = jax.hessian(lambda x: _log_probs_flat(x, shape))(flat)  # [S, A, D, D]
    grad_q = jax.jacobian(lambda x: q_values(mdp, as_params(x)))(flat)  # [S, A, D]
    params = as_params(flat)
    q = q_values(mdp, params)
    v = state_values(mdp, params)
    rho = occupancy(mdp, params)
    adv = q - v[:, None]

    def outer(w):
        return jnp.einsum("sa,sai,saj->ij", rho * w, score, score)

    def intrinsic(w):
        return jnp.einsum("sa,saij->ij", rho * w, hess_logp)

    return dict(
        objective=objective(mdp, params),
        gradient=jax.grad(lambda x: objective(mdp, as_params(x)))(flat),
        hessian=jax.hessian(lambda x: objective(mdp, as_params(x)))(flat),
        h1=outer(q),
        h2=intrinsic(q),
        h12=jnp.einsum("sa,sai,saj->ij", rho, score, grad_q),
        a1=outer(adv),
        a2=intrinsic(adv),
        fisher=outer(jnp.ones_like(q)),
        q=q,
        v=v,
        rho=rho,
        score=score,
    )
