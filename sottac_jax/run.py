"""The host loop: lanes = hyperparameter points × seeds, chunks, evaluation, files.

``run_sweep(config, grid, out_dir)`` runs every point of the product
``grid`` (hyperparameter name -> values) for every seed of ``config``; the
points that differ only in traced hyperparameters (``learner.TRACED``) are
lanes of one program, a grid over a static one runs one program per static
value, inside the same call. ``run_experiment(config, out_dir)`` is a sweep
of one point and writes ``python -m experiments.train``'s files.

Between chunks the host evaluates, reports progress and checks that the
parameters are finite. Files are written into a temporary folder beside
``out_dir`` and renamed into place at the end, so an interrupted run leaves
nothing half-written; a run that diverges leaves its files with a ``status``
that says so.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from sottac_jax import envs
from sottac_jax.config import TrainConfig
from sottac_jax.drivers import LaneMesh, Lanes, make_driver, seed_keys
from sottac_jax.episodes import EvalMetrics
from sottac_jax.learner import TRACED, HParams, IterationMetrics, stack_hparams

# The metrics.csv columns, from the metrics types (``finite`` is a check, not a column).
EVAL_COLUMNS = {"stochastic_return": "eval_return", "greedy_return": "eval_greedy_return"}
ITERATION_COLUMNS = tuple(f for f in IterationMetrics._fields if f != "finite")
METRIC_COLUMNS = ("seed", "iteration") + ITERATION_COLUMNS + tuple(EVAL_COLUMNS[f] for f in EvalMetrics._fields)
TIMING_COLUMNS = ("chunk", "env_steps", "chunk_s", "eval_s", "wall_s")
# A sweep's metrics.csv names each swept hyperparameter's column with this prefix
# (``hp_actor_lr``), apart from the metrics (``actor_lr`` is the schedule's value).
HP_PREFIX = "hp_"


class NonFiniteError(RuntimeError):
    """Parameters of some lane became non-finite."""


def seed_lanes(seeds) -> list[int]:
    """The seeds a one-device run computes: the seeds, or one seed twice (``LaneMesh.width``)."""
    seeds = list(seeds)
    return seeds if len(seeds) > 1 else seeds * 2


@dataclasses.dataclass(frozen=True)
class Point:
    """One hyperparameter point: the swept values and the full config they give."""

    values: dict
    config: TrainConfig


def grid_points(config: TrainConfig, grid: dict[str, tuple]) -> list[Point]:
    """Every point of the product ``grid`` applied to ``config`` (validated), in grid order."""
    names = list(grid)
    points = []
    for combo in itertools.product(*(grid[n] for n in names)):
        values = dict(zip(names, combo))
        points.append(Point(values=values, config=config.replace(**values).validate()))
    return points


def _static_key(config: TrainConfig) -> tuple:
    return tuple((k, v) for k, v in config.to_dict().items() if k not in TRACED)


def first_crossing(steps: np.ndarray, values: np.ndarray, threshold: float | None):
    """The first of ``steps`` where ``values >= threshold`` (``None`` if never or no threshold)."""
    if threshold is None:
        return None
    hit = np.nonzero(np.asarray(values) >= threshold)[0]
    return int(np.asarray(steps)[hit[0]]) if hit.size else None


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, str):
        return value
    if isinstance(value, (tuple, list)):  # network widths, as --grid takes them
        return "/".join(str(int(v)) for v in value)
    return repr(float(value))


@dataclasses.dataclass
class _Log:
    """Host-side accumulation of per-lane, per-iteration metrics."""

    rows: list = dataclasses.field(default_factory=list)
    timing: list = dataclasses.field(default_factory=list)
    env_steps: int = 0  # summed over the lanes that ran


def _rows(seed: int, chunk: int, k: int, lane: int, metrics: IterationMetrics, ev: EvalMetrics | None,
          upto: int | None = None, extra: dict | None = None) -> list[dict]:
    """A lane's rows of one chunk (its first ``upto`` iterations when given); the
    evaluation after the chunk goes on the chunk's last row."""
    out = []
    for j in range(k if upto is None else upto):
        row = {"seed": seed, "iteration": chunk * k + j, **(extra or {})}
        for name in ITERATION_COLUMNS:
            x = np.asarray(getattr(metrics, name))[lane, j]
            row[name] = bool(x) if x.dtype == bool else (int(x) if np.issubdtype(x.dtype, np.integer) else float(x))
        for field, column in EVAL_COLUMNS.items():
            row[column] = float(np.asarray(getattr(ev, field))[lane]) if (ev is not None and j == k - 1) else None
        out.append(row)
    return out


def summarize_seeds(rows: list[dict], seeds, final: dict | None, threshold) -> list[dict]:
    """Per seed: ``final_return`` / ``final_greedy_return`` (the fresh episodes of the final
    evaluation, ``final[seed] = (sampled, greedy)``), ``steps_to_threshold`` (the first
    periodic evaluation at or above the threshold, at its env steps),
    ``train_steps_to_threshold`` (the same on the training episodes' return),
    ``final_train_return`` and ``rejected_fraction``."""
    out = []
    for seed in seeds:
        own = [r for r in rows if r["seed"] == seed]
        steps = np.array([r["env_steps"] for r in own])
        train = np.array([r["mean_return"] for r in own])
        ev_rows = [r for r in own if r["eval_return"] is not None]
        fin = final.get(seed) if final else None
        out.append(
            {
                "seed": seed,
                "final_return": None if fin is None else float(fin[0]),
                "final_greedy_return": None if fin is None else float(fin[1]),
                "final_train_return": _nan_to_none(float(train[-1])) if train.size else None,
                "steps_to_threshold": first_crossing([r["env_steps"] for r in ev_rows],
                                                     [r["eval_return"] for r in ev_rows], threshold),
                "train_steps_to_threshold": first_crossing(steps, train, threshold),
                "rejected_fraction": float(np.mean([r["rejected"] for r in own])) if own else None,
            }
        )
    return out


def mean_curve_steps_to_threshold(rows: list[dict], seeds, threshold):
    """Where the mean over seeds of the training return first reaches the threshold."""
    curves = [[(r["env_steps"], r["mean_return"]) for r in rows if r["seed"] == s] for s in seeds]
    n = min(len(c) for c in curves) if curves else 0
    if not n:
        return None
    steps = np.array([c[0] for c in curves[0][:n]])
    mean = np.mean([[v for _, v in c[:n]] for c in curves], axis=0)
    return first_crossing(steps, mean, threshold)


def final_stats(values) -> dict:
    """Mean, std (ddof 0), median, IQM (the 25 %-trimmed mean) and worst of a point's final returns."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None], float)
    if not x.size:
        return {"mean": None, "std": None, "median": None, "iqm": None, "worst": None}
    return {"mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x)),
            "iqm": float(stats.trim_mean(x, 0.25)), "worst": float(x.min())}


def _nan_to_none(x):
    return None if (isinstance(x, float) and not math.isfinite(x)) else x


@dataclasses.dataclass
class _Group:
    """The points of one static configuration, run as the lanes of one program."""

    config: TrainConfig
    points: list[int]  # indices into the point list


def _groups(points: list[Point]) -> list[_Group]:
    groups: dict[tuple, _Group] = {}
    for i, p in enumerate(points):
        groups.setdefault(_static_key(p.config), _Group(config=p.config, points=[]))
        groups[_static_key(p.config)].points.append(i)
    return list(groups.values())


def _run_group(group: _Group, points: list[Point], seeds: list[int], mesh: LaneMesh, log: _Log,
               stop_on_nonfinite: bool, bar, progress_fn, swept: list[str]):
    """Run one group's lanes to the budget; returns ``(final, failures, compile_s, train_s)``.

    ``final[(point, seed)] = (sampled, greedy)``; ``failures[(point, seed)]`` says where
    a lane became non-finite.
    """
    config = group.config
    lane_ids = [(p, s) for p in group.points for s in seeds]
    n_real = len(lane_ids)
    hp = stack_hparams([HParams.from_config(points[p].config) for p, _ in lane_ids])
    lanes = Lanes(seed_keys([s for _, s in lane_ids]), hp).pad(mesh.width(n_real))
    driver = make_driver(config, mesh)
    try:
        compile_s = driver.compile(lanes)
        start = time.perf_counter()
        state = driver.init(lanes)
        k = config.iterations_per_chunk
        failures: dict[tuple, str] = {}
        alive = np.ones((n_real,), bool)
        extras = [{HP_PREFIX + name: points[p].values[name] for name in swept} for p, _ in lane_ids]
        train_s = 0.0
        last_ev = None
        for chunk in range(config.num_chunks):
            t0 = time.perf_counter()
            state, metrics = driver.chunk(state)
            metrics = jax.tree.map(lambda x: np.asarray(x)[:n_real], metrics)
            t1 = time.perf_counter()
            train_s += t1 - t0
            bad = ~metrics.finite & alive[:, None]
            newly = np.flatnonzero(bad.any(axis=1))
            for lane in newly:
                j = int(np.flatnonzero(bad[lane])[0])
                p, s = lane_ids[lane]
                failures[(p, s)] = f"parameters became non-finite: seed {s}, iteration {chunk * k + j}"
                log.rows.extend(_rows(s, chunk, k, lane, metrics, None, upto=j + 1, extra=extras[lane]))
            alive[newly] = False
            if newly.size and (stop_on_nonfinite or not alive.any()):
                for lane in np.flatnonzero(alive):
                    log.rows.extend(_rows(lane_ids[lane][1], chunk, k, lane, metrics, None, extra=extras[lane]))
                break
            ev = None
            if (chunk + 1) % config.eval_every == 0 or chunk == config.num_chunks - 1:
                ev = jax.tree.map(lambda x: np.asarray(x)[:n_real], driver.evaluate(state, config.eval_episodes))
                last_ev = ev
            t2 = time.perf_counter()
            log.env_steps += int(alive.sum()) * config.batch_size * k
            for lane in np.flatnonzero(alive):
                log.rows.extend(_rows(lane_ids[lane][1], chunk, k, lane, metrics, ev, extra=extras[lane]))
            steps_now = int(metrics.env_steps[0, -1])
            log.timing.append({"chunk": chunk, "env_steps": steps_now, "chunk_s": t1 - t0, "eval_s": t2 - t1,
                               "wall_s": t2 - start})
            if bar is not None:
                bar.update(n_real * config.batch_size * k)
                post = {"return": f"{metrics.mean_return[alive, -1].mean():.1f}"}
                if last_ev is not None:
                    post["eval"] = f"{last_ev.stochastic_return[alive].mean():.1f}"
                bar.set_postfix(post)
            if progress_fn is not None:
                progress_fn(steps_now, {"train/mean_return": metrics.mean_return[:, -1]})
        final = {}
        if alive.any() and not (failures and stop_on_nonfinite):
            ev = jax.tree.map(lambda x: np.asarray(x)[:n_real], driver.evaluate(state, config.final_eval_episodes))
            for lane in np.flatnonzero(alive):
                final[lane_ids[lane]] = (float(ev.stochastic_return[lane]), float(ev.greedy_return[lane]))
        return final, failures, compile_s, train_s, time.perf_counter() - start
    finally:
        driver.close()


def _check_out(out_dir: Path):
    if out_dir.exists():
        raise ValueError(f"output folder {out_dir} already exists; choose a new --out")


def run_sweep(
    config: TrainConfig,
    grid: dict[str, tuple],
    out_dir: str | os.PathLike,
    progress: bool = True,
    progress_fn: Callable[[int, dict[str, Any]], None] | None = None,
    devices=None,
) -> dict[str, Any]:
    """Train every point of ``grid`` × every seed of ``config``; write ``out_dir``.

    With an empty ``grid`` this is one run, written as ``experiments.train``
    writes it (``run_experiment``); otherwise the sweep's files
    (``sweep.csv``, ``sweep.png`` and the swept values as ``metrics.csv``
    columns). Raises ``ValueError`` for a bad config or grid or an existing
    ``out_dir`` before anything is compiled or written; ``NonFiniteError``
    (after writing the files, marked ``"status": "nonfinite"``) when a single
    run's parameters diverge. In a sweep a diverging lane is dropped from
    then on and its point marked, while the others go on.
    """
    config.validate()
    out_dir = Path(out_dir)
    _check_out(out_dir)
    from sottac_jax.sweep import validate_grid

    grid = validate_grid(config, grid)
    points = grid_points(config, grid)
    swept = list(grid)
    seeds = list(config.seeds)
    threshold = envs.get_spec(config.env).return_threshold
    mesh = LaneMesh(devices)
    log = _Log()
    groups = _groups(points)
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(len(g.points) * len(seeds) * g.config.num_iterations * g.config.batch_size for g in groups)
        bar = tqdm(total=total, unit="step", unit_scale=True, desc=config.method)
    final, failures, compile_s, train_s, wall_s = {}, {}, 0.0, 0.0, 0.0
    try:
        for group in groups:
            f, fail, c, t, w = _run_group(group, points, seeds, mesh, log, stop_on_nonfinite=not swept, bar=bar,
                                       progress_fn=progress_fn, swept=swept)
            final.update(f)
            failures.update(fail)
            compile_s += c
            train_s += t
            wall_s += w
    finally:
        if bar is not None:
            bar.close()
    lanes = len(points) * len(seeds)
    run_steps = log.env_steps
    common = {
        "compile_s": compile_s,
        "wall_s": wall_s,
        "train_s": train_s,
        "env_steps_per_s": run_steps / max(wall_s, 1e-9),
        "train_env_steps_per_s": run_steps / max(train_s, 1e-9),
        "lanes": lanes,
        "devices": mesh.num_devices,
        "jax_version": jax.__version__,
        "device": str(mesh.devices[0]),
    }
    if not swept:
        summary = _run_summary(config, seeds, log, final.copy(), failures, threshold, common)
        failure = next(iter(failures.values()), None)
        _write_run(out_dir, config, log, summary, threshold)
        if failure is not None:
            raise NonFiniteError(f"{failure}; files in {out_dir} are marked status=nonfinite")
        return summary
    from sottac_jax import sweep

    summary = sweep.sweep_summary(config, grid, points, seeds, log.rows, final, failures, threshold, common)
    sweep.write_sweep(out_dir, config, grid, points, seeds, log, summary, threshold)
    return summary


def run_experiment(config: TrainConfig, out_dir: str | os.PathLike, progress: bool = True,
                   progress_fn: Callable[[int, dict[str, Any]], None] | None = None, devices=None) -> dict[str, Any]:
    """Train every seed of ``config`` together and write ``out_dir`` (a sweep of one point).

    Writes ``config.json``, ``metrics.csv`` (a row per seed per iteration),
    ``timing.csv`` (wall time per chunk), ``summary.json`` and
    ``learning_curve.png``.
    """
    return run_sweep(config, {}, out_dir, progress=progress, progress_fn=progress_fn, devices=devices)


def _run_summary(config, seeds, log, final, failures, threshold, common) -> dict:
    by_seed = {s: v for (p, s), v in final.items()}
    per_seed = summarize_seeds(log.rows, seeds, by_seed if by_seed else None, threshold)
    stats = final_stats([s["final_return"] for s in per_seed])
    failure = next(iter(failures.values()), None)
    steps = [r["env_steps"] for r in log.rows]
    return {
        "status": "ok" if failure is None else "nonfinite",
        "error": failure,
        "env": config.env,
        "method": config.method,
        "return_threshold": threshold,
        "seeds": per_seed,
        "mean_final_return": stats["mean"],
        "std_final_return": stats["std"],
        "mean_curve_steps_to_threshold": mean_curve_steps_to_threshold(log.rows, seeds, threshold),
        "env_steps_per_seed": int(max(steps)) if steps else 0,
        "budget_steps": config.num_iterations * config.batch_size,
        **common,
    }


def plot_learning_curve(path: Path, title: str, rows: list[dict], seeds, threshold):
    """Mean ± std over seeds of the training return, and the periodic evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [[r for r in rows if r["seed"] == s] for s in seeds]
    n = min(len(c) for c in curves)
    steps = np.array([r["env_steps"] for r in curves[0][:n]])
    train = np.array([[r["mean_return"] for r in c[:n]] for c in curves])
    fig, ax = plt.subplots(figsize=(7, 4.2))
    if n:
        mean, std = train.mean(0), train.std(0)
        ax.plot(steps, mean, label="training episodes")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        ev = [[r["eval_return"] for r in c[:n] if r["eval_return"] is not None] for c in curves]
        m = min(len(e) for e in ev)
        if m:
            ev_steps = [r["env_steps"] for r in curves[0][:n] if r["eval_return"] is not None][:m]
            ev = np.array([e[:m] for e in ev])
            ax.errorbar(ev_steps, ev.mean(0), yerr=ev.std(0), fmt="o", ms=3, capsize=2,
                        label="evaluation (stochastic)")
    if threshold is not None:
        ax.axhline(threshold, color="grey", ls="--", lw=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("environment steps per seed")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_metrics(path: Path, rows: list[dict], extra_columns=()):
    columns = list(METRIC_COLUMNS) + list(extra_columns)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_fmt(row.get(c)) for c in columns])


def write_timing(path: Path, timing: list[dict]):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(TIMING_COLUMNS))
        writer.writeheader()
        writer.writerows(timing)


def atomic_folder(out_dir: Path, write: Callable[[Path], None]):
    """Write into a temporary folder beside ``out_dir``, then rename it into place."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    try:
        write(tmp)
        os.rename(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _write_run(out_dir: Path, config: TrainConfig, log: _Log, summary: dict, threshold):
    def write(tmp: Path):
        (tmp / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
        write_metrics(tmp / "metrics.csv", log.rows)
        write_timing(tmp / "timing.csv", log.timing)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        title = f"{config.env} / {config.method}: mean ± std over {len(config.seeds)} seeds"
        plot_learning_curve(tmp / "learning_curve.png", title, log.rows, list(config.seeds), threshold)

    atomic_folder(out_dir, write)
