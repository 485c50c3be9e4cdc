"""Where an iteration's time goes: a benchmark pass of the trainer's real jitted phases.

``phase_seconds(config)`` builds the driver of ``config`` (all its seeds as
lanes), then times, each as its own jitted ``vmap`` over the lanes:

- ``rollout``: one batch, as the driver's iteration collects it
  (``Driver.rollout``: the scan collector, or the host collector stepping
  gymnasium for a host env);
- ``critic``: the critic's TD(0) epochs on that batch (``learner.critic_update``);
- ``update``: the whole learner update (critic, then the actor step with its
  operator and solver), the driver's own (``Driver.update``: the host
  driver's is the run's compiled program, which donates the learner state,
  so each call gets a fresh copy, made outside the timing); ``actor`` is
  ``update - critic``.

Each is run once first (a compile, where the program is new; not counted),
then ``repeats`` times on the same inputs; the medians are returned, in
seconds per iteration of all lanes.
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax.runs.grid import seed_lanes
from sottac_jax.training import learner
from sottac_jax.training.drivers import make_driver
from sottac_jax.training.lanes import LaneMesh, config_lanes


def _median_time(fn, repeats: int, inputs=tuple) -> float:
    """The median seconds of ``fn(*inputs())`` over ``repeats`` calls (``inputs`` made outside the timing)."""
    jax.block_until_ready(fn(*inputs()))  # compiles
    times = []
    for _ in range(repeats):
        args = jax.block_until_ready(inputs())
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def phase_seconds(config, repeats: int = 5, devices=None) -> dict[str, float]:
    """Median seconds of one iteration's ``rollout``, ``critic``, ``actor`` and ``update`` (all lanes)."""
    seeds = seed_lanes(config.seeds)
    mesh = LaneMesh.for_config(config, len(seeds), devices)
    lanes = config_lanes(config, seeds).pad(mesh.width(len(seeds)))
    driver = make_driver(config, mesh)
    spec = driver.spec
    try:
        driver.compile(lanes)
        state = driver.init(lanes)
        _, traj, ep = driver.rollout(state)
        ls, hp = state.learner, state.hparams

        def rollout():
            return driver.rollout(state)[1].reward

        critic_fn = mesh.jit(jax.vmap(lambda h, s, t: learner.critic_update(
            spec, h, s.critic_params, s.critic_opt_state, t, s.key)[2]), (True, True, True))

        def fresh_state():  # the update may donate its learner state
            return (state.replace(learner=jax.tree.map(jnp.copy, ls)),)

        out = {
            "rollout_s": _median_time(rollout, repeats),
            "critic_s": _median_time(lambda: critic_fn(hp, ls, traj), repeats),
            "update_s": _median_time(lambda s: driver.update(s, traj, ep)[1].critic_loss, repeats, fresh_state),
        }
    finally:
        driver.close()
    out["actor_s"] = max(out["update_s"] - out["critic_s"], 0.0)
    out["iteration_s"] = out["rollout_s"] + out["update_s"]
    out["lanes"] = int(np.asarray(lanes.keys).shape[0])
    return out
