"""Learning curves kept with a run record, and drawn on the results pages.

A run folder's ``metrics.csv`` has a row per seed per iteration (about a
megabyte at 1 M steps); a run record keeps of it ``curve.csv`` (``COLUMNS``):
per seed, at each periodic evaluation, the env steps, the run's wall-clock
seconds there (``timing.csv``'s end of that chunk: every seed's lanes run
together, so one clock for all; it goes on across a resume), the training
episodes' return and the evaluation's, sampled and greedy. A results page draws
its records' curves against env steps and against wall-clock: per method the
mean over seeds and its 95 % percentile-bootstrap band (scipy's).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from sottac_jax import stats
from sottac_jax.runs import run_folder

CURVE_FILE = "curve.csv"
COLUMNS = ("seed", "env_steps", "wall_s", "train_return", "eval_return", "eval_greedy_return")


class Curve(NamedTuple):
    """One record's evaluations, the points every seed has (``n``)."""

    seeds: tuple[int, ...]
    env_steps: np.ndarray  # [n] env steps per seed
    wall_s: np.ndarray  # [n] the run's wall-clock seconds, all seeds together
    eval_return: np.ndarray  # [seeds, n] the evaluation's return, sampled actions


def curve_rows(folder) -> list[dict]:
    """``curve.csv``'s rows of a run folder (``metrics.csv`` and ``timing.csv``): one per seed per
    periodic evaluation, in the seeds' and the evaluations' order; ``ValueError`` where the folder
    lacks either file or an evaluation's chunk has no timing row."""
    folder = Path(folder)
    missing = [n for n in ("metrics.csv", "timing.csv") if not (folder / n).is_file()]
    if missing:
        raise ValueError(f"{folder}: no {' or '.join(missing)}: not a train run folder")
    wall = {int(t["env_steps"]): t["wall_s"] for t in run_folder.read_csv_numbers(folder / "timing.csv")}
    out = []
    for r in run_folder.read_csv_numbers(folder / "metrics.csv"):
        if r["eval_return"] is None:
            continue
        steps = int(r["env_steps"])
        if steps not in wall:
            raise ValueError(f"{folder}: the evaluation at {steps:,} env steps has no timing.csv row")
        out.append({"seed": int(r["seed"]), "env_steps": steps, "wall_s": wall[steps], "train_return": r["mean_return"],
                    "eval_return": r["eval_return"], "eval_greedy_return": r["eval_greedy_return"]})
    return out


def write_curve(record, rows: list[dict]) -> Path:
    """``record/curve.csv`` of ``curve_rows``' ``rows``."""
    path = Path(record) / CURVE_FILE
    run_folder.write_text(path, run_folder.csv_text(COLUMNS, rows))
    return path


def read_curve(record) -> Curve | None:
    """A record's ``curve.csv`` (``None`` where it has none: records kept before curves were);
    cut to the evaluations every seed has."""
    path = Path(record) / CURVE_FILE
    if not path.is_file():
        return None
    rows = run_folder.read_csv_numbers(path)
    seeds = tuple(dict.fromkeys(int(r["seed"]) for r in rows))
    own = [[r for r in rows if r["seed"] == s] for s in seeds]
    n = min((len(o) for o in own), default=0)
    first = own[0][:n] if own else []
    return Curve(seeds, np.array([int(r["env_steps"]) for r in first]), np.array([r["wall_s"] for r in first]),
                 np.array([[r["eval_return"] for r in o[:n]] for o in own]).reshape(len(seeds), n))


def mean_band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds (axis 0) and its 95 % percentile-bootstrap band, per point."""
    from scipy import stats as sps  # heavy: imported where a band is drawn, as in sottac_jax.stats

    mean = values.mean(0)
    if values.shape[0] < 2:
        return mean, mean, mean
    res = sps.bootstrap((values,), np.mean, axis=0, confidence_level=stats.CONFIDENCE, n_resamples=2000,
                        method="percentile", rng=np.random.default_rng(stats.BOOTSTRAP_SEED))
    low = np.where(np.isfinite(res.confidence_interval.low), res.confidence_interval.low, mean)
    high = np.where(np.isfinite(res.confidence_interval.high), res.confidence_interval.high, mean)
    return mean, low, high


def plot_curves(path, curves: list[tuple[str, Curve]], title: str):
    """Each ``(method, curve)``'s evaluation return against env steps (left) and against the run's
    wall-clock (right): the mean over its seeds with a 95 % bootstrap band."""
    # matplotlib is imported where a figure is drawn: it is heavy, and a run imports this package.
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sottac_jax.analysis.compare import COLOURS

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for method, c in curves:
        mean, low, high = mean_band(c.eval_return)
        for ax, x in zip(axes, (c.env_steps, c.wall_s / 60)):
            ax.plot(x, mean, color=COLOURS.get(method), label=f"{method} ({len(c.seeds)} seeds)")
            ax.fill_between(x, low, high, color=COLOURS.get(method), alpha=0.2)
    axes[0].set_xlabel("environment steps per seed")
    axes[1].set_xlabel("the run's wall-clock minutes (all seeds together)")
    axes[0].set_ylabel("evaluation return (sampled actions)")
    axes[0].xaxis.set_major_formatter(matplotlib.ticker.EngFormatter())  # 100 k, 1 M: plain digits overlap
    axes[0].set_title(title, loc="left", fontsize=10)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    run_folder.save_figure(fig, Path(path))
    plt.close(fig)
