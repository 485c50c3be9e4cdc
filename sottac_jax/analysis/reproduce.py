"""The paper's whole grid: a comparison per environment, its figures, the claims' verdicts.

``reproduce(configs, out_dir)`` runs ``compare.run_comparison`` for every
environment of ``configs[env][method]`` under ``out_dir/<env>`` (complete
runs kept, an unfinished one resumed), then writes ``figure1.png`` (the
paper's Figure 1: training return against env steps, per env),
``figure2.png`` (its Figure 2: wall time per iteration, per env),
``claims.json`` and ``RESULTS.md`` (``sottac_jax.analysis.claims``).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import jax

from sottac_jax.analysis import claims, compare
from sottac_jax.runs import run_folder
from sottac_jax.training.drivers import make_driver
from sottac_jax.training.lanes import config_lanes


def check(configs: dict[str, dict], out_dir: Path):
    for env, by_method in configs.items():
        compare.check_folders(by_method, Path(out_dir) / env)


def policy_dim(config) -> int:
    """The number of policy parameters of ``config`` (one seed)."""
    driver = make_driver(config)
    try:
        shapes = driver.state_shapes(config_lanes(config, [0, 1]))
    finally:
        driver.close()
    return sum(math.prod(x.shape[1:]) for x in jax.tree.leaves(shapes.learner.policy_params))


def reproduce(configs: dict[str, dict], out_dir: str | os.PathLike, progress: bool = True,
              phase_repeats: int = 5) -> list[dict]:
    out_dir = Path(out_dir)
    check(configs, out_dir)
    results, runs = {}, {}
    for env, by_method in configs.items():
        results[env] = compare.run_comparison(by_method, out_dir / env, progress=progress,
                                              phase_repeats=phase_repeats)
        runs[env] = {m: {**compare.load_method(out_dir / env / m),
                         "phases": json.loads((out_dir / env / m / "phases.json").read_text())} for m in by_method}
    dims = {env: policy_dim(next(iter(by_method.values()))) for env, by_method in configs.items()}
    found = claims.evaluate_claims(runs, dims)
    first = next(iter(next(iter(configs.values())).values()))
    budgets = {env: next(iter(m.values())).num_iterations * next(iter(m.values())).batch_size
               for env, m in configs.items()}
    run_folder.write_json(out_dir / "claims.json", {"seeds": list(first.seeds), "budgets": budgets,
                                                     "policy_dims": dims, "claims": found})
    run_folder.write_text(out_dir / "RESULTS.md", claims.results_markdown(found, list(first.seeds), budgets))
    _figures(out_dir, results, runs)
    return found


def _figures(out_dir: Path, results: dict, runs: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(results)
    cols = 2 if len(envs) > 1 else 1
    rows = math.ceil(len(envs) / cols)
    for name, draw in (("figure1.png", lambda ax, env: compare.plot_learning_curves(None, results[env], runs[env],
                                                                                    axes=[ax])),
                       ("figure2.png", lambda ax, env: compare.bars_time(ax, results[env]))):
        fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4.2 * rows), squeeze=False)
        for ax, env in zip(axes.flat, envs):
            draw(ax, env)
        for ax in list(axes.flat)[len(envs):]:
            ax.set_visible(False)
        fig.tight_layout()
        run_folder.save_figure(fig, out_dir / name)
        plt.close(fig)
