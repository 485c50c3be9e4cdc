"""The host loop: compile, run chunks over all seeds at once, evaluate, write.

``run_experiment(config, out_dir)`` is what ``python -m experiments.train``
calls. All seeds of a run are lanes of one ``jit(vmap(...))``; between
chunks the host evaluates, reports progress and checks that the parameters
are finite. Results are written into a temporary folder beside ``out_dir``
and renamed into place at the end, so an interrupted run leaves nothing
half-written; a run that diverges leaves its files with a ``status`` that
says so.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax import envs
from sottac_jax.config import TrainConfig
from sottac_jax.train import EvalMetrics, IterationMetrics, TrainState, make_train

METRIC_COLUMNS = (
    "seed",
    "iteration",
    "env_steps",
    "mean_return",
    "eval_return",
    "eval_greedy_return",
    "episode_length",
    "episodes",
    "critic_loss",
    "grad_norm",
    "step_norm",
    "rejected",
    "cg_iterations",
    "cg_residual",
    "curvature",
    "entropy",
    "actor_lr",
)


class NonFiniteError(RuntimeError):
    """Parameters of some seed became non-finite."""


class Driver(Protocol):
    """What the host loop needs of an environment family (all seeds at once)."""

    def compile(self, keys) -> float:
        """Compile everything; return the seconds it took."""

    def init(self, keys) -> TrainState: ...

    def chunk(self, state: TrainState) -> tuple[TrainState, IterationMetrics]: ...

    def evaluate(self, state: TrainState, num_episodes: int) -> EvalMetrics: ...


class JaxDriver:
    """Environments stepped inside the jitted scan (gymnax, brax/MJX)."""

    def __init__(self, config: TrainConfig, env):
        self.config = config
        self.trainer = make_train(config, env)
        # Seeds initialise one after another (lax.map, not vmap): on jaxlib 0.10 the
        # orthogonal initialisers' batched QRs run side by side and can deadlock
        # XLA:CPU's intra-op thread pool (every worker waits in ParallelBatchMap).
        self._init = jax.jit(lambda keys: jax.lax.map(self.trainer.init, keys))
        self._chunk = jax.jit(jax.vmap(self.trainer.train_chunk), donate_argnums=0)
        self._eval = {}

    def _eval_fn(self, num_episodes: int):
        if num_episodes not in self._eval:
            fn = jax.vmap(lambda s: self.trainer.evaluate(s, num_episodes))
            self._eval[num_episodes] = jax.jit(fn)
        return self._eval[num_episodes]

    def compile(self, keys) -> float:
        start = time.perf_counter()
        shapes = jax.eval_shape(self._init, keys)
        self._init = self._init.lower(keys).compile()
        self._chunk = self._chunk.lower(shapes).compile()
        for n in {self.config.eval_episodes, self.config.final_eval_episodes}:
            self._eval[n] = self._eval_fn(n).lower(shapes).compile()
        return time.perf_counter() - start

    def init(self, keys):
        return self._init(keys)

    def chunk(self, state):
        return self._chunk(state)

    def evaluate(self, state, num_episodes):
        return self._eval_fn(num_episodes)(state)


def make_driver(config: TrainConfig) -> Driver:
    spec = envs.get_spec(config.env)
    env = spec.make()
    if spec.host:
        from sottac_jax.envs.host import HostDriver

        return HostDriver(config, env)
    return JaxDriver(config, env)


def seed_keys(seeds) -> jax.Array:
    """``[S, 2]`` raw PRNG keys, one per run seed."""
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, dtype=jnp.uint32))


def seed_lanes(seeds) -> list[int]:
    """The vmap lanes that run ``seeds``: the seeds, or one seed twice.

    A vmap of width 1 is not bit-identical to a lane of a wider one on XLA:CPU:
    the algebraic simplifier drops the size-1 batch dimension, and the
    unbatched dot that contracts over the samples (``xᵀw`` in every gradient)
    then sums in another order (measured: 1e-7 relative on the first actor
    gradient, growing through training). Widths >= 2 agree lane for lane, so
    a lone seed runs beside a copy of itself and the copy is dropped.
    """
    seeds = list(seeds)
    return seeds if len(seeds) > 1 else seeds * 2


def _first_crossing(steps: np.ndarray, values: np.ndarray, threshold: float | None):
    if threshold is None:
        return None
    hit = np.nonzero(values >= threshold)[0]
    return int(steps[hit[0]]) if hit.size else None


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return repr(float(value))


def _plot(path: Path, config: TrainConfig, steps, train_returns, eval_steps, eval_returns, threshold):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    mean, std = train_returns.mean(0), train_returns.std(0)
    ax.plot(steps, mean, label="training episodes")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    if eval_returns.size:
        em, es = eval_returns.mean(0), eval_returns.std(0)
        ax.errorbar(eval_steps, em, yerr=es, fmt="o", ms=3, capsize=2, label="evaluation (stochastic)")
    if threshold is not None:
        ax.axhline(threshold, color="grey", ls="--", lw=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("environment steps per seed")
    ax.set_ylabel("return")
    ax.set_title(f"{config.env} / {config.method}: mean ± std over {len(config.seeds)} seeds")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclasses.dataclass
class _Log:
    """Host-side accumulation of per-seed, per-iteration metrics."""

    rows: list = dataclasses.field(default_factory=list)
    timing: list = dataclasses.field(default_factory=list)
    eval_steps: list = dataclasses.field(default_factory=list)
    eval_returns: list = dataclasses.field(default_factory=list)


def run_experiment(
    config: TrainConfig,
    out_dir: str | os.PathLike,
    progress: bool = True,
    progress_fn: Callable[[int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Train every seed of ``config`` together and write ``out_dir``.

    Writes ``config.json``, ``metrics.csv`` (a row per seed per iteration),
    ``timing.csv`` (wall time per chunk), ``summary.json`` and
    ``learning_curve.png``. Raises ``ValueError`` for a bad config or an
    existing ``out_dir`` before anything is compiled or written, and
    ``NonFiniteError`` (after writing the files, marked ``"status":
    "nonfinite"``) when parameters diverge.
    """
    config.validate()
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise ValueError(f"output folder {out_dir} already exists; choose a new --out")
    spec = envs.get_spec(config.env)
    threshold = spec.return_threshold
    seeds = list(config.seeds)

    driver = make_driver(config)
    keys = seed_keys(seed_lanes(seeds))
    n_seeds = len(seeds)
    compile_s = driver.compile(keys)

    log = _Log()
    start = time.perf_counter()
    train_s = 0.0
    failure = None
    state = driver.init(keys)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.num_iterations * config.batch_size, unit="step", unit_scale=True, desc=config.method)
    for chunk in range(config.num_chunks):
        t0 = time.perf_counter()
        state, metrics = driver.chunk(state)
        metrics = jax.tree.map(lambda x: np.asarray(x)[:n_seeds], metrics)
        t1 = time.perf_counter()
        train_s += t1 - t0
        bad = ~metrics.finite
        if bad.any():
            s_idx, k_idx = np.argwhere(bad)[0]
            iteration = chunk * config.iterations_per_chunk + int(k_idx)
            failure = f"parameters became non-finite: seed {seeds[s_idx]}, iteration {iteration}"
            _record(log, config, seeds, chunk, metrics, None, upto=int(np.argwhere(bad)[:, 1].min()) + 1)
            break
        ev = None
        if (chunk + 1) % config.eval_every == 0 or chunk == config.num_chunks - 1:
            ev = jax.tree.map(lambda x: np.asarray(x)[:n_seeds], driver.evaluate(state, config.eval_episodes))
        t2 = time.perf_counter()
        _record(log, config, seeds, chunk, metrics, ev)
        steps_now = int(metrics.env_steps[0, -1])
        log.timing.append(
            {"chunk": chunk, "env_steps": steps_now, "chunk_s": t1 - t0, "eval_s": t2 - t1, "wall_s": t2 - start}
        )
        if bar is not None:
            bar.update(steps_now - bar.n)
            rate = len(seeds) * steps_now / max(time.perf_counter() - start, 1e-9)
            post = {"steps/s": f"{rate:,.0f}", "return": f"{metrics.mean_return[:, -1].mean():.1f}"}
            if ev is not None:
                post["eval"] = f"{ev.stochastic_return.mean():.1f}"
            bar.set_postfix(post)
        if progress_fn is not None:
            progress_fn(steps_now, {"train/mean_return": metrics.mean_return[:, -1]})
    if bar is not None:
        bar.close()

    final = None
    if failure is None:
        final = jax.tree.map(lambda x: np.asarray(x)[:n_seeds], driver.evaluate(state, config.final_eval_episodes))
    wall_s = time.perf_counter() - start
    total_steps = int(log.rows[-1]["env_steps"]) if log.rows else 0
    summary = _summary(config, seeds, log, final, threshold, failure, compile_s, wall_s, train_s, total_steps)
    _write(out_dir, config, log, summary, threshold)
    if failure is not None:
        raise NonFiniteError(f"{failure}; files in {out_dir} are marked status=nonfinite")
    return summary


def _record(log: _Log, config: TrainConfig, seeds, chunk: int, metrics: IterationMetrics,
            ev: EvalMetrics | None, upto: int | None = None):
    """Append the chunk's rows (its first ``upto`` iterations when given)."""
    k = config.iterations_per_chunk
    for s_idx, seed in enumerate(seeds):
        for j in range(k if upto is None else upto):
            last = j == k - 1
            row = {
                "seed": seed,
                "iteration": chunk * k + j,
                "env_steps": int(metrics.env_steps[s_idx, j]),
                "mean_return": float(metrics.mean_return[s_idx, j]),
                "eval_return": float(ev.stochastic_return[s_idx]) if (ev is not None and last) else None,
                "eval_greedy_return": float(ev.greedy_return[s_idx]) if (ev is not None and last) else None,
                "episode_length": float(metrics.episode_length[s_idx, j]),
                "episodes": int(metrics.episodes[s_idx, j]),
                "critic_loss": float(metrics.critic_loss[s_idx, j]),
                "grad_norm": float(metrics.grad_norm[s_idx, j]),
                "step_norm": float(metrics.step_norm[s_idx, j]),
                "rejected": bool(metrics.rejected[s_idx, j]),
                "cg_iterations": int(metrics.cg_iterations[s_idx, j]),
                "cg_residual": float(metrics.cg_residual[s_idx, j]),
                "curvature": float(metrics.curvature[s_idx, j]),
                "entropy": float(metrics.entropy[s_idx, j]),
                "actor_lr": float(metrics.actor_lr[s_idx, j]),
            }
            log.rows.append(row)
    if ev is not None:
        log.eval_steps.append(int(metrics.env_steps[0, -1]))
        log.eval_returns.append(np.asarray(ev.stochastic_return, float))


def _summary(config, seeds, log, final, threshold, failure, compile_s, wall_s, train_s, total_steps):
    per_seed = []
    train_curves = []
    steps_axis = None
    for s_idx, seed in enumerate(seeds):
        rows = [r for r in log.rows if r["seed"] == seed]
        steps = np.array([r["env_steps"] for r in rows])
        train = np.array([r["mean_return"] for r in rows])
        ev_rows = [r for r in rows if r["eval_return"] is not None]
        ev_steps = np.array([r["env_steps"] for r in ev_rows])
        ev_vals = np.array([r["eval_return"] for r in ev_rows])
        train_curves.append(train)
        steps_axis = steps if steps_axis is None or len(steps) < len(steps_axis) else steps_axis
        per_seed.append(
            {
                "seed": seed,
                "final_return": float(final.stochastic_return[s_idx]) if final is not None else None,
                "final_greedy_return": float(final.greedy_return[s_idx]) if final is not None else None,
                "final_train_return": _nan_to_none(float(train[-1])) if train.size else None,
                "steps_to_threshold": _first_crossing(ev_steps, ev_vals, threshold),
                "train_steps_to_threshold": _first_crossing(steps, train, threshold),
                "rejected_fraction": float(np.mean([r["rejected"] for r in rows])) if rows else None,
            }
        )
    n = min(len(c) for c in train_curves) if train_curves else 0
    mean_curve = np.mean([c[:n] for c in train_curves], axis=0) if n else np.array([])
    steady = max(wall_s, 1e-9)
    return {
        "status": "ok" if failure is None else "nonfinite",
        "error": failure,
        "env": config.env,
        "method": config.method,
        "return_threshold": threshold,
        "seeds": per_seed,
        "mean_final_return": _mean_or_none([s["final_return"] for s in per_seed]),
        "std_final_return": _std_or_none([s["final_return"] for s in per_seed]),
        "mean_curve_steps_to_threshold": _first_crossing(steps_axis[:n], mean_curve, threshold) if n else None,
        "env_steps_per_seed": total_steps,
        "compile_s": compile_s,
        "wall_s": wall_s,
        "train_s": train_s,
        "env_steps_per_s": len(seeds) * total_steps / steady,
        "train_env_steps_per_s": len(seeds) * total_steps / max(train_s, 1e-9),
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0]),
    }


def _mean_or_none(values):
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _std_or_none(values):
    values = [v for v in values if v is not None]
    return float(np.std(values)) if values else None


def _write(out_dir: Path, config: TrainConfig, log: _Log, summary: dict, threshold):
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    try:
        (tmp / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
        with open(tmp / "metrics.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(METRIC_COLUMNS)
            for row in log.rows:
                writer.writerow([_fmt(row[c]) for c in METRIC_COLUMNS])
        with open(tmp / "timing.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["chunk", "env_steps", "chunk_s", "eval_s", "wall_s"])
            writer.writeheader()
            writer.writerows(log.timing)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        seeds = list(config.seeds)
        curves = [[r["mean_return"] for r in log.rows if r["seed"] == s] for s in seeds]
        n = min(len(c) for c in curves)
        steps = np.array([r["env_steps"] for r in log.rows if r["seed"] == seeds[0]][:n])
        evals = np.array(log.eval_returns).T if log.eval_returns else np.zeros((0, 0))
        _plot(tmp / "learning_curve.png", config, steps, np.array([c[:n] for c in curves]),
              np.array(log.eval_steps), evals, threshold)
        os.rename(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _nan_to_none(x):
    return None if (isinstance(x, float) and not math.isfinite(x)) else x
