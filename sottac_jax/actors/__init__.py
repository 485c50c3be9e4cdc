"""The actor-step rules: one interface (``actor_rule``), the curvature methods, the trust-region step, PPO."""
