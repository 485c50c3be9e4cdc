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

The figures go to ``--out`` (JSON: ``experiments.bench_pages``); ``--page``
writes the sweeps page's table from a record and runs nothing.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
from pathlib import Path

import numpy as np

from experiments import bench_pages, cli
from sottac_jax.actors.methods import METHODS
from sottac_jax.config import PAPER_SEEDS
from sottac_jax.defaults import default_config
from sottac_jax.runs.run import run_experiment, run_sweep


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


KEYS = ("lanes", "devices", "compile_s", "wall_s", "env_steps_per_s")


def _keep(record: dict, kind: str, repeat: int, summary: dict) -> dict:
    """A run's figures (and the process's peak RSS after it) appended to the record's runs."""
    record["runs"].append({"run": kind, "repeat": repeat, **{k: summary[k] for k in KEYS}, "peak_rss_mib": _rss_mib()})
    return record["runs"][-1]


def _row(run: dict) -> str:
    return (f"| {run['run']} {run['repeat']} | {run['lanes']} | {run['devices']} | {run['compile_s']:.1f} | "
            f"{run['wall_s']:.2f} | {run['env_steps_per_s']:,.0f} | {run['peak_rss_mib']:,.0f} |")


def summarize(record: dict) -> dict[str, float]:
    """Medians over the repeats: env-steps/s and compile seconds of the train and of the sweep runs."""
    out = {}
    for kind in ("train", "sweep"):
        runs = [r for r in record["runs"] if r["run"] == kind]
        out[kind] = statistics.median(r["env_steps_per_s"] for r in runs)
        out[f"{kind}_compile_s"] = statistics.median(r["compile_s"] for r in runs)
    return out


def page_markdown(record: dict, record_path: str) -> str:
    """The sweeps page's table of a record: a row per run in the order they ran, then the medians and the ratio."""
    lines = [bench_pages.headline(
        record, record_path, f"{record['env']} / {record['method']}, {record['seeds']} seeds; the sweep "
        f"{record['points']} actor_lr × {record['seeds']} seeds = {record['points'] * record['seeds']} lanes; "
        f"{record['steps_per_lane']:,} env steps per lane, {record['repeats']} repeats alternating"), "",
        "| run | lanes | devices | compile s | wall s | env-steps/s (all lanes) | peak RSS MiB |",
        "|---|---|---|---|---|---|---|", *map(_row, record["runs"]), ""]
    m = summarize(record)
    lines.append(f"Medians: train {m['train']:,.0f}, sweep {m['sweep']:,.0f} env-steps/s, ratio "
                 f"{m['sweep'] / m['train']:.2f}; compile {m['train_compile_s']:.1f} s (train), "
                 f"{m['sweep_compile_s']:.1f} s (sweep).")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="cartpole")
    parser.add_argument("--method", default="acgn2", choices=METHODS)
    parser.add_argument("--points", type=int, default=16, help="actor_lr values in the sweep")
    parser.add_argument("--seeds", type=int, default=5, help="seeds (the paper's first ones)")
    parser.add_argument("--total-steps", type=int, default=131_072, help="env steps per lane")
    parser.add_argument("--repeats", type=int, default=2)
    bench_pages.add_arguments(parser, "docs/results/speed/bench_sweep-ENV.json")
    args = parser.parse_args(argv)
    if bench_pages.page_only(parser, args, "bench_sweep", page_markdown):
        return 0
    seeds = tuple(PAPER_SEEDS[: args.seeds]) + tuple(range(max(0, args.seeds - len(PAPER_SEEDS))))
    config = default_config(args.env, args.method, seeds=seeds, total_steps=args.total_steps).validate()
    cli.use_cpu_cores(config)  # the CPU devices the commands give this env
    lrs = tuple(float(x) for x in np.round(config.actor_lr * np.geomspace(0.5, 2.0, args.points), 6))
    record = bench_pages.new_record("bench_sweep", argv)
    record.update(env=config.env, method=config.method, seeds=len(seeds), points=args.points, actor_lrs=list(lrs),
                  total_steps=args.total_steps, steps_per_lane=config.num_iterations * config.batch_size,
                  repeats=args.repeats, runs=[])
    print(f"{config.env} / {config.method}: {len(seeds)} seeds; sweep {args.points} actor_lr x {len(seeds)} seeds "
          f"= {args.points * len(seeds)} lanes; {config.num_iterations * config.batch_size} env steps per lane")
    print("| run | lanes | devices | compile s | wall s | env-steps/s (all lanes) | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            s = run_experiment(config, Path(tmp) / f"train{r}", progress=False)
            print(_row(_keep(record, "train", r, s)))
            s = run_sweep(config, {"actor_lr": lrs}, Path(tmp) / f"sweep{r}", progress=False)
            print(_row(_keep(record, "sweep", r, s)))
    m = summarize(record)
    print(f"median env-steps/s: train {m['train']:,.0f}, sweep {m['sweep']:,.0f}, ratio {m['sweep'] / m['train']:.2f}; "
          f"median compile: train {m['train_compile_s']:.1f} s, sweep {m['sweep_compile_s']:.1f} s")
    out = bench_pages.write_record(record, args.out or f"docs/results/speed/bench_sweep-{args.env}.json")
    print(f"record written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
