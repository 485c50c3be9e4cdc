"""Train one method on one environment, all seeds at once.

    python -m experiments.train                      # ACGN2 on CartPole, the paper's five seeds
    python -m experiments.train --env cartpole --method npg --total-steps 200000 --out runs/npg
    python -m experiments.train --resume runs/npg    # continue a stopped run where it stopped

Every hyperparameter of ``sottac_jax.config.TrainConfig`` is a flag; its
default is the tuned value for the chosen ``--env`` and ``--method``
(``sottac_jax.defaults``). Bad input exits with status 2 before anything is
compiled or written; a run whose parameters become non-finite exits with
status 3 and leaves its files marked ``"status": "nonfinite"``. The run
folder exists from the start (``summary.json``'s ``status`` says where it
is, ``metrics.csv`` grows as it goes); SIGINT or SIGTERM stops it after
the chunk with a checkpoint and exits 130 or 143, saying how to continue.
"""

from __future__ import annotations

import sys
from pathlib import Path

from experiments import cli
from sottac_jax.runs import run
from sottac_jax.runs.sinks import compile_said

PROG = "python -m experiments.train"


def build_parser(argv=None):
    return cli.build_parser(PROG, __doc__.split("\n\n")[0], argv)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        options = cli.run_options(args)
        if args.resume:
            config, _ = cli.resumed_config(args)
            out = Path(args.resume)
        else:
            config = cli.config_from_args(args)
            out = Path(args.out) if args.out else cli.default_out_dir(config)
        cli.use_cpu_cores(config)
        cli.join_processes(args)
        start = run.prepare(config, {}, out, progress=not args.quiet, options=options, resume=bool(args.resume))
        cli.note_rounding(config)
    except ValueError as err:
        parser.error(str(err))
    cli.use_compile_cache(args)
    code, summary = cli.run_or_exit(PROG, out, start)
    if summary is None or not cli.is_writer():
        return code
    print(f"wrote {out}")
    threshold = summary["return_threshold"]
    for s in summary["seeds"]:
        reached = s["steps_to_threshold"]
        when = ("never reached" if reached is None else f"reached at {reached:,} steps") if threshold is not None else None
        print(
            f"  seed {s['seed']:>5}: final return {s['final_return']:.1f} (greedy {s['final_greedy_return']:.1f}), "
            + (f"threshold {threshold:g} {when}" if when else "no threshold for this env")
        )
    print(f"  {compile_said(summary)}, run {summary['wall_s']:.1f} s, {summary['env_steps_per_s']:,.0f} env-steps/s "
          "(all seeds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
