"""Native MuJoCo (``sottac_jax.envs.mujoco.brax_tasks.physics``) against MJX: the physics alone, or the whole trainer.

    python -m experiments.bench_physics                         # humanoid and reacher, 64 envs
    python -m experiments.bench_physics --env humanoid --envs 256 --repeats 5
    python -m experiments.bench_physics --trainer               # the trainer on each physics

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
processes hits all alike.

``--trainer`` measures the whole trainer instead, for each env and physics
(``native`` then ``mjx``) at the defaults of ``--method`` (lanes, envs,
rollout length): the driver's first compile (``Driver.compile``: every
program of a run), then ``--chunks`` training chunks after one untimed
chunk, as env-steps/s of all seeds; for native physics also the share of an
iteration in the rollout (the policy's ``act`` per step, the physics and the
task) and in the learner's update. The process's peak RSS is printed at the
end (the largest of everything measured before it).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np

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


def bench_env(env_id: str, num_envs: int, steps: int, repeats: int, threads: list[int]) -> None:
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


def bench_trainer(env_id: str, physics: str, method: str, chunks: int) -> dict:
    """The trainer of ``(env_id, method)`` at its defaults on ``physics``: compile seconds, env-steps/s."""
    import jax

    from sottac_jax.defaults import default_config
    from sottac_jax.training.drivers import make_driver
    from sottac_jax.training.lanes import config_lanes

    config = default_config(env_id, method, physics=physics).validate()
    driver = make_driver(config)
    try:
        lanes = config_lanes(config).pad(driver.mesh.width(len(config.seeds)))
        compile_s = driver.compile(lanes)
        state = driver.init(lanes)
        state, metrics = driver.chunk(state)  # untimed: first-call work outside the compile
        jax.block_until_ready(metrics)
        timing = getattr(driver, "timing", None)
        before = (timing.rollout_s, timing.update_s) if timing is not None else None
        start = time.perf_counter()
        for _ in range(chunks):
            state, metrics = driver.chunk(state)
            jax.block_until_ready(metrics)
        elapsed = time.perf_counter() - start
    finally:
        driver.close()
    steps = len(config.seeds) * chunks * config.iterations_per_chunk * config.batch_size
    out = {"compile_s": compile_s, "rate": steps / elapsed, "lanes": len(config.seeds), "envs": config.num_envs,
           "chunk_steps": steps // chunks}
    if before is not None:
        out["rollout_share"] = (timing.rollout_s - before[0]) / elapsed
        out["update_share"] = (timing.update_s - before[1]) / elapsed
    return out


def trainer_rows(env_id: str, method: str, chunks: int) -> None:
    rows = {physics: bench_trainer(env_id, physics, method, chunks) for physics in ("native", "mjx")}
    first = rows["native"]
    print(f"{env_id} / {method} trainer: {first['lanes']} seeds x {first['envs']} envs, {chunks} chunks of "
          f"{first['chunk_steps']:,} env steps (all seeds) after one untimed")
    for physics, r in rows.items():
        split = (f"; rollout {r['rollout_share']:.0%}, update {r['update_share']:.0%} of the time"
                 if "rollout_share" in r else "")
        print(f"  {physics:<6} compile {r['compile_s']:6.1f} s, {r['rate']:8.0f} env-steps/s{split}")
    print(f"  native / mjx: {rows['native']['rate'] / rows['mjx']['rate']:.2f}x env-steps/s, "
          f"{rows['native']['compile_s'] / rows['mjx']['compile_s']:.2f}x compile seconds")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_physics", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", nargs="+", default=["humanoid", "reacher"], choices=native_physics.NATIVE_ENVS)
    parser.add_argument("--envs", type=int, default=64, help="envs stepped together")
    parser.add_argument("--steps", type=int, default=200, help="env steps per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each measurement (median reported)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="native nthread values")
    parser.add_argument("--trainer", action="store_true", help="time the whole trainer on each physics instead")
    parser.add_argument("--method", default="acgn2", help="with --trainer: the method whose defaults run")
    parser.add_argument("--chunks", type=int, default=2, help="with --trainer: timed chunks")
    args = parser.parse_args(argv)
    if args.trainer:
        if args.chunks < 1:
            parser.error(f"--chunks must be a positive integer, got {args.chunks}")
        for env_id in args.env:
            trainer_rows(env_id, args.method, args.chunks)
        print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
        return 0
    for name, value in (("--envs", args.envs), ("--steps", args.steps), ("--repeats", args.repeats)):
        if value < 1:
            parser.error(f"{name} must be a positive integer, got {value}")
    if min(args.threads) < 1:
        parser.error(f"--threads must be positive integers, got {args.threads}")
    for env_id in args.env:
        bench_env(env_id, args.envs, args.steps, args.repeats, args.threads)
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
