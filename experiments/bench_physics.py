"""Native MuJoCo (``sottac_jax.envs.mujoco.brax_tasks.physics``) against MJX: the physics alone.

    python -m experiments.bench_physics                         # humanoid and reacher, 64 envs
    python -m experiments.bench_physics --env humanoid --envs 256 --repeats 5

For each env, in one process, from the same start states and random controls
(inside the actuators' ctrl range): env-steps/s of

- ``native nthread=N``: ``NativePhysics.step``, one call per env step for all
  envs (``mujoco.rollout`` with ``frame_skip`` substeps in N C threads, the
  fields a task reads coming out as sensors), and the same on brax's model
  without the sensors (``no sensors``: qpos and qvel only), for N = 1 and 2;
- ``mjx``: ``jax.jit(jax.vmap(env.pipeline_step))`` of brax's MJX env (brax's
  own frame-skip scan), one call per env step, ``block_until_ready`` each;
  its compile seconds (first call of init and of step) apart.

Each rate is the median of ``--repeats`` timed runs of ``--steps`` env steps,
the measurements of one repeat taken back to back so that load from other
processes hits all alike. The process's peak RSS is printed at the end (the
largest of everything measured before it). The whole trainer on each physics
is ``python -m experiments.bench_train --env humanoid --physics native mjx``.

The figures go to ``--out`` (JSON: ``experiments.bench_pages``); ``--page``
writes the speed page's table from a record and runs nothing.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np

from experiments import bench_pages
from sottac_jax.envs.mujoco.brax_tasks import model as brax_model, physics as native_physics


def _inputs(model, num_envs: int, steps: int, seed: int):
    rng = np.random.default_rng(seed)
    qpos = model.qpos0 + rng.uniform(-0.01, 0.01, (num_envs, model.nq))
    qvel = rng.uniform(-0.01, 0.01, (num_envs, model.nv))
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return qpos, qvel, rng.uniform(lo, hi, (steps, num_envs, model.nu))


def native_rate(phys, qpos, qvel, ctrl) -> float:
    """Env-steps/s of ``phys.step`` over ``ctrl [steps, B, nu]`` from a fresh reset."""
    phys.reset(qpos, qvel)
    start = time.perf_counter()
    for c in ctrl:
        phys.step(c)
    return ctrl.shape[0] * ctrl.shape[1] / (time.perf_counter() - start)


def mjx_program(env, qpos, qvel, ctrl):
    """The jitted vmapped init and step, compiled; returns ``(init, step, compile_s)``."""
    import jax
    import jax.numpy as jnp

    init = jax.jit(jax.vmap(env.pipeline_init))
    step = jax.jit(jax.vmap(env.pipeline_step))
    t0 = time.perf_counter()
    state = jax.block_until_ready(init(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)))
    t1 = time.perf_counter()
    jax.block_until_ready(step(state, jnp.asarray(ctrl[0], jnp.float32)))
    t2 = time.perf_counter()
    return init, step, {"init": t1 - t0, "step": t2 - t1}


def mjx_rate(init, step, qpos, qvel, ctrl) -> float:
    import jax
    import jax.numpy as jnp

    state = jax.block_until_ready(init(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)))
    actions = [jnp.asarray(c, jnp.float32) for c in ctrl]
    start = time.perf_counter()
    for a in actions:
        state = jax.block_until_ready(step(state, a))
    return ctrl.shape[0] * ctrl.shape[1] / (time.perf_counter() - start)


def bench_env(env_id: str, num_envs: int, steps: int, repeats: int, threads: list[int]) -> dict:
    """Prints ``env_id``'s rates; returns its frame skip, every repeat's env-steps/s per executor and
    MJX's compile seconds."""
    env = native_physics.brax_env(env_id)
    frame_skip = int(env._n_frames)
    models = {"": native_physics.model_with_sensors(env_id),
              " no sensors": brax_model.load_model(env_id)[0]}
    qpos, qvel, ctrl = _inputs(models[""], num_envs, steps, seed=0)
    init, step, compile_s = mjx_program(env, qpos, qvel, ctrl)
    physics = {f"native nthread={n}{label}": native_physics.NativePhysics(model, frame_skip, num_envs, nthread=n)
               for n in threads for label, model in models.items()}
    rates: dict[str, list[float]] = {}
    try:
        for p in physics.values():  # warm-up, untimed
            native_rate(p, qpos, qvel, ctrl[:5])
        mjx_rate(init, step, qpos, qvel, ctrl[:5])
        for _ in range(repeats):
            for name, p in physics.items():
                rates.setdefault(name, []).append(native_rate(p, qpos, qvel, ctrl))
            rates.setdefault("mjx", []).append(mjx_rate(init, step, qpos, qvel, ctrl))
    finally:
        for p in physics.values():
            p.close()
    print(f"{env_id}: {num_envs} envs, frame skip {frame_skip}, {steps} env steps x {repeats} repeats "
          f"(median env-steps/s; every repeat in brackets)")
    mjx_median = statistics.median(rates["mjx"])
    for name, values in rates.items():
        median = statistics.median(values)
        listed = ", ".join(f"{v:.0f}" for v in values)
        print(f"  {name:<30} {median:>10.0f}  ({median / mjx_median:.2f}x mjx)  [{listed}]")
    print(f"  mjx compile: init {compile_s['init']:.1f} s, step {compile_s['step']:.1f} s; native: nothing to compile")
    return {"frame_skip": frame_skip, "rates": rates, "mjx_compile_s": compile_s}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_physics", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", nargs="+", default=["humanoid", "reacher"], choices=native_physics.NATIVE_ENVS)
    parser.add_argument("--envs", type=int, default=64, help="envs stepped together")
    parser.add_argument("--steps", type=int, default=200, help="env steps per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each measurement (median reported)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="native nthread values")
    bench_pages.add_arguments(parser, "docs/results/speed/bench_physics.json")
    args = parser.parse_args(argv)
    if bench_pages.page_only(parser, args, "bench_physics", page_markdown):
        return 0
    for name, value in (("--envs", args.envs), ("--steps", args.steps), ("--repeats", args.repeats)):
        if value < 1:
            parser.error(f"{name} must be a positive integer, got {value}")
    if min(args.threads) < 1:
        parser.error(f"--threads must be positive integers, got {args.threads}")
    record = bench_pages.new_record("bench_physics", argv)
    record.update(num_envs=args.envs, steps=args.steps, repeats=args.repeats, threads=args.threads, results={})
    for env_id in args.env:
        record["results"][env_id] = bench_env(env_id, args.envs, args.steps, args.repeats, args.threads)
    record["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {record['peak_rss_mib']:.0f} MiB")
    out = bench_pages.write_record(record, args.out or "docs/results/speed/bench_physics.json")
    print(f"record written to {out}")
    return 0


def page_markdown(record: dict, record_path: str) -> str:
    """The speed page's table of a record: per env the median env-steps/s of each executor (a native one's
    ratio to mjx beside it) and MJX's compile seconds."""
    names = list(dict.fromkeys(name for env in record["results"].values() for name in env["rates"]))
    lines = [bench_pages.headline(
        record, record_path, f"{record['num_envs']} envs, {record['steps']} env steps per timed run, median "
        f"env-steps/s of {record['repeats']} repeats (the executors one after another in each), random controls "
        f"from the same start states; peak RSS {record['peak_rss_mib']:,.0f} MiB"), "",
        "| env | " + " | ".join(names) + " | MJX compile (init, step) |",
        "|---|" + "---|" * (len(names) + 1)]
    for env_id, env in record["results"].items():
        med = {name: statistics.median(values) for name, values in env["rates"].items()}
        cells = [f"{med[name]:,.0f}" + ("" if name == "mjx" else f" ({med[name] / med['mjx']:.2f}× mjx)")
                 if name in med else "–" for name in names]
        compile_s = env["mjx_compile_s"]
        lines.append(f"| {env_id} | " + " | ".join(cells) +
                     f" | {compile_s['init']:.1f} s, {compile_s['step']:.1f} s |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
