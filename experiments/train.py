"""Train one method on one environment, all seeds at once.

    python -m experiments.train                      # ACGN2 on CartPole, the paper's five seeds
    python -m experiments.train --env cartpole --method npg --total-steps 200000 --out runs/npg

Every hyperparameter of ``sottac_jax.config.TrainConfig`` is a flag; its
default is the tuned value for the chosen ``--env`` and ``--method``
(``sottac_jax.defaults``). Bad input exits with status 2 before anything is
compiled or written; a run whose parameters become non-finite exits with
status 3 and leaves its files marked ``"status": "nonfinite"``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys
import typing
from pathlib import Path

from sottac_jax import envs
from sottac_jax.config import TrainConfig
from sottac_jax.defaults import default_config, default_overrides
from sottac_jax.methods import METHODS

_SPECIAL = {"env", "method", "seeds", "total_steps"}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def build_parser() -> argparse.ArgumentParser:
    base = TrainConfig()
    parser = argparse.ArgumentParser(
        prog="python -m experiments.train",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--env", default=base.env, help=f"environment: {envs.valid_names()}")
    parser.add_argument("--method", default=base.method, help=f"one of {', '.join(METHODS)}")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(base.seeds), help="run seeds (distinct)")
    parser.add_argument(
        "--total-steps",
        type=int,
        default=None,
        help=f"environment steps per seed (default: per env; cartpole {default_config().total_steps})",
    )
    parser.add_argument("--out", default=None, help="output folder, created by the run (default: a new runs/<...>)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    hints = typing.get_type_hints(TrainConfig)
    tuned = default_overrides(base.env, base.method)
    group = parser.add_argument_group(
        "hyperparameters", "defaults shown are TrainConfig's; tuned per (env, method) values replace them "
        "unless the flag is given (sottac_jax/defaults.py)"
    )
    for field in dataclasses.fields(TrainConfig):
        if field.name in _SPECIAL:
            continue
        hint = hints[field.name]
        help_text = field.metadata["help"]
        if field.name in tuned:
            help_text += f" [cartpole/acgn2: {tuned[field.name]}]"
        kwargs = dict(default=None, help=help_text + f" (TrainConfig default: {field.default})")
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hint) is tuple:
            kwargs.update(type=int, nargs="*", metavar="N")
        else:
            kwargs["type"] = hint
        group.add_argument(_flag(field.name), **kwargs)
    return parser


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Tuned defaults for (env, method), then every flag that was given."""
    if args.method not in METHODS:
        raise ValueError(f"unknown method {args.method!r}; valid methods: {', '.join(METHODS)}")
    envs.get_spec(args.env)
    overrides = {"seeds": tuple(args.seeds)}
    if args.total_steps is not None:
        overrides["total_steps"] = args.total_steps
    for field in dataclasses.fields(TrainConfig):
        if field.name in _SPECIAL:
            continue
        value = getattr(args, field.name)
        if value is not None:
            overrides[field.name] = tuple(value) if isinstance(value, list) else value
    return default_config(args.env, args.method, **overrides).validate()


def default_out_dir(config: TrainConfig) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    safe_env = config.env.replace(":", "_").replace("/", "_")
    path = Path("runs") / f"{safe_env}-{config.method}-{stamp}"
    n = 1
    while path.exists():
        n += 1
        path = Path("runs") / f"{safe_env}-{config.method}-{stamp}-{n}"
    return path


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
        out = Path(args.out) if args.out else default_out_dir(config)
        if out.exists():
            raise ValueError(f"output folder {out} already exists; choose a new --out")
    except ValueError as err:
        parser.error(str(err))

    from sottac_jax.run import NonFiniteError, run_experiment

    try:
        summary = run_experiment(config, out, progress=not args.quiet)
    except NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    print(f"wrote {out}")
    for s in summary["seeds"]:
        print(
            f"  seed {s['seed']:>5}: final return {s['final_return']:.1f} (greedy {s['final_greedy_return']:.1f}),"
            f" steps to threshold {s['steps_to_threshold']}"
        )
    print(
        f"  compile {summary['compile_s']:.1f} s, run {summary['wall_s']:.1f} s,"
        f" {summary['env_steps_per_s']:,.0f} env-steps/s (all seeds)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
