"""Reproduce the paper's grid: every method on every environment, its two figures, a verdict per claim.

    python -m experiments.reproduce                                   # 4 envs x 4 methods x the paper's 5 seeds
    python -m experiments.reproduce --envs cartpole lunarlander --seeds 1 2 3 4 5 6 7 8 9 10
    python -m experiments.reproduce --quick                           # 2 seeds, one iteration per run

Each environment is one ``experiments.compare`` under ``--out/<env>``, at
the (env, method) defaults and their budgets times ``--budget-scale``. Run
again with the same flags, it keeps every complete run and resumes an
unfinished one. Writes ``figure1.png`` (learning curves, one panel per
env), ``figure2.png`` (time per iteration per method), ``claims.json`` and
``RESULTS.md`` (each claim of the paper with its verdict and numbers,
``sottac_jax.analysis.claims``). Bad input exits 2 before anything runs.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from experiments.cli import Parser, add_compile_cache_flag, run_or_exit, use_compile_cache

PROG = "python -m experiments.reproduce"
ENVS = ("cartpole", "lunarlander", "reacher", "humanoid")
QUICK_SEEDS = (1, 2)
# --quick checks the pipeline, not the methods: one iteration per run (a chunk of one), the final
# evaluation at the periodic one's episode count, each phase timed once.
QUICK = dict(iterations_per_chunk=1, final_eval_episodes=16)
QUICK_PHASE_REPEATS = 1


def build_parser() -> argparse.ArgumentParser:
    from sottac_jax.config import PAPER_SEEDS

    parser = Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS), help=f"environments (default: {' '.join(ENVS)})")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help=f"seeds, the same for every run (default: the paper's {' '.join(map(str, PAPER_SEEDS))})")
    parser.add_argument("--budget-scale", type=float, default=1.0,
                        help="multiplies every default budget (default 1.0); runs are whole chunks")
    parser.add_argument("--quick", action="store_true",
                        help=f"seeds {' '.join(map(str, QUICK_SEEDS))}, one iteration per run, "
                             f"{QUICK['final_eval_episodes']} final episodes, "
                             "each phase timed once: checks the pipeline")
    parser.add_argument("--out", default="results/paper", help="output folder (default results/paper)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    add_compile_cache_flag(parser)
    return parser


def grid_configs(args) -> dict[str, dict]:
    """``{env: {method: TrainConfig}}``; ``ValueError`` for bad input."""
    from sottac_jax.actors.methods import PAPER_METHODS
    from sottac_jax.config import PAPER_SEEDS
    from sottac_jax.defaults import default_config

    unknown = [e for e in args.envs if e not in ENVS]
    if unknown:
        raise ValueError(f"unknown environment(s) {', '.join(unknown)} in --envs; the paper's are: {', '.join(ENVS)}")
    if len(set(args.envs)) != len(args.envs):
        raise ValueError("--envs: each environment may appear once")
    if not (math.isfinite(args.budget_scale) and args.budget_scale > 0):
        raise ValueError(f"--budget-scale must be a positive number, got {args.budget_scale}")
    if args.quick and args.seeds is not None:
        raise ValueError("--quick runs seeds 1 2; give --seeds or --quick, not both")
    seeds = QUICK_SEEDS if args.quick else tuple(args.seeds or PAPER_SEEDS)
    out = {}
    for env in args.envs:
        out[env] = {}
        for method in PAPER_METHODS:
            base = default_config(env, method, **(QUICK if args.quick else {}))
            steps = 1 if args.quick else max(1, round(base.total_steps * args.budget_scale))
            out[env][method] = base.replace(seeds=seeds, total_steps=steps).validate()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from sottac_jax.analysis import reproduce

    try:
        configs = grid_configs(args)
        out = Path(args.out)
        reproduce.check(configs, out)
    except ValueError as err:
        parser.error(str(err))
    use_compile_cache(args)
    again = f"the same command with --out {out} (complete runs are kept, the unfinished one resumed)"
    code, claims = run_or_exit(PROG, out, lambda: reproduce.reproduce(
        configs, out, progress=not args.quiet, phase_repeats=QUICK_PHASE_REPEATS if args.quick else 5),
                               again=again)
    if claims is None:
        return code
    print(f"wrote {out}: figure1.png, figure2.png, RESULTS.md")
    for c in claims:
        print(f"  claim {c['claim']} ({c['env']}): {c['verdict']} — {c['text']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
