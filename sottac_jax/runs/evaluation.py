"""A saved run's policies on fresh episodes: ``python -m experiments.evaluate``.

``evaluate_run(out_dir)`` loads a checkpoint of a run folder (the final one
by default), rebuilds its lanes' drivers and runs ``episodes`` fresh
episodes per lane, sampled and greedy from the same starts. The episodes'
keys are the lane's evaluation key folded with ``EVALUATE_STREAM`` and the
iteration reached, so they are none of the episodes the run itself
evaluated, and the same each time the command runs.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from sottac_jax.runs import run_folder
from sottac_jax.runs.checkpoints import Checkpointer
from sottac_jax.runs.grid import grid_points, group_lane_ids, group_lanes, groups_of
from sottac_jax.runs.run_record import load_run
from sottac_jax.training.drivers import make_driver
from sottac_jax.training.lanes import LaneMesh, pad_lanes, real_lanes

EVALUATE_STREAM = 0x45564C  # "EVL": apart from the run's own evaluation keys


def _stats(x: np.ndarray) -> dict:
    return {"mean": float(np.mean(x)), "std": float(np.std(x)), "min": float(np.min(x)), "max": float(np.max(x))}


class Saved(NamedTuple):
    """A run folder's checkpoint, loaded: what evaluation and videos start from."""

    config: Any
    grid: dict
    points: list
    group: Any
    lanes: Any
    mesh: LaneMesh
    step: int
    state: Any  # the RunState, host arrays
    loop: dict


def load_saved(out_dir: str | os.PathLike, step: int | None = None, devices=None) -> Saved:
    """Checkpoint ``step`` (default the newest) of the run in ``out_dir``.

    ``ValueError`` for a folder without checkpoints, an unknown ``step``, or a
    sweep over static hyperparameters (its programs' states are not all kept).
    """
    out_dir = Path(out_dir)
    config, grid = load_run(out_dir)
    points = grid_points(config, grid)
    groups = groups_of(points)
    if len(groups) > 1:
        raise ValueError(f"{out_dir} is a sweep over static hyperparameters ({len(groups)} programs); "
                         "only the last program's state is checkpointed, so it cannot be evaluated whole")
    checkpointer = Checkpointer(out_dir, keep=1_000_000)  # never deletes: nothing is saved here
    try:
        steps = checkpointer.steps()
        if not steps:
            raise ValueError(f"{out_dir} has no checkpoint to evaluate")
        if step is None:
            step = steps[-1]
        elif step not in steps:
            raise ValueError(f"no checkpoint {step} in {out_dir}; there are: {', '.join(map(str, steps))}")
        mesh = LaneMesh.for_config(config, len(groups[0].points) * len(config.seeds), devices)
        lanes = group_lanes(points, groups[0], list(config.seeds), mesh)
        driver = make_driver(config, mesh)
        try:
            # A checkpoint holds the real lanes, without the padding (``run._Run.save``).
            real = real_lanes(driver.state_shapes(lanes), len(group_lane_ids(groups[0], list(config.seeds))))
            state, loop = checkpointer.restore(step, real)
        finally:
            driver.close()
    finally:
        checkpointer.close()
    return Saved(config, grid, points, groups[0], lanes, mesh, step, state, loop)


def evaluate_run(out_dir: str | os.PathLike, step: int | None = None, episodes: int = 100, devices=None,
                 stream: int | None = EVALUATE_STREAM) -> dict:
    """Evaluate checkpoint ``step`` (default the newest) of the run in ``out_dir``.

    ``stream`` is folded into each lane's evaluation key; ``None`` keeps the
    key itself, so the final checkpoint with ``final_eval_episodes`` episodes
    repeats the run's own final evaluation.

    Returns (and writes as ``evaluation.json``) per lane: its point's swept
    values, seed, and the mean, std, min and max return of ``episodes``
    sampled and ``episodes`` greedy episodes. ``ValueError`` as ``load_saved``.
    """
    out_dir = Path(out_dir)
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    saved = load_saved(out_dir, step, devices)
    config, grid, points, group, step, loop = saved.config, saved.grid, saved.points, saved.group, saved.step, saved.loop
    seeds = list(config.seeds)
    state = saved.state
    if stream is not None:
        keys = jax.vmap(lambda k: jax.random.fold_in(k, stream))(state.learner.eval_key)
        state = state.replace(learner=state.learner.replace(eval_key=np.asarray(keys)))
    driver = make_driver(config, saved.mesh)
    try:
        state = driver.restore(saved.lanes, pad_lanes(state, saved.lanes.keys.shape[0]))
        returns = np.asarray(driver.episode_returns(state, episodes))
    finally:
        driver.close()
    iteration = int(np.asarray(state.learner.iteration).reshape(-1)[0])
    env_steps = int(np.asarray(state.learner.env_steps).reshape(-1)[0])
    lanes_out = []
    for lane, (p, s) in enumerate(group_lane_ids(group, seeds)):
        lanes_out.append({**points[p].values, "seed": s, "sampled": _stats(returns[lane, :episodes]),
                          "greedy": _stats(returns[lane, episodes:])})
    result = {"run": str(out_dir), "env": config.env, "method": config.method, "checkpoint": step,
              "iteration": iteration, "env_steps_per_seed": env_steps, "episodes": episodes,
              "complete": bool(loop.get("groups")) and all(g["done"] for g in loop["groups"]),
              "swept": list(grid), "lanes": lanes_out}
    run_folder.write_json(out_dir / "evaluation.json", result)
    return result
