"""What ``train`` and ``sweep`` share on the command line.

Every ``TrainConfig`` field is a flag; its shown default is the tuned value
for the ``--env`` and ``--method`` given (``sottac_jax.defaults``), so
``--help`` is read after those two are known. A bad input prints one line
and a pointer to ``--help``, and exits 2, before anything is compiled or
written.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing

from sottac_jax import envs
from sottac_jax.config import TrainConfig
from sottac_jax.defaults import default_config
from sottac_jax.methods import METHODS

SPECIAL = {"env", "method", "seeds", "total_steps"}


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line and a pointer to ``--help``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n(see {self.prog} --help)\n")


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _env_and_method(argv) -> tuple[str, str]:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env", default=TrainConfig.env)
    pre.add_argument("--method", default=TrainConfig.method)
    known, _ = pre.parse_known_args(argv)
    return known.env, known.method


def build_parser(prog: str, description: str, argv=None) -> Parser:
    """The shared flags, with the defaults of the ``--env`` / ``--method`` in ``argv``."""
    env, method = _env_and_method(sys.argv[1:] if argv is None else argv)
    try:
        tuned = dataclasses.asdict(default_config(env, method)) if method in METHODS else None
        envs.get_spec(env)
    except ValueError:
        tuned = None
    shown = tuned or dataclasses.asdict(TrainConfig())
    where = f"{env}/{method}" if tuned else "TrainConfig"
    parser = Parser(prog=prog, description=description)
    parser.add_argument("--env", default=TrainConfig.env, help=f"environment (default {TrainConfig.env}): "
                        f"{envs.valid_names()}")
    parser.add_argument("--method", default=TrainConfig.method,
                        help=f"actor-step rule (default {TrainConfig.method}): {', '.join(METHODS)}")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(TrainConfig.seeds),
                        help=f"run seeds, distinct (default {' '.join(map(str, TrainConfig.seeds))})")
    parser.add_argument("--total-steps", type=int, default=None,
                        help=f"environment steps per seed, rounded up to whole chunks ({where}: {shown['total_steps']})")
    parser.add_argument("--out", default=None, help="output folder, created by the run (default: a new runs/<...>)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    hints = typing.get_type_hints(TrainConfig)
    group = parser.add_argument_group(
        "hyperparameters", f"shown defaults are {where}'s (sottac_jax/defaults.py); a flag replaces them"
    )
    for field in dataclasses.fields(TrainConfig):
        if field.name in SPECIAL:
            continue
        hint = hints[field.name]
        value = shown[field.name]
        value = " ".join(map(str, value)) if isinstance(value, (tuple, list)) else value
        kwargs = dict(default=None, help=f"{field.metadata['help']} ({where}: {value})")
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hint) is tuple:
            kwargs.update(type=int, nargs="*", metavar="N")
        else:
            kwargs["type"] = hint
        group.add_argument(flag(field.name), **kwargs)
    return parser


def given_overrides(args: argparse.Namespace) -> dict:
    """The hyperparameter flags that were given, as ``TrainConfig`` fields."""
    out = {}
    for field in dataclasses.fields(TrainConfig):
        if field.name in SPECIAL:
            continue
        value = getattr(args, field.name)
        if value is not None:
            out[field.name] = tuple(value) if isinstance(value, list) else value
    return out


def config_from_args(args: argparse.Namespace, **extra) -> TrainConfig:
    """Tuned defaults for (env, method), then every flag that was given; ``ValueError`` if invalid."""
    if args.method not in METHODS:
        raise ValueError(f"unknown method {args.method!r}; valid methods: {', '.join(METHODS)}")
    envs.check_env(args.env)
    overrides = {"seeds": tuple(args.seeds), **given_overrides(args), **extra}
    if args.total_steps is not None:
        overrides["total_steps"] = args.total_steps
    return default_config(args.env, args.method, **overrides).validate()


def note_rounding(config: TrainConfig):
    """Say so when the budget is not a whole number of chunks (the run does whole chunks)."""
    run = config.num_iterations * config.batch_size
    if run != config.total_steps:
        per_chunk = config.batch_size * config.iterations_per_chunk
        print(f"note: --total-steps {config.total_steps} is rounded up to {run} env steps per seed "
              f"(whole chunks of {per_chunk}); summary.json records budget_steps", file=sys.stderr)
