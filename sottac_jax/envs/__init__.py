"""Environment registry: the paper's named environments and adapter prefixes.

``get_spec(name)`` validates a name without building anything (nor
importing the optional dependency); ``make_env(name)`` builds it. Named
environments carry their default policy, return threshold and ACGN2's
shift of its Q weights (shifting ``Q̂`` rather than the rewards: a constant
added to every reward pays the agent for staying alive, and changes the task
wherever episodes can end early);
``gymnax:<id>``, ``brax:<name>`` and ``gymnasium:<id>`` reach any
environment of those libraries through the same adapters. Gymnasium's
MuJoCo ids (``Hopper-v5``, ... : ``sottac_jax.envs.mujoco.TASKS``) are this
project's native ports, stepped in MuJoCo's C batch on the host;
``gymnasium:Hopper-v5`` stays Gymnasium's own env object. ``options``
(``env_options`` of a run: ``name=value`` pairs) are Gymnasium's keyword
arguments of either.
"""

from __future__ import annotations

import dataclasses

import jax

from sottac_jax.envs.base import ActionSpace, EnvSpec, EnvStep, JaxEnv, unknown_id_hint
from sottac_jax.envs.families import FAMILIES, Family
from sottac_jax.envs.gymnax_env import GymnaxEnv
from sottac_jax.envs.mujoco import MJX_UNSUPPORTED
from sottac_jax.envs.mujoco import TASKS as MUJOCO_TASKS
from sottac_jax.envs.mujoco.brax_tasks import NATIVE_ENVS

# Which physics steps a MuJoCo env: auto (native on a CPU-only machine, mjx where JAX has an accelerator),
# native (MuJoCo's C engine on the host, where the task is ported: NATIVE_ENVS) or mjx (brax's MJX in the scan).
PHYSICS = ("auto", "native", "mjx")


def _adapter(family: str):
    """The adapter class of ``family`` (a row of ``FAMILIES``), imported now."""
    return FAMILIES[family].load()

ENVS: dict[str, EnvSpec] = {
    "cartpole": EnvSpec(
        name="cartpole",
        family="gymnax",
        make=lambda: GymnaxEnv.make("CartPole-v1", name="cartpole"),
        policy="linear_softmax",
        return_threshold=475.0,
        description="gymnax CartPole-v1, 500-step limit",
        q_baseline_reason="rewards are all +1, but Q̂ = 1 + γV̂ is a critic's estimate and is negative "
        "while V̂ is untrained: the batch-minimum shift keeps every weight non-negative",
    ),
    "lunarlander": EnvSpec(
        name="lunarlander",
        family="gymnasium",
        make=lambda: _adapter("gymnasium").make("LunarLander-v3", name="lunarlander"),
        policy="linear_softmax",
        return_threshold=200.0,
        host=True,
        description="gymnasium LunarLander-v3 (Box2D) on the host, bridged to the jitted update",
        q_baseline_reason="rewards of both signs (shaping, -100 for a crash, +100 for landing): "
        "Q̂ shifted so the batch minimum is 0",
    ),
    "reacher": EnvSpec(
        name="reacher",
        family="brax",
        make=lambda: _adapter("brax").make("reacher", name="reacher", episode_length=50),
        native=lambda: _adapter("native").make("reacher", name="reacher", episode_length=50),
        physics="mjx",
        policy="gaussian_mlp",
        return_threshold=None,
        side_by_side=False,
        description="brax's reacher, 50-step episodes (as gymnasium Reacher-v5), on MJX or native MuJoCo",
        q_baseline_reason="every reward is negative (distance and control costs), so every Q is: "
        "Q̂ shifted so the batch minimum is 0",
    ),
    "humanoid": EnvSpec(
        name="humanoid",
        family="brax",
        make=lambda: _adapter("brax").make("humanoid", name="humanoid", episode_length=1000),
        native=lambda: _adapter("native").make("humanoid", name="humanoid", episode_length=1000),
        physics="mjx",
        policy="gaussian_mlp",
        return_threshold=None,
        side_by_side=False,
        description="brax's humanoid, 1000-step episodes, on MJX or native MuJoCo",
        q_baseline_reason="+5 a step for staying upright makes Q mostly positive, but control costs "
        "and falls can push Q̂ below 0: Q̂ shifted so the batch minimum is 0",
    ),
}

PREFIXES: dict[str, str] = {name: family.example for name, family in FAMILIES.items() if family.prefixed}


def valid_names() -> str:
    """A one-line list of what ``get_spec`` accepts, for error messages."""
    named = ", ".join(list(ENVS) + list(MUJOCO_TASKS))
    prefixed = "; ".join(f"{p}:<id> ({what})" for p, what in PREFIXES.items())
    return f"{named}; or {prefixed}"


def _mujoco_spec(name: str) -> EnvSpec:
    return EnvSpec(
        name=name,
        family="mujoco",
        make=lambda: _adapter("mujoco").make(name),
        policy="gaussian_mlp",
        return_threshold=None,
        host=True,
        description=f"Gymnasium's {name} on MuJoCo's C engine (this project's port, Gymnasium's to float64 round-off)",
        native=lambda: _adapter("mujoco").make(name),
        physics="native",
    )


def _on_mjx(spec: EnvSpec, kwargs: dict) -> EnvSpec:
    """A native MuJoCo task's spec on MJX: in the scan, one CPU device (MJX's batched Cholesky on two
    devices at once deadlocks XLA:CPU's thread pool; see ``EnvSpec.side_by_side``)."""
    name = spec.name
    return dataclasses.replace(spec, make=lambda: _adapter("mujoco_mjx").make(name, name=name, **kwargs), host=False,
                               side_by_side=False, physics="mjx", family="mujoco_mjx")


def _base_spec(name: str) -> EnvSpec:
    if name in ENVS:
        return ENVS[name]
    if name in MUJOCO_TASKS:
        return _mujoco_spec(name)
    prefix, sep, env_id = name.partition(":")
    if sep and env_id and prefix in PREFIXES:
        brax = prefix == "brax"
        return EnvSpec(
            name=name,
            family=prefix,
            make=lambda: _adapter(prefix).make(env_id),
            policy="gaussian_mlp" if brax else "auto",
            return_threshold=None,
            host=FAMILIES[prefix].host,
            side_by_side=not brax,
            description=f"{prefix} {env_id}",
            native=(lambda: _adapter("native").make(env_id)) if brax and env_id in NATIVE_ENVS else None,
            physics="mjx" if brax else None,
        )
    raise ValueError(f"unknown environment {name!r}; valid: {valid_names()}")


def native_names() -> list[str]:
    """The environment names native physics can step."""
    return [n for n in ENVS if ENVS[n].native is not None] + [f"brax:{e}" for e in NATIVE_ENVS]


def check_physics(name: str, physics: str) -> None:
    """``ValueError`` unless env ``name`` can run on ``physics`` (one of ``PHYSICS``), saying what can;
    starts nothing (``resolve_physics`` asks JAX which devices it has)."""
    if physics not in PHYSICS:
        raise ValueError(f"unknown physics {physics!r}; valid: {', '.join(PHYSICS)}")
    spec = _base_spec(name)
    if spec.physics is None and physics != "auto":
        raise ValueError(f"physics {physics} applies to the MuJoCo environments (reacher, humanoid, brax:<name>); "
                         f"{name} has its own simulator: leave physics at auto")
    if name in MUJOCO_TASKS and physics == "mjx" and name in MJX_UNSUPPORTED:
        loadable = [t for t in MUJOCO_TASKS if t not in MJX_UNSUPPORTED]
        raise ValueError(f"MJX cannot load {name}'s model (its PGS solver): run it on native physics; the tasks "
                         f"MJX runs: {', '.join(loadable)}")
    if physics == "native" and spec.native is None:
        raise ValueError(f"native physics has no port of {name}; ported: {', '.join(native_names())} "
                         "(physics mjx steps any brax env)")


def resolve_physics(name: str, physics: str = "auto") -> str | None:
    """The physics ``physics`` means for env ``name``: ``"native"`` or ``"mjx"`` for a MuJoCo env
    (``"auto"``: native on a CPU-only machine where the task is ported, else mjx), ``None`` for the
    others. Initialises JAX's backends (to see whether there is an accelerator)."""
    check_physics(name, physics)
    spec = _base_spec(name)
    if spec.physics is None:
        return None
    if physics == "auto" and name in MUJOCO_TASKS:  # MJX where JAX has an accelerator and MJX loads the model
        return "mjx" if jax.default_backend() != "cpu" and name not in MJX_UNSUPPORTED else "native"
    if physics == "auto":
        return "native" if spec.native is not None and jax.default_backend() == "cpu" else "mjx"
    return physics


def parse_options(text: str) -> dict:
    """``"name=value,name=value"`` as a dict: each value a Python literal (a number, ``True``, a tuple
    ``(0.8, 2.0)``) or else the bare string (a file path); ``ValueError`` saying the form otherwise."""
    import ast

    out, depth, start = {}, 0, 0
    parts = []
    for i, ch in enumerate(text):
        depth += (ch in "([") - (ch in ")]")  # a comma inside a tuple does not end a pair
        if ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    for part in (p.strip() for p in parts):
        if not part:
            continue
        name, sep, value = part.partition("=")
        if not sep or not name.strip().isidentifier():
            raise ValueError(f"env_options: {part!r} is not name=value (give e.g. "
                             "ctrl_cost_weight=0.01,healthy_z_range=(0.8,2.0))")
        try:
            out[name.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[name.strip()] = value.strip()
    return out


def check_options(name: str, options: str) -> dict:
    """``env_options`` of env ``name`` parsed and checked (building nothing but the task's model):
    Gymnasium's keyword arguments of a native MuJoCo task or a ``gymnasium:<id>``; none elsewhere."""
    parsed = parse_options(options)
    if not parsed:
        return parsed
    if name in MUJOCO_TASKS:
        from sottac_jax.envs.mujoco.task import check_options as check_task_options

        check_task_options(MUJOCO_TASKS[name], {k: v for k, v in parsed.items() if k != "max_episode_steps"})
        steps = parsed.get("max_episode_steps")
        if steps is not None and not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
            raise ValueError(f"env_options: max_episode_steps must be a positive integer, got {steps!r}")
    elif not name.startswith("gymnasium:"):
        raise ValueError(f"env_options are Gymnasium's keyword arguments of a MuJoCo task ({', '.join(MUJOCO_TASKS)}) "
                         f"or of a gymnasium:<id>; {name} takes none")
    return parsed


def get_spec(name: str, physics: str | None = None, options: str = "") -> EnvSpec:
    """The spec of a named or prefixed environment; ``ValueError`` otherwise. With ``physics``
    (``resolve_physics``) a MuJoCo env's spec is that physics' (native steps on the host); without,
    the registered one (MJX), which is what validation and the env's shapes need."""
    spec = _base_spec(name)
    kwargs = check_options(name, options)
    if name in MUJOCO_TASKS and physics is not None and resolve_physics(name, physics) == "mjx":
        return _on_mjx(spec, kwargs)
    if kwargs:
        env_id = name.partition(":")[2] if name.startswith("gymnasium:") else name
        family = "gymnasium" if name.startswith("gymnasium:") else "mujoco"
        make = lambda: _adapter(family).make(env_id, name=name, **kwargs)  # noqa: E731
        spec = dataclasses.replace(spec, make=make, native=make if spec.native else None)
    if physics is not None and resolve_physics(name, physics) == "native":
        family = spec.family if spec.family == "mujoco" else "native"
        return dataclasses.replace(spec, make=spec.native, host=True, side_by_side=True, physics="native",
                                   family=family)
    return spec


def _registered(prefix: str) -> list[str]:
    return FAMILIES[prefix].ids()


def check_env(name: str) -> EnvSpec:
    """``get_spec(name)``, and for ``prefix:<id>`` also that the library registers the id
    (importing it, building nothing); ``ValueError`` naming close matches otherwise."""
    spec = get_spec(name)
    if name in MUJOCO_TASKS:
        return spec
    prefix, sep, env_id = name.partition(":")
    if sep and name not in ENVS:
        known = _registered(prefix)
        if env_id not in known:
            hint = unknown_id_hint(env_id, known, f"{prefix} ids")
            raise ValueError(f"unknown {prefix} environment {env_id!r}{hint} ({len(known)} registered in {prefix})")
    return spec


def model_record(name: str, options: str = "") -> dict | None:
    """The model file a native MuJoCo task loads, its ``sha256`` and the MuJoCo and Gymnasium versions
    (for a run's summary); ``None`` for other envs."""
    if name not in MUJOCO_TASKS:
        return None
    import importlib.metadata

    from sottac_jax.envs.mujoco.task import file_hash, model_path

    parsed = {k: v for k, v in parse_options(options).items() if k != "max_episode_steps"}
    xml = parsed.get("xml_file", MUJOCO_TASKS[name].xml_file)
    path = model_path(xml)
    return {"file": str(path), "hash": file_hash(path), "mujoco": importlib.metadata.version("mujoco"),
            "gymnasium": importlib.metadata.version("gymnasium")}


ENV_METRIC_PREFIX = "env_"  # metrics.csv's columns of an env's own numbers: env_reward_forward, env_diverged


def env_metric_names(name: str, physics: str = "auto") -> tuple[str, ...]:
    """The numbers env ``name`` reports per step besides its reward (``metrics.csv`` has a column
    ``env_<name>`` of each, its mean over an iteration's steps; ``diverged`` is a count): Gymnasium's
    ``info`` numbers and the simulations MuJoCo reset, for the native MuJoCo tasks on native physics;
    none elsewhere (the scan reports rewards only)."""
    if name in MUJOCO_TASKS and resolve_physics(name, physics) == "native":
        return ("diverged",) + MUJOCO_TASKS[name].metric_names
    return ()


def make_env(name: str, physics: str | None = None, options: str = ""):
    """Build the environment ``name`` (on ``physics``, with ``options``: see ``get_spec``)."""
    return get_spec(name, physics, options).make()


__all__ = ["ENVS", "FAMILIES", "MJX_UNSUPPORTED", "MUJOCO_TASKS", "Family", "NATIVE_ENVS", "PHYSICS", "ActionSpace", "EnvSpec", "EnvStep", "GymnaxEnv", "JaxEnv", "check_env", "check_options", "env_metric_names", "model_record",
           "check_physics", "get_spec", "make_env", "native_names", "parse_options", "resolve_physics", "valid_names"]
