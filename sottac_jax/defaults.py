"""Default hyperparameters per (environment, method), chosen by measurement.

``default_config(env, method)`` starts from ``TrainConfig``'s field defaults
and applies the overrides below; command-line flags override both. The
README's results tables were produced with exactly these values.
"""

from __future__ import annotations

from sottac_jax.config import TrainConfig

# Overrides of TrainConfig's field defaults, keyed by (env, method).
DEFAULTS: dict[tuple[str, str], dict] = {
    ("cartpole", "acgn2"): dict(actor_lr=10.0, damping=-1.0),
    ("cartpole", "acgn1"): dict(actor_lr=1.0, damping=-1.0),
    ("cartpole", "npg"): dict(actor_lr=1.0, damping=0.1),
    ("cartpole", "vanilla"): dict(actor_lr=1.0),
}

# Applied to every method of an env, under the per-method overrides.
ENV_DEFAULTS: dict[str, dict] = {
    "cartpole": dict(total_steps=300_000),
}

# Method defaults for environments without tuned values.
METHOD_FALLBACKS: dict[str, dict] = {
    "acgn2": dict(actor_lr=1.0, damping=-1.0),
    "acgn1": dict(actor_lr=1.0, damping=-1.0),
    "npg": dict(actor_lr=1.0, damping=0.1),
    "vanilla": dict(actor_lr=1.0),
}


def default_overrides(env: str, method: str) -> dict:
    """The merged overrides for ``(env, method)``."""
    out = dict(ENV_DEFAULTS.get(env, {}))
    out.update(DEFAULTS.get((env, method), METHOD_FALLBACKS.get(method, {})))
    return out


def default_config(env: str = "cartpole", method: str = "acgn2", **overrides) -> TrainConfig:
    """``TrainConfig`` for ``(env, method)`` with the tuned defaults, then ``overrides``."""
    fields = default_overrides(env, method)
    fields.update(overrides)
    return TrainConfig(env=env, method=method, **fields)
