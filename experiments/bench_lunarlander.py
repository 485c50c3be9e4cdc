"""LunarLander on the host: raw vector-env stepping rate against the trainer's rate.

    python -m experiments.bench_lunarlander                  # ACGN2, the paper's five seeds
    python -m experiments.bench_lunarlander --method npg --workers 0 --repeats 3

Both numbers use the same vector env configuration: ``seeds × num_envs``
gymnasium envs over ``--workers`` processes (``sottac_jax.envs.host_vector``). The
raw rate steps it with uniformly random actions and nothing else; the
trainer's rate is ``HostDriver.chunk`` in steady state (compile and a warm-up
chunk excluded): per-step jitted ``act`` for all seeds plus one jitted update
per iteration. Raw and trainer measurements alternate ``--repeats`` times, so
that load from other processes hits both alike; the best of each is reported
with every repeat listed.

The figures go to ``--out`` (JSON: ``experiments.bench_pages``); ``--page``
writes the speed page's table from a record and runs nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from experiments import bench_pages


def raw_rate(env, num_envs: int, num_workers: int, steps: int, seed: int = 0) -> float:
    """Env-steps/s of ``HostVectorEnv`` under random actions for ``steps`` vector steps."""
    from sottac_jax.envs.host_vector import HostVectorEnv

    rng = np.random.default_rng(seed)
    space = env.action_space
    if space.discrete:
        actions = rng.integers(0, space.num_actions, size=(steps, num_envs)).astype(np.int32)
    else:
        actions = rng.uniform(space.low, space.high, size=(steps, num_envs, space.action_dim)).astype(np.float32)
    vec = HostVectorEnv(env, num_envs, num_workers)
    try:
        vec.reset([int(s) for s in rng.integers(0, 2**31, size=num_envs)])
        for t in range(min(steps, 32)):
            vec.step(actions[t])
        start = time.perf_counter()
        for t in range(steps):
            vec.step(actions[t])
        return steps * num_envs / (time.perf_counter() - start)
    finally:
        vec.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_lunarlander", description=__doc__.split("\n\n")[0])
    parser.add_argument("--method", default="acgn2")
    parser.add_argument("--env", default="lunarlander", help="a host env: lunarlander or gymnasium:<id>")
    parser.add_argument("--seeds", type=int, default=5, help="number of seeds (the paper's first ones, then 0, 1, ...)")
    parser.add_argument("--workers", type=int, default=None, help="env worker processes (0: in-process; default: auto)")
    parser.add_argument("--chunks", type=int, default=2, help="timed chunks per trainer measurement")
    parser.add_argument("--repeats", type=int, default=2, help="alternating raw/trainer measurements")
    bench_pages.add_arguments(parser, "docs/results/speed/bench_lunarlander.json")
    args = parser.parse_args(argv)
    if bench_pages.page_only(parser, args, "bench_lunarlander", page_markdown):
        return 0

    import jax

    from sottac_jax import envs
    from sottac_jax.config import PAPER_SEEDS
    from sottac_jax.defaults import default_config
    from sottac_jax.training.drivers import HostDriver
    from sottac_jax.training.lanes import config_lanes

    seeds = tuple(PAPER_SEEDS[: args.seeds]) + tuple(range(max(0, args.seeds - len(PAPER_SEEDS))))
    config = default_config(args.env, args.method, seeds=seeds).validate()
    env = envs.make_env(args.env)
    record = bench_pages.new_record("bench_lunarlander", argv)
    driver = HostDriver(config, env, num_workers=args.workers)
    total_envs = len(seeds) * config.num_envs
    keys = config_lanes(config)
    compile_s = driver.compile(keys)
    workers = driver.collector.vector_env.num_workers
    print(
        f"{config.env} / {config.method}: {len(seeds)} seeds x {config.num_envs} envs = {total_envs} envs, "
        f"{workers} worker process(es); batch {config.rollout_steps} steps x {config.num_envs} envs "
        f"per seed, {config.iterations_per_chunk} iterations per chunk; jax {jax.__version__} on {jax.devices()[0]}"
    )
    state = driver.init(keys)
    state, _ = driver.chunk(state)  # warm-up
    steps_per_chunk = total_envs * config.rollout_steps * config.iterations_per_chunk
    raw_steps = config.rollout_steps * config.iterations_per_chunk * args.chunks

    raws, trains, splits = [], [], []
    for _ in range(args.repeats):
        raws.append(raw_rate(env, total_envs, workers, raw_steps))
        t0 = dataclass_copy(driver.timing)
        start = time.perf_counter()
        for _ in range(args.chunks):
            state, metrics = driver.chunk(state)
        elapsed = time.perf_counter() - start
        trains.append(args.chunks * steps_per_chunk / elapsed)
        splits.append(
            (driver.timing.rollout_s - t0.rollout_s, driver.timing.update_s - t0.update_s, elapsed)
        )
    driver.close()
    record.update(env=config.env, method=config.method, seeds=len(seeds), num_envs=config.num_envs,
                  total_envs=total_envs, workers=workers, rollout_steps=config.rollout_steps,
                  iterations_per_chunk=config.iterations_per_chunk, chunks=args.chunks, repeats=args.repeats,
                  raw_vector_steps=raw_steps, trainer_env_steps=args.chunks * steps_per_chunk, compile_s=compile_s,
                  runs=[{"raw_env_steps_per_s": r, "trainer_env_steps_per_s": t, "rollout_s": ro, "update_s": up,
                         "elapsed_s": el} for r, t, (ro, up, el) in zip(raws, trains, splits)])

    print(f"compile (incl. worker start) {compile_s:.1f} s")
    print(f"{'repeat':>6} {'raw env-steps/s':>16} {'trainer env-steps/s':>20} {'ratio':>6}   rollout / update share")
    for i, (r, t, (ro, up, el)) in enumerate(zip(raws, trains, splits)):
        print(f"{i:>6} {r:>16,.0f} {t:>20,.0f} {t / r:>6.2f}   {ro / el:.0%} / {up / el:.0%}")
    best_raw, best_train = max(raws), max(trains)
    print(f"{'best':>6} {best_raw:>16,.0f} {best_train:>20,.0f} {best_train / best_raw:>6.2f}")
    out = bench_pages.write_record(record, args.out or "docs/results/speed/bench_lunarlander.json")
    print(f"record written to {out}")
    return 0


def page_markdown(record: dict, record_path: str) -> str:
    """The speed page's table of a record: per repeat the raw vector env's and the trainer's env-steps/s, their
    ratio and the trainer's split between rollout and update; the best of each below."""
    lines = [bench_pages.headline(
        record, record_path, f"{record['env']} / {record['method']}, {record['seeds']} seeds × "
        f"{record['num_envs']} envs = {record['total_envs']} envs over {record['workers']} worker process(es); raw: "
        f"{record['raw_vector_steps']:,} vector steps of random actions, trainer: {record['chunks']} chunks "
        f"({record['trainer_env_steps']:,} env steps) in steady state, alternating {record['repeats']} times; "
        f"compile (incl. worker start) {record['compile_s']:.1f} s"), "",
        "| repeat | raw env-steps/s | trainer env-steps/s | trainer / raw | rollout / update share |",
        "|---|---|---|---|---|"]
    for i, run in enumerate(record["runs"]):
        raw, train, elapsed = run["raw_env_steps_per_s"], run["trainer_env_steps_per_s"], run["elapsed_s"]
        lines.append(f"| {i} | {raw:,.0f} | {train:,.0f} | {train / raw:.2f} | "
                     f"{run['rollout_s'] / elapsed:.0%} / {run['update_s'] / elapsed:.0%} |")
    best_raw = max(run["raw_env_steps_per_s"] for run in record["runs"])
    best_train = max(run["trainer_env_steps_per_s"] for run in record["runs"])
    lines.append(f"| best | **{best_raw:,.0f}** | **{best_train:,.0f}** | **{best_train / best_raw:.2f}** | |")
    return "\n".join(lines)


def dataclass_copy(obj):
    import dataclasses

    return dataclasses.replace(obj)


if __name__ == "__main__":
    raise SystemExit(main())
