"""Steady-state speed of the full trainer: five-seed ACGN2 on CartPole by default.

    python -m experiments.bench_train [--env cartpole] [--method acgn2] [--total-steps N] [--repeats 3]

Runs the real host loop (``sottac_jax.runs.run.run_experiment``: chunks, metrics,
periodic evaluation, final evaluation, files) ``--repeats`` times into a
temporary folder and prints, per repeat and as medians, the compile time and
the steady-state env-steps/s of all seeds together (compilation excluded),
both for the whole loop (evaluation and host work included) and for the
training chunks alone.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from sottac_jax.actors.methods import METHODS
from sottac_jax.defaults import default_config
from sottac_jax.runs.run import run_experiment


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="cartpole", help="environment name")
    parser.add_argument("--method", default="acgn2", choices=METHODS, help="actor-step rule")
    parser.add_argument("--seeds", type=int, nargs="+", default=[42, 100, 2026, 777, 1234], help="run seeds")
    parser.add_argument("--total-steps", type=int, default=None, help="env steps per seed (default: the env's)")
    parser.add_argument("--repeats", type=int, default=3, help="independent runs; medians are reported")
    args = parser.parse_args(argv)
    overrides = {"seeds": tuple(args.seeds)}
    if args.total_steps is not None:
        overrides["total_steps"] = args.total_steps
    try:
        config = default_config(args.env, args.method, **overrides).validate()
    except ValueError as err:
        parser.error(str(err))

    print(f"{args.env} / {args.method}: {len(config.seeds)} seeds x {config.num_iterations * config.batch_size} "
          f"env steps, batch {config.num_envs} x {config.rollout_steps}, chunk {config.iterations_per_chunk}")
    print("| repeat | compile s | wall s | env-steps/s (all) | env-steps/s (chunks only) | mean final return |")
    print("|---|---|---|---|---|---|")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            s = run_experiment(config, Path(tmp) / f"run{r}", progress=False)
            rows.append(s)
            print(f"| {r} | {s['compile_s']:.1f} | {s['wall_s']:.2f} | {s['env_steps_per_s']:,.0f} | "
                  f"{s['train_env_steps_per_s']:,.0f} | {s['mean_final_return']:.1f} |")
    med = {k: statistics.median(s[k] for s in rows) for k in ("compile_s", "wall_s", "env_steps_per_s",
                                                               "train_env_steps_per_s")}
    print(f"| median | {med['compile_s']:.1f} | {med['wall_s']:.2f} | {med['env_steps_per_s']:,.0f} | "
          f"{med['train_env_steps_per_s']:,.0f} | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
