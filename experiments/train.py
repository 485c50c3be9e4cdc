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

import datetime
import sys
from pathlib import Path

from experiments import cli
from sottac_jax.config import TrainConfig


def build_parser(argv=None):
    return cli.build_parser("python -m experiments.train", __doc__.split("\n\n")[0], argv)


def config_from_args(args) -> TrainConfig:
    return cli.config_from_args(args)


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
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
        out = Path(args.out) if args.out else default_out_dir(config)
        if out.exists():
            raise ValueError(f"output folder {out} already exists; choose a new --out")
    except ValueError as err:
        parser.error(str(err))

    from sottac_jax.run import NonFiniteError, run_experiment

    cli.note_rounding(config)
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
