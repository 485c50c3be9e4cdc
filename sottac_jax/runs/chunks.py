"""One chunk of a program, as the run's record sees it: pure functions of its metrics.

``nonfinite`` finds the lanes whose parameters became non-finite in the
chunk, ``chunk_result`` turns the chunk's metrics (and the evaluation after
it, if any) into ``metrics.csv`` rows and the lanes that died, and
``advance`` gives the program's record after it. The host loop
(``sottac_jax.runs.run``) runs the chunk, calls these, and hands the result to
its sinks (``sottac_jax.runs.sinks``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from sottac_jax.runs.run_files import lane_rows
from sottac_jax.runs.run_record import Failure, GroupRecord
from sottac_jax.training.episodes import EvalMetrics
from sottac_jax.training.learner import IterationMetrics


@dataclasses.dataclass(frozen=True)
class Program:
    """A program's lanes as its rows name them."""

    index: int  # which of the run's programs
    lane_ids: tuple[tuple[int, int], ...]  # (point, seed) per real lane, points outer
    extras: tuple[dict, ...]  # each lane's swept values as metrics.csv columns
    iterations: int  # per chunk
    batch_size: int  # env steps per lane per iteration
    stop_on_nonfinite: bool  # a single run stops when a lane dies; a sweep drops the lane

    @property
    def lanes(self) -> int:
        return len(self.lane_ids)

    @property
    def chunk_steps(self) -> int:
        """Env steps one lane takes in a chunk."""
        return self.iterations * self.batch_size


class Deaths(NamedTuple):
    """The lanes that became non-finite in a chunk (``first[lane]``: the first such iteration in
    it) and the lanes alive after it."""

    first: dict[int, int]
    alive: np.ndarray  # [lanes] bool

    def stop(self, program: Program) -> bool:
        """Whether the program stops here: a lane died in a single run, or no lane is left."""
        return bool(self.first) and (program.stop_on_nonfinite or not self.alive.any())


def nonfinite(metrics: IterationMetrics, alive) -> Deaths:
    """The lanes among ``alive [lanes]`` whose ``metrics.finite [lanes, k]`` fails in this chunk."""
    alive = np.asarray(alive, bool)
    bad = ~np.asarray(metrics.finite) & alive[:, None]
    newly = np.flatnonzero(bad.any(axis=1))
    first = {int(lane): int(np.flatnonzero(bad[lane])[0]) for lane in newly}
    after = alive.copy()
    after[newly] = False
    return Deaths(first, after)


@dataclasses.dataclass(frozen=True)
class ChunkResult:
    """What a chunk adds to the record: its rows (lanes that died first, up to their non-finite
    iteration; then the lanes alive), those lanes, and whether the program stopped there."""

    chunk: int
    rows: tuple[dict, ...]
    failures: tuple[Failure, ...]
    alive: tuple[bool, ...]
    stopped: bool

    @property
    def lanes_running(self) -> int:
        return sum(self.alive)


def chunk_result(program: Program, chunk: int, metrics: IterationMetrics, deaths: Deaths,
                 ev: EvalMetrics | None, env: dict | None = None) -> ChunkResult:
    """The rows and failures of ``chunk`` from its ``metrics`` (``[lanes, k]`` leaves, real lanes
    only), the evaluation ``ev`` after it (``None``: none was due, or the program stopped) and the
    env's own numbers ``env`` (``{name: [lanes, k]}``)."""
    k, rows, failures = program.iterations, [], []
    for lane, j in deaths.first.items():
        p, s = program.lane_ids[lane]
        failures.append(Failure(p, s, f"parameters became non-finite: seed {s}, iteration {chunk * k + j}"))
        rows += lane_rows(s, chunk, k, lane, metrics, None, upto=j + 1, extra=program.extras[lane], env=env)
    for lane in np.flatnonzero(deaths.alive):
        rows += lane_rows(program.lane_ids[lane][1], chunk, k, lane, metrics, ev, extra=program.extras[lane],
                          env=env)
    return ChunkResult(chunk, tuple(rows), tuple(failures), tuple(bool(a) for a in deaths.alive),
                       deaths.stop(program))


def advance(rec: GroupRecord, result: ChunkResult, train_s: float, wall_s: float) -> GroupRecord:
    """The program's record after ``result``'s chunk (``train_s`` its seconds in the chunk,
    ``wall_s`` the program's wall time so far)."""
    return rec.replace(chunk=result.chunk + 1, alive=result.alive, failures=rec.failures + result.failures,
                       train_s=rec.train_s + train_s, wall_s=wall_s)
