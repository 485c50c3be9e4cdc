"""Throughput of a sweep's lanes against a five-seed run, measured in one process.

    python -m experiments.bench_sweep [--env cartpole] [--method acgn2] [--points 16] [--seeds 5]
                                      [--total-steps N] [--repeats 2]

Alternates ``--repeats`` times: the five-seed ``train`` run (``run_experiment``)
and a sweep of ``--points`` values of ``actor_lr`` (the default's × 0.5 … × 2,
log-spaced) × the same seeds (``run_sweep``: points × seeds lanes in one
program), into a temporary folder. Prints per run the compile time and the
steady-state env-steps/s summed over all lanes (compilation excluded), then
medians, the sweep/train ratio and the process's peak RSS after each. The
CPU devices are those the commands give the env (``cli.use_cpu_cores``: one
per core for gymnax envs; ``JAX_NUM_CPU_DEVICES`` chooses), and each run's
row says how many it took.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
from pathlib import Path

import numpy as np

from experiments import cli
from sottac_jax.actors.methods import METHODS
from sottac_jax.config import PAPER_SEEDS
from sottac_jax.defaults import default_config
from sottac_jax.runs.run import run_experiment, run_sweep


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="cartpole")
    parser.add_argument("--method", default="acgn2", choices=METHODS)
    parser.add_argument("--points", type=int, default=16, help="actor_lr values in the sweep")
    parser.add_argument("--seeds", type=int, default=5, help="seeds (the paper's first ones)")
    parser.add_argument("--total-steps", type=int, default=131_072, help="env steps per lane")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    seeds = tuple(PAPER_SEEDS[: args.seeds]) + tuple(range(max(0, args.seeds - len(PAPER_SEEDS))))
    config = default_config(args.env, args.method, seeds=seeds, total_steps=args.total_steps).validate()
    cli.use_cpu_cores(config)  # the CPU devices the commands give this env
    lrs = tuple(float(x) for x in np.round(config.actor_lr * np.geomspace(0.5, 2.0, args.points), 6))
    print(f"{config.env} / {config.method}: {len(seeds)} seeds; sweep {args.points} actor_lr x {len(seeds)} seeds "
          f"= {args.points * len(seeds)} lanes; {config.num_iterations * config.batch_size} env steps per lane")
    print("| run | lanes | devices | compile s | wall s | env-steps/s (all lanes) | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|")
    train, sweep = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            s = run_experiment(config, Path(tmp) / f"train{r}", progress=False)
            train.append(s)
            print(f"| train {r} | {s['lanes']} | {s['devices']} | {s['compile_s']:.1f} | {s['wall_s']:.2f} | "
                  f"{s['env_steps_per_s']:,.0f} | {_rss_mib():,.0f} |")
            s = run_sweep(config, {"actor_lr": lrs}, Path(tmp) / f"sweep{r}", progress=False)
            sweep.append(s)
            print(f"| sweep {r} | {s['lanes']} | {s['devices']} | {s['compile_s']:.1f} | {s['wall_s']:.2f} | "
                  f"{s['env_steps_per_s']:,.0f} | {_rss_mib():,.0f} |")
    t = statistics.median(s["env_steps_per_s"] for s in train)
    w = statistics.median(s["env_steps_per_s"] for s in sweep)
    print(f"median env-steps/s: train {t:,.0f}, sweep {w:,.0f}, ratio {w / t:.2f}; "
          f"median compile: train {statistics.median(s['compile_s'] for s in train):.1f} s, "
          f"sweep {statistics.median(s['compile_s'] for s in sweep):.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
