"""sottac_jax: second-order two-timescale actor-critic methods in JAX.

The curvature operators (``sottac_jax.curvature``), solvers
(``sottac_jax.solvers``), policies, critics and actor-step rules
(``sottac_jax.methods``), the trust-region step (``sottac_jax.trust_region``)
and PPO's step (``sottac_jax.ppo``) are pure functions over parameter pytrees.
"""

# First, before any JAX computation: sets the XLA:CPU flag that keeps a seed's
# vmap lane independent of the number of seeds (see ``sottac_jax.xla_cpu``).
from sottac_jax import xla_cpu  # noqa: I001  isort: skip

from sottac_jax import critics, curvature, methods, policies, ppo, solvers, trust_region
from sottac_jax.critics import ValueCritic
from sottac_jax.methods import METHODS, PAPER_METHODS, ActorBatch, ActorConfig, ActorInfo, actor_step
from sottac_jax.policies import GaussianMLP, LinearSoftmax, SoftmaxMLP
from sottac_jax.solvers import SolveInfo, conjugate_gradient, inner_iteration, lanczos_extreme_eigenvalues

__all__ = [
    "METHODS",
    "PAPER_METHODS",
    "ActorBatch",
    "ActorConfig",
    "ActorInfo",
    "GaussianMLP",
    "LinearSoftmax",
    "SoftmaxMLP",
    "SolveInfo",
    "ValueCritic",
    "actor_step",
    "conjugate_gradient",
    "critics",
    "curvature",
    "inner_iteration",
    "lanczos_extreme_eigenvalues",
    "methods",
    "policies",
    "ppo",
    "solvers",
    "trust_region",
    "xla_cpu",
]
