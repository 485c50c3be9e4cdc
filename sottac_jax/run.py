"""The host loop: lanes = hyperparameter points × seeds, chunks, evaluation, files, checkpoints.

``run_sweep(config, grid, out_dir)`` runs every point of the product
``grid`` (hyperparameter name -> values) for every seed of ``config``; the
points that differ only in traced hyperparameters (``learner.TRACED``) are
lanes of one program, a grid over a static one runs one program per static
value, inside the same call. ``run_experiment(config, out_dir)`` is a sweep
of one point and writes ``python -m experiments.train``'s files.

Between chunks the host evaluates, reports progress, checks that the
parameters are finite, appends the chunk's rows to ``metrics.csv`` and
saves a checkpoint when one is due (``RunOptions``). The folder exists from
the start with ``summary.json``'s ``status`` saying where the run is
(``sottac_jax.run_folder``). SIGINT or SIGTERM stops the run after the
chunk with a checkpoint (``RunInterrupted``); ``resume=True`` continues it
from its newest loadable checkpoint to exactly the files an uninterrupted
run writes (timings aside) for the envs stepped inside JAX. Host-stepped
envs (gymnasium) cannot be saved: a resumed run restarts them
(``HostDriver.restore``), so its numbers differ from the resume on.

Under several processes (``sottac_jax.processes``) every process runs this
loop over all lanes' outputs, gathered, and only process 0 writes the folder.
"""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from sottac_jax import envs, processes, run_folder
from sottac_jax.config import TrainConfig
from sottac_jax.drivers import LaneMesh, Lanes, make_driver, pad_lanes, real_lanes, seed_keys
from sottac_jax.episodes import EvalMetrics
from sottac_jax.interrupts import RunInterrupted, StopRequest
from sottac_jax.learner import TRACED, HParams, IterationMetrics, stack_hparams

# The metrics.csv columns, from the metrics types (``finite`` is a check, not a column).
EVAL_COLUMNS = {"stochastic_return": "eval_return", "greedy_return": "eval_greedy_return"}
ITERATION_COLUMNS = tuple(f for f in IterationMetrics._fields if f != "finite")
METRIC_COLUMNS = ("seed", "iteration") + ITERATION_COLUMNS + tuple(EVAL_COLUMNS[f] for f in EvalMetrics._fields)
TIMING_COLUMNS = ("chunk", "env_steps", "chunk_s", "eval_s", "wall_s")
# A sweep's metrics.csv names each swept hyperparameter's column with this prefix
# (``hp_actor_lr``), apart from the metrics (``actor_lr`` is the schedule's value).
HP_PREFIX = "hp_"
# summary.json keys that differ between runs of the same config on the same machine.
VOLATILE_SUMMARY_KEYS = ("compile_s", "wall_s", "train_s", "env_steps_per_s", "train_env_steps_per_s",
                         "started", "resumes", "commits")
LOOP_VERSION = 1


class NonFiniteError(RuntimeError):
    """Parameters of some lane became non-finite."""


class ResumeError(ValueError):
    """A run folder cannot be continued as asked (said before anything is compiled)."""


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How a run keeps itself; none of it changes the run's numbers.

    ``checkpoint_every``: seconds of wall time between checkpoints (0: only
    at the end and on a signal); ``keep_checkpoints``: how many are kept;
    ``tensorboard``: write TensorBoard event files too.
    """

    checkpoint_every: float = 60.0
    keep_checkpoints: int = 2
    tensorboard: bool = False  # event files under <run>/tensorboard (sottac_jax.tensorboard)

    def validate(self) -> "RunOptions":
        if not (math.isfinite(self.checkpoint_every) and self.checkpoint_every >= 0):
            raise ValueError(f"checkpoint_every must be >= 0 seconds (0 disables), got {self.checkpoint_every}")
        if not (isinstance(self.keep_checkpoints, int) and self.keep_checkpoints >= 1):
            raise ValueError(f"keep_checkpoints must be a positive integer, got {self.keep_checkpoints}")
        return self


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
    # Whether there is a trust region, or GAE, is static even though its number is traced.
    switches = (("trust_region", config.trust_region), ("gae", config.gae))
    return tuple((k, v) for k, v in config.to_dict().items() if k not in TRACED) + switches


def first_crossing(steps: np.ndarray, values: np.ndarray, threshold: float | None):
    """The first of ``steps`` where ``values >= threshold`` (``None`` if never or no threshold)."""
    if threshold is None:
        return None
    hit = np.nonzero(np.asarray(values) >= threshold)[0]
    return int(np.asarray(steps)[hit[0]]) if hit.size else None


def _new_group_record(lanes: int) -> dict:
    return {"chunk": 0, "done": False, "alive": [True] * lanes, "failures": [], "final": [],
            "compile_s": 0.0, "train_s": 0.0, "wall_s": 0.0}


@dataclasses.dataclass
class _Log:
    """Host-side state of the loop: the metrics rows so far and where each program is.

    ``groups[g]`` records program ``g``: chunks done, lanes alive,
    ``failures`` as ``[point, seed, message]``, ``final`` as ``[point, seed,
    sampled, greedy]``. All of it is JSON and goes into every checkpoint, so a
    resumed run continues its files exactly.
    """

    rows: list = dataclasses.field(default_factory=list)
    timing: list = dataclasses.field(default_factory=list)
    env_steps: int = 0  # summed over the lanes that ran
    groups: list = dataclasses.field(default_factory=list)
    resumes: list = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return {"version": LOOP_VERSION, **dataclasses.asdict(self)}

    @classmethod
    def from_json(cls, loop: dict) -> "_Log":
        if loop.get("version") != LOOP_VERSION:
            raise ResumeError(f"checkpoint loop state version {loop.get('version')}, this code reads {LOOP_VERSION}")
        log = cls(**{f.name: loop[f.name] for f in dataclasses.fields(cls)})
        # JSON has no tuples: a swept width (``hp_critic_hidden``) comes back as a list.
        log.rows = [{k: tuple(v) if isinstance(v, list) else v for k, v in row.items()} for row in log.rows]
        return log

    @property
    def chunks_done(self) -> int:
        return sum(g["chunk"] for g in self.groups)

    @property
    def complete(self) -> bool:
        return bool(self.groups) and all(g["done"] for g in self.groups)

    def final(self) -> dict:
        return {(p, s): (a, b) for g in self.groups for p, s, a, b in g["final"]}

    def failures(self) -> dict:
        return {(p, s): m for g in self.groups for p, s, m in g["failures"]}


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


def groups_of(points: list[Point]) -> list[_Group]:
    """The points grouped by static configuration: one program each, in grid order."""
    groups: dict[tuple, _Group] = {}
    for i, p in enumerate(points):
        groups.setdefault(_static_key(p.config), _Group(config=p.config, points=[]))
        groups[_static_key(p.config)].points.append(i)
    return list(groups.values())


def group_lane_ids(group: _Group, seeds) -> list[tuple[int, int]]:
    """A program's lanes as ``(point, seed)``, points outer."""
    return [(p, s) for p in group.points for s in seeds]


def group_lanes(points: list[Point], group: _Group, seeds, mesh: LaneMesh) -> Lanes:
    """A program's per-lane inputs, padded to ``mesh.width``."""
    ids = group_lane_ids(group, seeds)
    hp = stack_hparams([HParams.from_config(points[p].config) for p, _ in ids])
    return Lanes(seed_keys([s for _, s in ids]), hp).pad(mesh.width(len(ids)))


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


@dataclasses.dataclass
class _Run:
    """One call of ``run_sweep``: what its programs share, and the folder they write."""

    config: TrainConfig
    grid: dict
    points: list[Point]
    groups: list[_Group]
    out_dir: Path
    mesh: LaneMesh
    options: RunOptions
    log: _Log
    started: str
    # Taken once, before anything is compiled: the code this process runs is the checkout as it
    # was then, whatever the checkout becomes while it runs. ``commits`` is every process's, in order.
    provenance: dict
    commits: list
    checkpointer: Any = None
    metrics: run_folder.MetricsStream | None = None
    tensorboard: Any = None
    stop: StopRequest | None = None
    bar: Any = None
    progress_fn: Callable | None = None
    last_save: float = dataclasses.field(default_factory=time.perf_counter)
    last_step: int | None = None

    @property
    def seeds(self) -> list[int]:
        return list(self.config.seeds)

    @property
    def swept(self) -> list[str]:
        return list(self.grid)

    def lane_ids(self, g: int) -> list[tuple[int, int]]:
        return group_lane_ids(self.groups[g], self.seeds)

    def lanes(self, g: int) -> Lanes:
        return group_lanes(self.points, self.groups[g], self.seeds, self.mesh)

    def current_group(self) -> int:
        """The first program not done (the last one once all are)."""
        return next((g for g, rec in enumerate(self.log.groups) if not rec["done"]), len(self.groups) - 1)

    def state_shapes(self, loop: dict):
        """The saved state's tree for a checkpoint's loop state (``Checkpointer.latest``)."""
        log = _Log.from_json(loop)
        if len(log.groups) != len(self.groups) or any(
            len(rec["alive"]) != len(self.lane_ids(g)) for g, rec in enumerate(log.groups)
        ):
            raise ResumeError("the checkpoint's programs and lanes are not this run's")
        g = next((i for i, rec in enumerate(log.groups) if not rec["done"]), len(self.groups) - 1)
        driver = make_driver(self.groups[g].config, self.mesh)
        try:
            return real_lanes(driver.state_shapes(self.lanes(g)), len(self.lane_ids(g)))
        finally:
            driver.close()

    def write_status(self, status: str, error: str | None = None):
        run_folder.write_json(self.out_dir / "summary.json", {
            "status": status,
            "error": error,
            "env": self.config.env,
            "method": self.config.method,
            "chunks_done": self.log.chunks_done,
            "chunks_total": sum(grp.config.num_chunks for grp in self.groups),
            "last_checkpoint": self.last_step,
            "started": self.started,
            "resumes": self.log.resumes,
            "commits": self.commits,
            "provenance": self.provenance,
        })

    def save(self, state):
        """A checkpoint of the current program's real lanes (the padding is a copy of the first:
        ``pad_lanes``), so that a run resumes on any number of devices and processes."""
        step = self.log.chunks_done
        loop = {**self.log.to_json(), "config": self.config.to_dict(), "grid": {k: list(v) for k, v in self.grid.items()}}
        state = real_lanes(processes.to_host(state), len(self.lane_ids(self.current_group())))
        if processes.is_writer():
            self.checkpointer.save(step, state, loop)
        self.last_save, self.last_step = time.perf_counter(), step

    def after_chunk(self, state):
        """A checkpoint when one is due or a signal came; then stop on the signal."""
        every = self.options.checkpoint_every
        due = every > 0 and time.perf_counter() - self.last_save >= every
        # Every process must save (an all-gather) and stop at the same chunk: process 0's clock and signals decide.
        due, signum = (int(x) for x in processes.agree(np.asarray([due, self.stop.signum or 0], np.int32)))
        if due or signum:
            self.save(state)
        if signum:
            self.write_status("interrupted")
            raise RunInterrupted(signum, self.out_dir, self.last_step)


def _provenance(mesh: LaneMesh) -> dict:
    from sottac_jax.provenance import provenance

    return provenance(mesh.devices)


def _run_group(run: _Run, g: int, restored):
    """Run program ``g``'s lanes from where its record stands to the budget; its last state.

    ``restored`` is the program's saved ``RunState`` (host arrays) when the
    run resumes inside it, else ``None``. The record ``run.log.groups[g]``
    is brought up to date after every chunk, before any checkpoint.
    """
    config, rec, log = run.groups[g].config, run.log.groups[g], run.log
    lane_ids = run.lane_ids(g)
    n_real = len(lane_ids)
    lanes = run.lanes(g)
    k = config.iterations_per_chunk
    stop_on_nonfinite = not run.swept
    extras = [{HP_PREFIX + name: run.points[p].values[name] for name in run.swept} for p, _ in lane_ids]
    driver = make_driver(config, run.mesh)
    try:
        if run.bar is not None:
            run.bar.write(f"compiling {config.env} / {config.method}: {n_real} lanes "
                          f"(program {g + 1} of {len(run.groups)})", file=sys.stderr)
        compile_s = driver.compile(lanes)
        rec["compile_s"] += compile_s
        if run.bar is not None:
            run.bar.write(f"compiled in {compile_s:.1f} s", file=sys.stderr)
        start = time.perf_counter() - rec["wall_s"]
        if restored is None:
            state = driver.init(lanes)
        else:  # a checkpoint holds the real lanes (_Run.save)
            state = driver.restore(lanes, pad_lanes(restored, lanes.keys.shape[0]))
        alive = np.asarray(rec["alive"], bool)
        last_ev = None
        stopped = False
        for chunk in range(rec["chunk"], config.num_chunks):
            t0 = time.perf_counter()
            state, metrics = driver.chunk(state)
            metrics = jax.tree.map(lambda x: x[:n_real], processes.to_host(metrics))
            t1 = time.perf_counter()
            rec["train_s"] += t1 - t0
            rows = []
            bad = ~metrics.finite & alive[:, None]
            newly = np.flatnonzero(bad.any(axis=1))
            for lane in newly:
                j = int(np.flatnonzero(bad[lane])[0])
                p, s = lane_ids[lane]
                rec["failures"].append([p, s, f"parameters became non-finite: seed {s}, iteration {chunk * k + j}"])
                rows += _rows(s, chunk, k, lane, metrics, None, upto=j + 1, extra=extras[lane])
            alive[newly] = False
            stopped = bool(newly.size) and (stop_on_nonfinite or not alive.any())
            if stopped:
                for lane in np.flatnonzero(alive):
                    rows += _rows(lane_ids[lane][1], chunk, k, lane, metrics, None, extra=extras[lane])
            else:
                ev = None
                if (chunk + 1) % config.eval_every == 0 or chunk == config.num_chunks - 1:
                    ev = processes.to_host(driver.evaluate(state, config.eval_episodes))
                    ev = jax.tree.map(lambda x: x[:n_real], ev)
                    last_ev = ev
                t2 = time.perf_counter()
                log.env_steps += int(alive.sum()) * config.batch_size * k
                for lane in np.flatnonzero(alive):
                    rows += _rows(lane_ids[lane][1], chunk, k, lane, metrics, ev, extra=extras[lane])
                log.timing.append({"chunk": chunk, "env_steps": int(metrics.env_steps[0, -1]), "chunk_s": t1 - t0,
                                   "eval_s": t2 - t1, "wall_s": t2 - start})
            log.rows += rows
            run.metrics.append(rows)
            if run.tensorboard is not None:
                run.tensorboard.write(rows, [HP_PREFIX + n for n in run.swept], None if stopped else log.timing[-1],
                                      int(alive.sum()), config.batch_size * k)
            rec["chunk"], rec["alive"], rec["wall_s"] = chunk + 1, alive.tolist(), time.perf_counter() - start
            _report(run, config, n_real, k, metrics, alive, last_ev)
            if stopped:
                break
            run.after_chunk(state)
        if not stopped and alive.any() and not rec["final"]:
            ev = processes.to_host(driver.evaluate(state, config.final_eval_episodes))
            ev = jax.tree.map(lambda x: x[:n_real], ev)
            rec["final"] = [[p, s, float(ev.stochastic_return[lane]), float(ev.greedy_return[lane])]
                            for lane, (p, s) in enumerate(lane_ids) if alive[lane]]
        rec["done"], rec["wall_s"] = True, time.perf_counter() - start
        return state
    finally:
        driver.close()


def _report(run: _Run, config, n_real, k, metrics, alive, last_ev):
    if run.bar is not None:
        run.bar.update(n_real * config.batch_size * k)
        if alive.any():
            post = {"return": f"{metrics.mean_return[alive, -1].mean():.1f}"}
            if last_ev is not None:
                post["eval"] = f"{last_ev.stochastic_return[alive].mean():.1f}"
            run.bar.set_postfix(post)
    if run.progress_fn is not None:
        run.progress_fn(int(metrics.env_steps[0, -1]), {"train/mean_return": metrics.mean_return[:, -1]})


def load_run(out_dir: str | os.PathLike) -> tuple[TrainConfig, dict[str, tuple]]:
    """The config and grid a run folder was started with (``ResumeError`` if it is not one)."""
    path = Path(out_dir) / "config.json"
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ResumeError(f"{out_dir} is not a run folder: cannot read {path.name} ({err})") from None
    base, grid = (saved["base"], saved["grid"]) if "base" in saved else (saved, {})
    hints = {f.name: f for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(base) - set(hints))
    if unknown:
        raise ResumeError(f"{path} has fields this version does not know: {', '.join(unknown)}")
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in base.items()}
    as_tuple = lambda v: tuple(v) if isinstance(v, list) else v  # noqa: E731 - widths come back as lists
    return TrainConfig(**fields), {k: tuple(as_tuple(x) for x in v) for k, v in grid.items()}


def _reopen(log: _Log, saved: TrainConfig, config: TrainConfig, groups: list[_Group]):
    """Fit a restored loop state to ``config``'s budget (``ResumeError`` where it cannot be)."""
    k = config.iterations_per_chunk
    if config.num_chunks == saved.num_chunks:
        if log.complete:
            raise ResumeError(f"the run is complete ({saved.num_iterations * saved.batch_size} env steps per seed); "
                              "give a larger --total-steps to extend it")
        return
    rec = log.groups[-1]
    if config.num_chunks < rec["chunk"]:
        raise ResumeError(f"the run has done {rec['chunk'] * k * saved.batch_size} env steps per seed; "
                          f"--total-steps cannot be less")
    if saved.actor_schedule != "constant":
        raise ResumeError(f"the budget of a run with actor_schedule={saved.actor_schedule} cannot change: "
                          "its step sizes depend on the total (to extend a run, start it with --actor-schedule constant)")
    if len(groups) > 1:
        raise ResumeError("the budget of a sweep over static hyperparameters cannot change on resume")
    if log.failures():
        raise ResumeError("a run that became non-finite cannot be extended")
    old_last = saved.num_chunks - 1
    if rec["chunk"] > old_last and (old_last + 1) % config.eval_every:
        # The old budget's last chunk was evaluated because it was the last; in the
        # longer run it is not, so its rows lose that evaluation as if it never ran.
        for row in log.rows:
            if row["iteration"] // k == old_last:
                row.update({c: None for c in EVAL_COLUMNS.values()})
    rec["done"], rec["final"] = False, []


def prepare(
    config: TrainConfig,
    grid: dict[str, tuple],
    out_dir: str | os.PathLike,
    progress: bool = True,
    progress_fn: Callable[[int, dict[str, Any]], None] | None = None,
    devices=None,
    options: RunOptions = RunOptions(),
    resume: bool = False,
) -> Callable[[], dict[str, Any]]:
    """Check a run and load what it resumes from; the call that runs it (``run_sweep``).

    Raises ``ValueError`` (``ResumeError`` for a resume) for a bad config,
    grid or options, an existing ``out_dir``, or a folder that cannot be
    continued as asked, before anything is compiled or written.
    """
    from sottac_jax.checkpoints import Checkpointer, CheckpointError
    from sottac_jax.sweep import validate_grid

    if not grid:  # a sweep's base is validated with each point applied (grid_points)
        config.validate()
    options.validate()
    out_dir = Path(out_dir)
    grid = validate_grid(config, grid)
    if not resume:
        _check_new_out(out_dir, "python -m experiments." + ("sweep" if grid else "train"))
    points = grid_points(config, grid)
    groups = groups_of(points)
    mesh = LaneMesh.for_config(config, max(len(g.points) for g in groups) * len(config.seeds), devices)
    here = _provenance(mesh)
    run = _Run(config=config, grid=grid, points=points, groups=groups, out_dir=out_dir, mesh=mesh,
               options=options, log=_Log(), started=_now(), provenance=here, commits=[here["git_commit"]],
               progress_fn=progress_fn)
    restored = None
    if resume:
        saved, saved_grid = load_run(out_dir)
        _check_same_run(saved, saved_grid, config, grid)
        summary = run_folder.read_summary(out_dir) or {}
        if summary.get("status") == "nonfinite":
            raise ResumeError(f"the run in {out_dir} stopped non-finite; it cannot be continued")
        run.started = summary.get("started", run.started)
        run.commits = summary.get("commits", [summary.get("provenance", {}).get("git_commit")]) + run.commits
        checkpointer = Checkpointer(out_dir, options.keep_checkpoints)
        if checkpointer.steps():
            try:
                step, restored, loop = checkpointer.latest(run.state_shapes)
            except CheckpointError as err:
                checkpointer.close()
                raise ResumeError(str(err)) from None
            run.log = _Log.from_json(loop)
            run.last_step = step
            _reopen(run.log, saved, config, groups)
        elif summary.get("status") == "complete":
            checkpointer.close()
            raise ResumeError(f"the run in {out_dir} is complete and has no checkpoint to extend")
        checkpointer.close()
        run.log.resumes.append(_now())
    if not run.log.groups:
        run.log.groups = [_new_group_record(len(run.lane_ids(g))) for g in range(len(groups))]
    return lambda: _execute(run, restored, progress and processes.is_writer())


def _check_new_out(out_dir: Path, command: str):
    """``run_folder.check_new_out`` by process 0, whose folder it is; under several processes the
    others raise too, rather than wait for it at the first all-gather."""
    refused = None
    if processes.is_writer():
        try:
            run_folder.check_new_out(out_dir, command)
        except ValueError as err:
            refused = err
    if processes.count() > 1 and processes.agree(np.asarray([refused is not None], np.int32))[0]:
        refused = refused or ValueError(f"process 0 refused the output folder {out_dir} (its error says why)")
    if refused is not None:
        raise refused


def run_sweep(config: TrainConfig, grid: dict[str, tuple], out_dir: str | os.PathLike, **kwargs) -> dict[str, Any]:
    """Train every point of ``grid`` × every seed of ``config``; write ``out_dir``.

    With an empty ``grid`` this is one run, written as ``experiments.train``
    writes it (``run_experiment``); otherwise the sweep's files
    (``sweep.csv``, ``sweep.png`` and the swept values as ``metrics.csv``
    columns). ``kwargs`` are ``prepare``'s: ``progress``, ``progress_fn``,
    ``devices``, ``options`` (checkpoints) and ``resume``.

    Raises what ``prepare`` raises before anything runs; ``NonFiniteError``
    (after writing the files, marked ``"status": "nonfinite"``) when a single
    run's parameters diverge (in a sweep a diverging lane is dropped from
    then on and its point marked, while the others go on);
    ``RunInterrupted`` when a signal stopped it, after a checkpoint.
    ``resume=True`` continues the run in ``out_dir`` (started with this
    config and grid; ``total_steps`` may be larger) from its newest loadable
    checkpoint, or from the start if it has none.
    """
    return prepare(config, grid, out_dir, **kwargs)()


def _execute(run: _Run, restored, progress: bool) -> dict[str, Any]:
    if processes.is_writer():
        return _execute_in(run, restored, progress)
    # The other processes run the same host loop, writing their copy of the files where nobody reads them.
    run.out_dir = Path(tempfile.mkdtemp(prefix=f"sottac_jax-process{processes.index()}-"))
    try:
        return _execute_in(run, restored, progress)
    finally:
        shutil.rmtree(run.out_dir, ignore_errors=True)


def _execute_in(run: _Run, restored, progress: bool) -> dict[str, Any]:
    from sottac_jax.checkpoints import Checkpointer

    out_dir, groups, config = run.out_dir, run.groups, run.config
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_config(out_dir, config, run.grid)
    run.checkpointer = Checkpointer(out_dir, run.options.keep_checkpoints)
    run.metrics = run_folder.MetricsStream(out_dir / "metrics.csv", list(METRIC_COLUMNS) + [HP_PREFIX + n for n in run.grid])
    run.metrics.rewrite(run.log.rows)
    if run.options.tensorboard:
        from sottac_jax.tensorboard import TensorBoardLog, lane_name

        run.tensorboard = TensorBoardLog(out_dir, {(tuple(pt.values[n] for n in run.grid), s): lane_name(pt.values, s)
                                                   for pt in run.points for s in run.seeds})
    run.write_status("running")
    try:
        with StopRequest() as run.stop:
            if progress:
                from tqdm import tqdm

                per_lane = [grp.config.iterations_per_chunk * grp.config.batch_size for grp in groups]
                total = sum(len(run.lane_ids(g)) * grp.config.num_chunks * per_lane[g] for g, grp in enumerate(groups))
                done = sum(len(run.lane_ids(g)) * rec["chunk"] * per_lane[g] for g, rec in enumerate(run.log.groups))
                run.bar = tqdm(total=total, initial=done, unit="step", unit_scale=True, desc=config.method)
            state = None
            first = run.current_group()
            for g in range(len(groups)):
                if not run.log.groups[g]["done"]:
                    state = _run_group(run, g, restored if g == first else None)
            run.save(state)  # the final state: what evaluate loads and an extension continues
    except (RunInterrupted, NonFiniteError):
        raise
    except BaseException as err:
        run.write_status("interrupted", error=f"{type(err).__name__}: {err}"[:500])
        raise
    finally:
        if run.bar is not None:
            run.bar.close()
        if run.tensorboard is not None:
            run.tensorboard.close()
        run.checkpointer.close()
    return _finish(run)


def _check_same_run(saved: TrainConfig, saved_grid: dict, config: TrainConfig, grid: dict):
    mine, theirs = config.to_dict(), saved.to_dict()
    diff = [k for k in mine if k != "total_steps" and mine[k] != theirs[k]]
    if diff:
        raise ResumeError("a resumed run keeps its configuration; these differ from the saved run's: "
                          + ", ".join(f"{k} ({theirs[k]!r} saved, {mine[k]!r} given)" for k in diff))
    if {k: tuple(v) for k, v in grid.items()} != {k: tuple(v) for k, v in saved_grid.items()}:
        raise ResumeError(f"a resumed sweep keeps its grid; saved {saved_grid}, given {grid}")


def _finish(run: _Run) -> dict:
    """The run's files, summary.json (its status) last."""
    config, log, mesh = run.config, run.log, run.mesh
    seeds, threshold = run.seeds, envs.get_spec(config.env).return_threshold
    recs = log.groups
    compile_s, train_s, wall_s = (sum(r[key] for r in recs) for key in ("compile_s", "train_s", "wall_s"))
    common = {
        "compile_s": compile_s,
        "wall_s": wall_s,
        "train_s": train_s,
        "env_steps_per_s": log.env_steps / max(wall_s, 1e-9),
        "train_env_steps_per_s": log.env_steps / max(train_s, 1e-9),
        "lanes": len(run.points) * len(seeds),
        "devices": mesh.num_devices,
        "processes": processes.count(),
        "jax_version": jax.__version__,
        "device": str(mesh.devices[0]),
        "started": run.started,
        "resumes": log.resumes,
        "last_checkpoint": run.last_step,
        "commits": run.commits,
        "provenance": run.provenance,
    }
    final, failures = log.final(), log.failures()
    if not run.swept:
        summary = _run_summary(config, seeds, log, final, failures, threshold, common)
        _write_run(run.out_dir, config, log, summary, threshold)
        failure = next(iter(failures.values()), None)
        if failure is not None:
            raise NonFiniteError(f"{failure}; files in {run.out_dir} are marked status=nonfinite")
        return summary
    from sottac_jax import sweep

    summary = sweep.sweep_summary(config, run.grid, run.points, seeds, log.rows, final, failures, threshold, common)
    sweep.write_sweep(run.out_dir, config, run.grid, run.points, seeds, log, summary, threshold)
    return summary


def run_experiment(config: TrainConfig, out_dir: str | os.PathLike, **kwargs) -> dict[str, Any]:
    """Train every seed of ``config`` together and write ``out_dir`` (a sweep of one point).

    Writes ``config.json``, ``metrics.csv`` (a row per seed per iteration,
    growing as the run goes), ``timing.csv`` (wall time per chunk),
    ``summary.json``, ``learning_curve.png`` and ``checkpoints/``;
    ``kwargs`` as ``run_sweep``'s.
    """
    return run_sweep(config, {}, out_dir, **kwargs)


def resume(out_dir: str | os.PathLike, total_steps: int | None = None, **kwargs) -> dict[str, Any]:
    """Continue the run in ``out_dir`` with its saved config and grid (``total_steps`` may extend it)."""
    config, grid = load_run(out_dir)
    if total_steps is not None:
        config = config.replace(total_steps=total_steps)
    return run_sweep(config, grid, out_dir, resume=True, **kwargs)


def _write_config(out_dir: Path, config: TrainConfig, grid: dict):
    body = config.to_dict() if not grid else {"base": config.to_dict(), "grid": {k: list(v) for k, v in grid.items()}}
    run_folder.write_json(out_dir / "config.json", body)


def _run_summary(config, seeds, log, final, failures, threshold, common) -> dict:
    by_seed = {s: v for (p, s), v in final.items()}
    per_seed = summarize_seeds(log.rows, seeds, by_seed if by_seed else None, threshold)
    stats = final_stats([s["final_return"] for s in per_seed])
    failure = next(iter(failures.values()), None)
    steps = [r["env_steps"] for r in log.rows]
    return {
        "status": "complete" if failure is None else "nonfinite",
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
    run_folder.save_figure(fig, path)
    plt.close(fig)


def write_metrics(path: Path, rows: list[dict], extra_columns=()):
    run_folder.write_text(path, run_folder.csv_text(list(METRIC_COLUMNS) + list(extra_columns), rows))


def write_timing(path: Path, timing: list[dict]):
    run_folder.write_text(path, run_folder.csv_text(TIMING_COLUMNS, timing))


def _write_run(out_dir: Path, config: TrainConfig, log: _Log, summary: dict, threshold):
    """A finished run's files; ``summary.json`` last, so its status covers the rest."""
    write_metrics(out_dir / "metrics.csv", log.rows)
    write_timing(out_dir / "timing.csv", log.timing)
    title = f"{config.env} / {config.method}: mean ± std over {len(config.seeds)} seeds"
    plot_learning_curve(out_dir / "learning_curve.png", title, log.rows, list(config.seeds), threshold)
    run_folder.write_json(out_dir / "summary.json", summary)
