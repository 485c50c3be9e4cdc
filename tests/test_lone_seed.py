"""A lone seed's ``train`` run is, row for row, that seed's lane in a two-seed run.

Through the command itself (``python -m experiments.train``, in process), so
through every layer between the flags and the program, where a lone seed is
padded to a lane program of width two (``lanes.LaneMesh.width``): a vmap of
width one rounds differently on XLA:CPU, and a run of one seed would then part
from the same seed run beside another.
"""

from __future__ import annotations

import csv
import json

import pytest

from experiments import train as train_cli

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

# Small, but a batch large enough (16 envs x 64 steps, a 32-32 critic on every sample) for a
# width-one vmap's rounding to show.
FLAGS = ["--quiet", "--num-envs", "16", "--rollout-steps", "64", "--critic-hidden", "32", "32",
         "--critic-minibatches", "1", "--iterations-per-chunk", "2", "--total-steps", str(3 * 2 * 16 * 64),
         "--eval-episodes", "2", "--eval-every", "1", "--final-eval-episodes", "16"]


def _rows(path, seed):
    with open(path / "metrics.csv") as f:
        return [r for r in csv.DictReader(f) if int(r["seed"]) == seed]


# CartPole in the scan; Reacher on native MuJoCo physics, stepped by the host collector.
ENVS = {"cartpole": [], "reacher": ["--env", "reacher", "--physics", "native", "--method", "npg"]}


@pytest.mark.parametrize("env", list(ENVS))
def test_a_lone_seed_is_its_lane_in_a_two_seed_run(tmp_path, env):
    flags = FLAGS + ENVS[env]
    assert train_cli.main(flags + ["--seeds", "42", "--out", str(tmp_path / "one")]) == 0
    assert train_cli.main(flags + ["--seeds", "100", "42", "--out", str(tmp_path / "two")]) == 0
    alone, beside = _rows(tmp_path / "one", 42), _rows(tmp_path / "two", 42)
    assert len(alone) == 6 and all(r["eval_return"] for r in alone[1::2])
    # metrics.csv has no timing columns (those are timing.csv's): every column must agree.
    assert alone == beside
    final = {s["seed"]: s for s in json.loads((tmp_path / "one" / "summary.json").read_text())["seeds"]}
    final_beside = {s["seed"]: s for s in json.loads((tmp_path / "two" / "summary.json").read_text())["seeds"]}
    assert final[42] == final_beside[42]  # the final evaluation's fresh episodes too
