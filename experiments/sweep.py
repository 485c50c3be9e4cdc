"""Sweep hyperparameters × seeds of one method on one environment, as lanes of one program.

    python -m experiments.sweep --env cartpole --method acgn2 \\
        --grid actor_lr=3,6,12 --grid damping=-0.01,-0.03,-0.1 \\
        --seeds 42 100 2026 --total-steps 200000 --out runs/sweep1

Every flag of ``experiments.train`` is accepted and fixed for all points;
the defaults are the (env, method) defaults. The traced hyperparameters
(``sottac_jax.training.learner.TRACED``) of every point and seed run as the lanes of
one ``jit(vmap(...))`` program; a grid over a static one (network widths,
``num_envs``, ...) runs one program per static value, in this command.
Writes ``config.json``, ``metrics.csv`` (train's columns and one per swept
name), ``timing.csv``, ``sweep.csv`` (a row per point), ``summary.json``
(points ranked by mean final return) and ``sweep.png``. Bad input exits 2
before anything is compiled or written. ``--resume DIR`` continues a
stopped sweep (see ``experiments.train``).
"""

from __future__ import annotations

import sys
import typing
from pathlib import Path

from experiments import cli
from sottac_jax.config import TrainConfig
from sottac_jax.runs import run
from sottac_jax.runs.sinks import compile_said, lanes_said
from sottac_jax.runs.sweep import sweepable, validate_grid

PROG = "python -m experiments.sweep"


def build_parser(argv=None):
    parser = cli.build_parser(PROG, __doc__.split("\n\n")[0], argv)
    parser.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2,...",
                        help="a swept hyperparameter and its values (repeat for a product grid); "
                             "tuple fields take values separated by '/' (critic_hidden=16/16,64/64)")
    return parser


def _parse_value(name: str, text: str):
    hint = typing.get_type_hints(TrainConfig)[name]
    try:
        if hint is bool:
            low = text.lower()
            if low not in ("true", "false", "1", "0"):
                raise ValueError
            return low in ("true", "1")
        if typing.get_origin(hint) is tuple:
            return tuple(int(x) for x in text.split("/") if x)
        return hint(text)
    except ValueError:
        raise ValueError(f"grid {name}: {text!r} is not a valid {getattr(hint, '__name__', hint)}") from None


def parse_grid(specs: list[str]) -> dict[str, tuple]:
    """``["actor_lr=3,6", ...]`` as ``{"actor_lr": (3.0, 6.0)}``; ``ValueError`` when malformed."""
    if not specs:
        raise ValueError("give at least one --grid NAME=V1,V2,...")
    grid: dict[str, tuple] = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name:
            raise ValueError(f"--grid {spec!r}: expected NAME=V1,V2,...")
        if name in grid:
            raise ValueError(f"--grid {name} is given twice; give all its values in one --grid")
        if name not in sweepable():
            raise ValueError(f"unknown hyperparameter {name!r} in --grid; valid: {', '.join(sweepable())}")
        items = [v.strip() for v in values.split(",") if v.strip()]
        if not items:
            raise ValueError(f"grid {name}: give at least one value")
        grid[name] = tuple(_parse_value(name, v) for v in items)
    return grid


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        options = cli.run_options(args)
        if args.resume:
            config, grid = cli.resumed_config(args, parse_grid(args.grid) if args.grid else None)
            out = Path(args.resume)
        else:
            grid = parse_grid(args.grid)
            given = set(cli.given_overrides(args))
            if args.total_steps is not None:
                given.add("total_steps")
            both = sorted(given & set(grid))
            if both:
                raise ValueError(f"{', '.join(both)} given both as --grid and as a flag; give it once")
            config = cli.config_from_args(args, validate=False)
            grid = validate_grid(config, grid)
            out = Path(args.out) if args.out else cli.default_out_dir(config, prefix="sweep-")
        cli.use_cpu_cores(config)
        cli.join_processes(args)
        start = run.prepare(config, grid, out, progress=not args.quiet, options=options, resume=bool(args.resume))
        cli.note_rounding(config)
    except ValueError as err:
        parser.error(str(err))
    cli.use_compile_cache(args)
    code, summary = cli.run_or_exit(PROG, out, start)
    if summary is None or not cli.is_writer():
        return code
    print(f"wrote {out}: {len(summary['points'])} points x {len(config.seeds)} seeds = {lanes_said(summary['lanes'])} "
          f"on {summary['devices']} device(s)")
    for e in summary["points"]:
        values = ", ".join(f"{k}={e[k]}" for k in grid)
        spread = "" if e["final_return_std"] is None else f" ± {e['final_return_std']:.1f}"
        mean = "diverged" if e["final_return_mean"] is None else f"{e['final_return_mean']:.1f}{spread}"
        print(f"  {values}: final return {mean}" + (" (some seeds non-finite)" if e["status"] != "ok" else ""))
    print(f"  {compile_said(summary)}, run {summary['wall_s']:.1f} s, {summary['env_steps_per_s']:,.0f} env-steps/s "
          "(all lanes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
