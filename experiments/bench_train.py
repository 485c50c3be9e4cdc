"""Speed of the full trainer: compile, steady state and where a host-stepped run's time goes.

    python -m experiments.bench_train                                      # five-seed ACGN2 on CartPole
    python -m experiments.bench_train --env Hopper-v5 --method ppo --total-steps 65536
    python -m experiments.bench_train --env humanoid --physics native mjx --total-steps 65536
    python -m experiments.bench_train --env Hopper-v5 --method trpo --vary curvature_subsample=1,5 --total-steps 65536
    python -m experiments.bench_train --env humanoid --vary method=acgn2,trpo,ppo --total-steps 32768

Runs the real host loop (``sottac_jax.runs.run.run_experiment``: chunks, metrics,
periodic evaluation, final evaluation, files) ``--repeats`` times into a
temporary folder, with the persistent compilation cache off (every compile is
a cold one), and prints per repeat and as medians the compile time and the
env-steps/s of all seeds together (compilation excluded), for the whole loop
(evaluation and host work included) and for the training chunks alone. With
several ``--physics``, or a field's values (``--vary NAME=V1,V2``, each a run of its
own, e.g. a method option; ``method=A,B``: each method at its own defaults), the configurations alternate (A B A B ...) so that
load from other processes hits all alike, and the ratios to the first are printed.

For host-stepped envs (native MuJoCo physics, gymnasium) the collector's
clocks split the time per env step into the rollout (the envs' step, the
jitted ``act``, the bookkeeping), the learner's update and the evaluation.
A run of the env's whole budget (or ``--budget`` steps per seed) is projected from the steady-state rate: its
compile plus ``seeds × budget`` env steps at the chunks' rate (evaluation left
out: a short benchmark's final evaluation weighs far more than a long run's).

The figures go to ``--out`` (JSON: ``experiments.bench_pages``); ``--page``
writes the speed page's table from a record and runs nothing.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from experiments import bench_pages

PARTS = ("rollout_s", "update_s", "eval_s")
KEYS = ("compile_s", "wall_s", "env_steps_per_s", "train_env_steps_per_s")


def _timed_run(config, out_dir: Path) -> dict:
    """One ``run_experiment`` of ``config``: its summary's figures and, for a host-stepped run,
    the seconds of its collector's phases and the env steps they cover."""
    from sottac_jax.runs import run as run_module

    drivers = []
    make_driver = run_module.make_driver

    def keep(*args, **kwargs):
        drivers.append(make_driver(*args, **kwargs))
        return drivers[-1]

    run_module.make_driver = keep  # the driver's clocks outlive the run; nothing else changes
    try:
        summary = run_module.run_experiment(config, out_dir, progress=False)
    finally:
        run_module.make_driver = make_driver
    out = {key: summary[key] for key in KEYS}
    out["mean_final_return"] = summary["mean_final_return"]
    timing = getattr(drivers[-1], "timing", None) if drivers else None
    if timing is not None and timing.env_steps:
        out["parts"] = {name: getattr(timing, name) for name in PARTS}
        out["parts"]["env_steps"] = timing.env_steps
    return out


def _us(run: dict, part: str) -> float:
    return 1e6 * run["parts"][part] / run["parts"]["env_steps"]


def summarize(record: dict) -> dict[str, dict]:
    """Medians over the repeats, per physics: the ``KEYS``, the parts in µs per env step, the projection."""
    out = {}
    for physics, cfg in record["configs"].items():
        runs = [r for r in record["runs"] if r["physics"] == physics]
        med = {key: statistics.median(r[key] for r in runs) for key in KEYS}
        if all("parts" in r for r in runs):
            med["us_per_step"] = {p: statistics.median(_us(r, p) for r in runs) for p in PARTS}
        steps = cfg["seeds"] * cfg["budget_steps"]
        med["projected_budget_s"] = med["compile_s"] + steps / med["train_env_steps_per_s"]
        out[physics] = med
    return out


def varied_configs(env: str, method: str, name: str, values, **overrides) -> list:
    """The validated configs of ``--vary name=values``: ``method``'s defaults with ``name`` set to each
    value, or for ``name == "method"`` each method at its own defaults, as a run of it would be."""
    from sottac_jax.defaults import default_config

    if name == "method":
        return [default_config(env, v, **overrides).validate() for v in values]
    return [default_config(env, method, **overrides, **{name: v}).validate() for v in values]


def page_markdown(record: dict, record_path: str) -> str:
    """The speed page's table of a record: one row per physics, medians of the repeats."""
    first = next(iter(record["configs"].values()))
    methods = " / ".join(dict.fromkeys(c["method"] for c in record["configs"].values()))
    med = summarize(record)
    lines = [bench_pages.headline(
        record, record_path, f"{first['env']} / {methods}, {first['seeds']} seeds × {first['steps']:,} env "
        f"steps per repeat, median of {record['repeats']} repeats, cold compiles (persistent cache off)"), "",
        f"| {'setting' if record.get('vary') else 'physics'} | compile s | "
        "env-steps/s, all seeds (evaluation included) | chunks only | "
        "µs per env step: rollout / update / evaluation | compile + budget at the chunks' rate | vs the first |",
        "|---|---|---|---|---|---|---|"]
    base = med[next(iter(med))]["env_steps_per_s"]
    for physics, m in med.items():
        cfg = record["configs"][physics]
        parts = m.get("us_per_step")
        split = " / ".join(f"{parts[p]:.0f}" for p in PARTS) if parts else "– (in the scan)"
        lines.append(f"| {physics} | {m['compile_s']:.1f} | {m['env_steps_per_s']:,.0f} | "
                     f"{m['train_env_steps_per_s']:,.0f} | {split} | {m['projected_budget_s'] / 60:.1f} min "
                     f"({cfg['seeds']} × {cfg['budget_steps']:,}) | {m['env_steps_per_s'] / base:.2f}× |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="cartpole", help="environment name")
    parser.add_argument("--method", default="acgn2", help="actor-step rule")
    parser.add_argument("--physics", nargs="+", default=None,
                        help="physics to compare, alternating (default: the env's; MuJoCo envs: native, mjx)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[42, 100, 2026, 777, 1234], help="run seeds")
    parser.add_argument("--total-steps", type=int, default=None, help="env steps per seed (default: the env's)")
    parser.add_argument("--repeats", type=int, default=3, help="independent runs of each physics; medians reported")
    parser.add_argument("--vary", default=None, metavar="NAME=V1,V2",
                        help="a TrainConfig field's values to compare, alternating (instead of several --physics); "
                             "method=A,B compares methods, each at its own defaults")
    parser.add_argument("--budget", type=int, default=None,
                        help="env steps per seed the whole-run projection is for (default: the env's budget)")
    bench_pages.add_arguments(parser, "docs/results/speed/bench_train-ENV.json")
    args = parser.parse_args(argv)
    if bench_pages.page_only(parser, args, "bench_train", page_markdown):
        return 0
    if args.repeats < 1 or (args.budget is not None and args.budget < 1):
        parser.error(f"--repeats and --budget must be positive integers, got {args.repeats} and {args.budget}")

    from experiments import cli
    from experiments import sweep as sweep_cli
    from sottac_jax import envs
    from sottac_jax.defaults import default_config
    from sottac_jax.runs import compile_cache

    overrides = {"seeds": tuple(args.seeds)}
    if args.total_steps is not None:
        overrides["total_steps"] = args.total_steps
    try:
        if args.vary is not None:
            if args.physics and len(args.physics) > 1:
                raise ValueError("--vary compares one field's values: give at most one --physics")
            name, values = sweep_cli.parse_grid([args.vary]).popitem()
            physics = {} if not args.physics else {"physics": args.physics[0]}
            built = varied_configs(args.env, args.method, name, values, **overrides, **physics)
            labels = [f"{name}={v}" for v in values]
        else:
            built = [default_config(args.env, args.method, **overrides, **({} if p is None else {"physics": p}))
                     .validate() for p in args.physics or [None]]
        budget = args.budget or default_config(args.env, args.method).total_steps
    except ValueError as err:
        parser.error(str(err))
    cli.use_cpu_cores(built[0])  # before JAX's backends start (resolve_physics starts them)
    compile_cache.disable()  # every compile cold, as a first run on a fresh machine
    # a MuJoCo env's physics; the others' envs step in the scan (gymnax, brax's MJX) or on the host (gymnasium)
    if args.vary is not None:
        configs = dict(zip(labels, built))
    else:
        configs = {envs.resolve_physics(c.env, c.physics) or ("host" if envs.get_spec(c.env).host else "scan"): c
                   for c in built}
    if len(configs) != len(built):
        parser.error(f"--physics {' '.join(args.physics)}: each physics once")
    budgets = {p: budget for p in configs}

    record = bench_pages.new_record("bench_train", argv)
    record.update(repeats=args.repeats, runs=[], vary=args.vary, configs={
        p: {"env": c.env, "method": c.method, "seeds": len(c.seeds), "steps": c.num_iterations * c.batch_size,
            "num_envs": c.num_envs, "rollout_steps": c.rollout_steps, "budget_steps": budgets[p]}
        for p, c in configs.items()})
    for physics, c in configs.items():
        where = f"with {physics}" if args.vary else f"on {physics} physics"
        print(f"{args.env} / {args.method} {where}: {len(c.seeds)} seeds x "
              f"{c.num_iterations * c.batch_size} env steps, batch {c.num_envs} x {c.rollout_steps}, "
              f"chunk {c.iterations_per_chunk}")
    print("| repeat | physics | compile s | wall s | env-steps/s (all) | env-steps/s (chunks only) | "
          "us/step rollout, update, eval | mean final return |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for physics, config in configs.items():
                s = _timed_run(config, Path(tmp) / f"run{r}-{physics}")
                s.update(repeat=r, physics=physics)
                record["runs"].append(s)
                split = ", ".join(f"{_us(s, p):.0f}" for p in PARTS) if "parts" in s else "-"
                print(f"| {r} | {physics} | {s['compile_s']:.1f} | {s['wall_s']:.2f} | {s['env_steps_per_s']:,.0f} | "
                      f"{s['train_env_steps_per_s']:,.0f} | {split} | {s['mean_final_return']:.1f} |", flush=True)
    for physics, m in summarize(record).items():
        split = ", ".join(f"{v:.0f}" for v in m["us_per_step"].values()) if "us_per_step" in m else "-"
        print(f"| median | {physics} | {m['compile_s']:.1f} | {m['wall_s']:.2f} | {m['env_steps_per_s']:,.0f} | "
              f"{m['train_env_steps_per_s']:,.0f} | {split} | projected budget {m['projected_budget_s']:.0f} s |")
    out = bench_pages.write_record(record, args.out or f"docs/results/speed/bench_train-{args.env}.json")
    print(f"record written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
