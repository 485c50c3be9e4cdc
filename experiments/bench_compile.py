"""Where a scan-driven run's first compile goes, against the bare env loop's.

    python -m experiments.bench_compile [--env reacher] [--method acgn2] [--seeds 42 100] [--repeats 1] [--pieces]

A run of a gymnax or brax env compiles three programs (``JaxDriver``): init
(the learners; no physics), the chunk (``iterations_per_chunk`` iterations
of rollout, critic and actor, the env's one reset and one step inside), and
the evaluation (every episode count of the run, in rounds; a reset and a
step again). This lowers them (``JaxDriver.lower``, timed) and compiles each
alone with the persistent compilation cache off, and prints the seconds of
each and their sum; ``--repeats`` gives medians.
On several CPU devices (``JAX_NUM_CPU_DEVICES=2``) the run's mesh is used
(``LaneMesh.for_config``: as many devices as hold two lanes each), each program
is compiled once and loaded for the other devices (``device_copies``), and the
lanes are padded as a run pads them.
``--pieces`` also compiles, each alone, the parts the chunk is made of:
one batch's rollout (the env's step and bulk resets), the learner's update
(critic and actor) and a reset of the envs alone.

It also compiles, in the same process, the bare environment's batched
reset-and-step loop (``bare_loop``: every lane's ``num_envs`` envs reset,
then ``rollout_steps`` steps of uniform random actions with automatic
resets, no learner) and the run's first compile as ``train`` does it
(``driver.compile``: the programs side by side, ``compile_all``), and prints
the ratio of the run's first compile to the bare loop's.

The figures go to ``--out`` (JSON: ``experiments.bench_pages``); ``--page``
writes the speed page's table from a record and runs nothing.
"""

from __future__ import annotations

import argparse
import statistics
import time

from experiments import bench_pages
from sottac_jax.actors.methods import METHODS
from sottac_jax.defaults import default_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_compile", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="reacher", help="a gymnax or brax environment")
    parser.add_argument("--method", default="acgn2", choices=METHODS, help="actor-step rule")
    parser.add_argument("--seeds", type=int, nargs="+", default=[42, 100], help="run seeds (the lane count)")
    parser.add_argument("--repeats", type=int, default=1, help="compiles of each kind; medians are reported")
    parser.add_argument("--pieces", action="store_true",
                        help="also the chunk's parts alone: rollout, learner update, reset")
    bench_pages.add_arguments(parser, "docs/results/speed/bench_compile-ENV.json")
    args = parser.parse_args(argv)
    if bench_pages.page_only(parser, args, "bench_compile", page_markdown):
        return 0
    if args.repeats < 1:
        parser.error(f"--repeats must be a positive integer, got {args.repeats}")
    import jax

    from sottac_jax import envs
    from sottac_jax.runs import compile_cache
    from sottac_jax.training.drivers import JaxDriver
    from sottac_jax.training.lanes import config_lanes

    try:
        config = default_config(args.env, args.method, seeds=tuple(args.seeds)).validate()
    except ValueError as err:
        parser.error(str(err))
    if envs.get_spec(config.env).host:
        parser.error(f"{config.env} is stepped on the host; this measures the scan-driven envs' programs")
    compile_cache.disable()
    record = bench_pages.new_record("bench_compile", argv)
    driver = JaxDriver(config, envs.make_env(config.env))
    lanes = config_lanes(config).pad(driver.mesh.width(len(config.seeds)))
    seconds: dict[str, list[float]] = {}

    def timed(name, fn):
        start = time.perf_counter()
        out = fn()
        seconds.setdefault(name, []).append(time.perf_counter() - start)
        return out

    bare_name = f"bare env loop: reset, {config.rollout_steps} steps with auto-reset (lowered and compiled)"
    for _ in range(args.repeats):
        jax.clear_caches()  # so that a repeat compiles again rather than finds the programs
        timed(bare_name, lambda: bare_loop(driver.env, config.num_envs, config.rollout_steps, lanes.keys).compile())
        jax.clear_caches()
        programs = timed("the run's programs: lowered", lambda: dict(driver.lower(lanes)))
        if args.pieces:
            programs.update(_pieces(driver, lanes))
        for name, low in programs.items():
            timed(name, low.compile)
        jax.clear_caches()
        timed("first", lambda: JaxDriver(config, driver.env, driver.mesh).compile(lanes))
    record.update(env=config.env, method=config.method, seeds=list(config.seeds), devices=driver.mesh.num_devices,
                  num_envs=config.num_envs, rollout_steps=config.rollout_steps,
                  iterations_per_chunk=config.iterations_per_chunk, repeats=args.repeats, pieces=args.pieces,
                  bare_loop_s=seconds.pop(bare_name), first_compile_s=seconds.pop("first"),
                  seconds=seconds)
    print(f"{config.env} / {config.method}: {len(config.seeds)} lanes on {driver.mesh.num_devices} device(s), "
          f"batch {config.num_envs} x "
          f"{config.rollout_steps}, chunk {config.iterations_per_chunk}; medians of {args.repeats}")
    print("| program | s |")
    print("|---|---|")
    med, serial, first, bare = summarize(record)
    for name, t in med.items():
        print(f"| {name} | {t:.1f} |")
    print(f"| the run's programs lowered, then compiled one after another | {serial:.1f} |")
    print(f"| **the run's first compile**, as train (lowered, compiled side by side: driver.compile) | {first:.1f} |")
    print(f"| {bare_name} | {bare:.1f} |")
    print(f"ratio, the run's first compile / the bare loop: {first / bare:.2f}x "
          f"(lowered and compiled one after another: {serial / bare:.2f}x)")
    out = bench_pages.write_record(record, args.out or f"docs/results/speed/bench_compile-{args.env}.json")
    print(f"record written to {out}")
    return 0


def summarize(record: dict) -> tuple[dict[str, float], float, float, float]:
    """Medians over the repeats: per program (the lowering first, then the programs and any pieces), the
    lowering and programs one after another (pieces left out), the run's first compile, the bare loop."""
    med = {name: statistics.median(t) for name, t in record["seconds"].items()}
    serial = sum(t for name, t in med.items() if not name.startswith("piece"))
    return med, serial, statistics.median(record["first_compile_s"]), statistics.median(record["bare_loop_s"])


def page_markdown(record: dict, record_path: str) -> str:
    """The speed page's table of a record: the env's row, each program's compile seconds alone (after the
    lowering), their sum, the run's first compile as train does it, the bare loop and the ratio."""
    med, serial, first, bare = summarize(record)
    lines = [bench_pages.headline(
        record, record_path, f"{record['method']}, {len(record['seeds'])} lanes on {record['devices']} device(s), "
        f"batch {record['num_envs']} × {record['rollout_steps']}, chunk {record['iterations_per_chunk']}, the "
        f"persistent compilation cache off, each program lowered afresh and compiled alone, median of "
        f"{record['repeats']}; the bare loop: every lane's envs reset, then {record['rollout_steps']} steps of "
        f"random actions with automatic resets, lowered and compiled"), "",
        "| env | " + " | ".join(name.removeprefix("the run's programs: ") for name in med) +
        " | lowered, then compiled one after another | **the run's first compile** (side by side, as train) | "
        "bare loop | ratio: first compile / bare loop (one after another) |",
        "|---|" + "---|" * (len(med) + 4),
        f"| {record['env']} | " + " | ".join(f"{t:.1f} s" for t in med.values()) +
        f" | {serial:.1f} s | **{first:.1f} s** | {bare:.1f} s | **{first / bare:.2f}×** ({serial / bare:.2f}×) |"]
    return "\n".join(lines)


def bare_loop(env, num_envs: int, steps: int, keys):
    """The bare environment's batched reset-and-step loop, lowered over the lanes of ``keys [L, 2]``:
    each lane resets ``num_envs`` envs and steps them ``steps`` times with uniform random actions
    (automatic resets, ``env.step``); the returns' sum is the output, so nothing is dropped."""
    import jax
    import jax.numpy as jnp

    space = env.action_space

    def lane(key):
        k_reset, k_act, k_env = jax.random.split(key, 3)
        state, _ = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        if space.discrete:
            actions = jax.random.randint(k_act, (steps, num_envs), 0, space.num_actions)
        else:
            actions = jax.random.uniform(k_act, (steps, num_envs, space.action_dim), minval=jnp.asarray(space.low),
                                         maxval=jnp.asarray(space.high))

        def body(state, xs):
            action, step_keys = xs
            out = jax.vmap(env.step)(step_keys, state, action)
            return out.state, out.reward.sum()

        _, rewards = jax.lax.scan(body, state, (actions, jax.random.split(k_env, (steps, num_envs))))
        return rewards.sum()

    return jax.jit(jax.vmap(lane)).lower(jax.ShapeDtypeStruct(keys.shape, keys.dtype))


def _pieces(driver, lanes) -> dict:
    """The chunk's parts, each lowered alone over the lanes (one device)."""
    import functools

    import jax

    from sottac_jax.training import collectors, learner

    spec, env = driver.spec, driver.env
    shapes = driver.state_shapes(lanes)
    rollout = jax.vmap(lambda s: collectors.scan_rollout(spec, s.hparams, env, s.learner, s.env, s.learner.key))
    _, traj, ep = jax.eval_shape(rollout, shapes)
    update = jax.vmap(functools.partial(learner.update, spec))
    reset = jax.vmap(lambda k: jax.vmap(env.reset)(jax.random.split(k, spec.num_envs)))
    keys = jax.ShapeDtypeStruct(lanes.keys.shape, lanes.keys.dtype)
    return {
        "piece: rollout (step, bulk resets)": jax.jit(rollout).lower(shapes),
        "piece: learner update": jax.jit(update).lower(shapes.hparams, shapes.learner, traj, ep),
        "piece: reset alone": jax.jit(reset).lower(keys),
    }


if __name__ == "__main__":
    raise SystemExit(main())
