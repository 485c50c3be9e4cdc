"""sottac_jax: second-order two-timescale actor-critic methods in JAX.

The curvature operators (``sottac_jax.core.curvature``), solvers
(``sottac_jax.core.solvers``), policies, critics and actor-step rules
(``sottac_jax.actors.methods``), the trust-region step (``sottac_jax.actors.trust_region``)
and PPO's step (``sottac_jax.actors.ppo``) are pure functions over parameter pytrees.
"""

# First, before any JAX computation: sets the XLA:CPU flag that keeps a seed's
# vmap lane independent of the number of seeds (see ``sottac_jax.xla_cpu``).
from sottac_jax import xla_cpu  # noqa: I001  isort: skip

from sottac_jax.actors import methods, ppo, trust_region
from sottac_jax.actors.methods import METHODS, PAPER_METHODS, ActorBatch, ActorConfig, ActorInfo, actor_step
from sottac_jax.core import critics, curvature, policies, solvers
from sottac_jax.core.critics import ValueCritic
from sottac_jax.core.policies import GaussianMLP, LinearSoftmax, SoftmaxMLP
from sottac_jax.core.solvers import SolveInfo, conjugate_gradient, inner_iteration, lanczos_extreme_eigenvalues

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
