"""Checkpoints, resume, the run folder while it runs, and evaluating a saved run.

The runs are real ``python -m experiments.train`` processes, stopped by
SIGINT, SIGTERM and SIGKILL, and continued with ``--resume``; their files
must be byte for byte those of the same run left alone (timings aside).
The compiled programs come from the test session's compilation cache
(``conftest``), so each process after the first starts in seconds.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import tiny
from experiments import evaluate as evaluate_cli
from experiments import train as cli
from sottac_jax.runs.run import VOLATILE_SUMMARY_KEYS

ROOT = Path(__file__).resolve().parent.parent
# One worker for the module: its reference runs (module fixtures) are then made once.
pytestmark = [pytest.mark.run, pytest.mark.xdist_group("checkpoints")]
# 200 chunks of 2 iterations x 128 steps: long enough to stop on purpose, a second or two to run.
# TD(0) rather than the default GAE: ACGN2 then ends the 51 k-step run below 500, so that the
# fresh episodes of `evaluate` can be told from the run's own by their returns.
TINY = ["--quiet", "--seeds", "1", "2", "--num-envs", "4", "--rollout-steps", "32", "--iterations-per-chunk", "2",
        "--eval-episodes", "2", "--eval-every", "2", "--final-eval-episodes", "16", "--gae-lambda", "0"]
LONG = TINY + ["--total-steps", str(200 * 256)]
ROWS_PER_CHUNK = 2 * 2  # seeds x iterations


def _start(args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "experiments.train", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _rows(run: Path) -> int:
    try:
        return max(0, len((run / "metrics.csv").read_text().splitlines()) - 1)
    except OSError:
        return 0


def _steps(run: Path) -> list[int]:
    folder = run / "checkpoints"
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit()) if folder.exists() else []


def _wait(proc: subprocess.Popen, until, what: str, timeout: float = 240.0):
    start = time.monotonic()
    while not until():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the run ended (rc {proc.returncode}) before {what}:\n{err[-3000:]}")
        if time.monotonic() - start > timeout:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


def _summary(run: Path) -> dict:
    return json.loads((run / "summary.json").read_text())


def _comparable(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in VOLATILE_SUMMARY_KEYS + ("last_checkpoint",)}
    # The commit is the finishing process's, taken when it started: it moves when the checkout
    # changes between the processes of a test.
    out["provenance"] = {k: v for k, v in out["provenance"].items() if k != "git_commit"}
    return out


def _assert_same_run(run: Path, ref: Path):
    assert (run / "metrics.csv").read_bytes() == (ref / "metrics.csv").read_bytes()
    assert _comparable(_summary(run)) == _comparable(_summary(ref))
    assert (run / "config.json").read_bytes() == (ref / "config.json").read_bytes()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    proc = subprocess.run([sys.executable, "-m", "experiments.train", *LONG, "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_stopped_by_sigint_sigterm_and_kill_then_resumed_is_the_uninterrupted_run(reference, tmp_path):
    _stop_and_resume(LONG, tmp_path / "run", reference, chunks=200)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["reacher", "Hopper-v5"])
def test_a_native_physics_run_stopped_and_resumed_is_the_uninterrupted_run(env, tmp_path):
    """Reacher (brax's) and Gymnasium's Hopper-v5 on native MuJoCo physics, their envs saved in every
    checkpoint: SIGINT, SIGTERM and SIGKILL."""
    args = ["--quiet", "--env", env, "--physics", "native", "--method", "npg", "--seeds", "1", "2", "--num-envs", "4",
            "--rollout-steps", "32", "--iterations-per-chunk", "2", "--eval-episodes", "2", "--eval-every", "2",
            "--final-eval-episodes", "16", "--total-steps", str(200 * 256)]
    ref = tmp_path / "ref"
    proc = subprocess.run([sys.executable, "-m", "experiments.train", *args, "--out", str(ref)], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _stop_and_resume(args, tmp_path / "run", ref, chunks=200)
    if env != "reacher":
        return
    from sottac_jax.runs.evaluation import load_saved
    from sottac_jax.runs.video import record

    video = record(load_saved(tmp_path / "run"), tmp_path / "reacher.gif")  # MuJoCo's renderer, headless
    assert video["episode_frames"] == [51, 51]  # the reset and 50 steps, per seed


def _stop_and_resume(long_args, run: Path, reference: Path, chunks: int):
    """Stop ``long_args``'s run by SIGINT, SIGTERM and SIGKILL, resume it each time, compare with ``reference``."""
    # 1. SIGINT: a checkpoint, status interrupted, the command to continue, exit 130.
    # The folder is there from the start, and metrics.csv grows as the run goes.
    proc = _start(long_args + ["--out", str(run), "--checkpoint-every", "0"])
    _wait(proc, lambda: _rows(run) >= ROWS_PER_CHUNK, "one chunk")
    summary = _summary(run)
    assert summary["status"] == "running" and summary["chunks_total"] == chunks
    assert json.loads((run / "config.json").read_text())["seeds"] == [1, 2]
    seen = _rows(run)
    _wait(proc, lambda: _rows(run) >= seen + ROWS_PER_CHUNK, "one more chunk")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    assert f"python -m experiments.train --resume {run}" in err
    first = _summary(run)
    assert first["status"] == "interrupted" and first["last_checkpoint"] == _steps(run)[-1]
    assert _rows(run) == first["chunks_done"] * ROWS_PER_CHUNK < chunks * ROWS_PER_CHUNK
    assert not [p for p in run.iterdir() if p.name.startswith(".")]  # no half-written file left behind
    # 2. Resumed, then SIGTERM: exit 143.
    done = _rows(run)
    proc = _start(["--resume", str(run), "--quiet", "--checkpoint-every", "0"])
    _wait(proc, lambda: _rows(run) >= done + 2 * ROWS_PER_CHUNK, "two more chunks")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err[-3000:]
    assert _summary(run)["status"] == "interrupted" and len(_summary(run)["resumes"]) == 1
    # 3. Resumed with checkpoints every 0.2 s, then SIGKILL: no chance to save or mark anything.
    last = _steps(run)[-1]
    proc = _start(["--resume", str(run), "--quiet", "--checkpoint-every", "0.2"])
    _wait(proc, lambda: len([s for s in _steps(run) if s > last]) >= 2, "two new checkpoints")
    proc.kill()
    proc.communicate(timeout=60)
    assert _summary(run)["status"] == "running"  # the process is gone; --resume continues it
    # A save cut short leaves orbax's temporary folder, and a damaged checkpoint must
    # be skipped: the newest is corrupted here, so the resume starts from the one before.
    steps = _steps(run)
    (run / "checkpoints" / f"{steps[-1] + 1}.orbax-checkpoint-tmp-1234").mkdir()
    for path in (run / "checkpoints" / str(steps[-1]) / "state").rglob("*"):
        if path.is_file() and path.parent.name == "d":
            path.write_bytes(b"torn")
    proc = subprocess.run([sys.executable, "-m", "experiments.train", "--resume", str(run), "--quiet"], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"checkpoint step {steps[-1]}" in proc.stderr and "skipping it" in proc.stderr
    assert _summary(run)["status"] == "complete" and len(_summary(run)["resumes"]) == 3
    assert len(_summary(run)["commits"]) == 4  # the killed process's too: written when it started
    _assert_same_run(run, reference)


def test_resume_refuses_what_would_change_the_run(reference, tmp_path, capsys):
    cases = [
        (["--actor-lr", "99"], "--actor-lr 99.0 (the run has"),
        (["--seeds", "1", "3"], "--seeds 1 3 (the run has 1 2)"),
        (["--method", "npg"], "--method npg (the run has acgn2)"),
        ([], "the run is complete"),
        (["--total-steps", "256"], "cannot be less"),
        (["--out", str(tmp_path / "x")], "not both"),
    ]
    before = sorted(p.name for p in reference.rglob("*"))
    for extra, message in cases:
        with pytest.raises(SystemExit) as exc:
            cli.main(["--resume", str(reference), "--quiet", *extra])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert message in err, (extra, err)
    with pytest.raises(SystemExit) as exc:  # a linear step-size schedule depends on the budget
        cli.main(["--resume", str(reference), "--quiet", "--total-steps", str(400 * 256)])
    assert "actor_schedule=linear" in capsys.readouterr().err
    assert sorted(p.name for p in reference.rglob("*")) == before
    with pytest.raises(SystemExit):
        cli.main(["--resume", str(tmp_path / "nothing"), "--quiet"])
    assert "not a run folder" in capsys.readouterr().err


def test_out_names_a_complete_or_an_unfinished_run(reference, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(TINY + ["--out", str(reference)])
    assert exc.value.code == 2 and "holds a complete run" in capsys.readouterr().err
    unfinished = tmp_path / "unfinished"
    shutil.copytree(reference, unfinished)
    summary = _summary(unfinished)
    (unfinished / "summary.json").write_text(json.dumps({**summary, "status": "interrupted"}))
    with pytest.raises(SystemExit) as exc:
        cli.main(TINY + ["--out", str(unfinished)])
    assert exc.value.code == 2
    assert f"continue it with: python -m experiments.train --resume {unfinished}" in capsys.readouterr().err


def test_a_larger_budget_extends_a_complete_run_exactly(tmp_path):
    args = ["--quiet", "--seeds", "1", "2", *tiny.FLAGS]  # constant step size: the budget may grow
    long, short = tmp_path / "long", tmp_path / "short"
    # 7 chunks against 5: the short run's last chunk (index 4) is evaluated only as its last.
    assert cli.main(args + ["--total-steps", str(7 * 256), "--out", str(long)]) == 0
    assert cli.main(args + ["--total-steps", str(5 * 256), "--out", str(short)]) == 0
    assert _summary(short)["status"] == "complete"
    assert cli.main(["--resume", str(short), "--quiet", "--total-steps", str(7 * 256)]) == 0
    _assert_same_run(short, long)


def test_a_one_seed_checkpoint_holds_its_real_lane_and_extends_exactly(tmp_path):
    """A lone seed runs beside a copy of itself; the checkpoint keeps only the seed, and the
    copy restored from it runs on exactly as before."""
    from sottac_jax.runs.checkpoints import Checkpointer

    args = ["--quiet", "--seeds", "1", *tiny.FLAGS]
    long, short = tmp_path / "long", tmp_path / "short"
    assert cli.main(args + ["--total-steps", str(4 * 256), "--out", str(long)]) == 0
    assert cli.main(args + ["--total-steps", str(2 * 256), "--out", str(short)]) == 0
    ckpt = Checkpointer(short)
    meta = ckpt._manager.item_metadata(ckpt.steps()[-1])["state"]
    ckpt.close()
    assert {tuple(m.shape)[0] for m in meta.values()} == {1}  # one lane, not the program's two
    assert cli.main(["--resume", str(short), "--quiet", "--total-steps", str(4 * 256)]) == 0
    _assert_same_run(short, long)


def test_evaluate_loads_the_final_state(reference, capsys):
    from sottac_jax.runs.evaluation import evaluate_run

    summary = _summary(reference)
    # The run's own final evaluation (its keys, its 16 episodes) from the checkpoint: the same numbers.
    own = evaluate_run(reference, episodes=16, stream=None)
    for lane, seed in zip(own["lanes"], summary["seeds"]):
        assert lane["seed"] == seed["seed"]
        assert lane["sampled"]["mean"] == pytest.approx(seed["final_return"], rel=1e-6)
        assert lane["greedy"]["mean"] == pytest.approx(seed["final_greedy_return"], rel=1e-6)
    assert evaluate_cli.main([str(reference), "--episodes", "20"]) == 0
    table = capsys.readouterr().out
    assert "checkpoint 200 (final, 51,200 env steps per seed)" in table
    result = json.loads((reference / "evaluation.json").read_text())
    assert result["episodes"] == 20 and [lane["seed"] for lane in result["lanes"]] == [1, 2]
    for lane in result["lanes"]:
        for mode in ("sampled", "greedy"):
            s = lane[mode]
            assert 0 < s["min"] <= s["mean"] <= s["max"] <= 500 and s["std"] >= 0
    again = evaluate_run(reference, episodes=20)
    assert again["lanes"] == result["lanes"]  # fresh episodes, the same each time
    assert not np.allclose([x["sampled"]["mean"] for x in again["lanes"]],
                           [x["sampled"]["mean"] for x in own["lanes"]])
    with pytest.raises(SystemExit) as exc:
        evaluate_cli.main([str(reference), "--checkpoint", "7"])
    assert exc.value.code == 2 and "no checkpoint 7" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        evaluate_cli.main([str(reference), "--video", "x.avi"])
    assert exc.value.code == 2 and "must end in .gif or .mp4" in capsys.readouterr().err


@pytest.mark.slow  # renders up to 1,000 frames; the video writer is checked in the default suite (test_video)
def test_evaluate_records_one_greedy_episode_per_seed(reference, tmp_path, capsys):
    from PIL import Image

    video = tmp_path / "cartpole.gif"
    assert evaluate_cli.main([str(reference), "--episodes", "2", "--video", str(video)]) == 0
    out = capsys.readouterr().out
    lengths = [int(n) for n in out.split("per seed (")[1].split(" frames)")[0].split(", ")]
    assert len(lengths) == 2 and all(2 <= n <= 501 for n in lengths)  # reset frame + at most 500 steps
    with Image.open(video) as gif:
        assert gif.size == (600, 400) and gif.n_frames > 1  # gymnasium's CartPole drawing
        # What the file holds is said: identical consecutive frames are merged into one.
        assert f"{video}: {gif.n_frames} frames" in out and gif.n_frames <= sum(lengths)


def test_checkpointer_round_trip_keeps_the_last_and_refuses_other_shapes(tmp_path):
    from sottac_jax.runs.checkpoints import Checkpointer, CheckpointError

    state = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "contacts": np.zeros((2, 0), np.int32),
             "key": np.array([[1, 2], [3, 4]], np.uint32)}
    ckpt = Checkpointer(tmp_path, keep=2)
    for step in (1, 2, 3):
        ckpt.save(step, {**state, "w": state["w"] + step}, {"chunk": step, "x": [1.5, None]})
    assert ckpt.steps() == [2, 3]
    back, loop = ckpt.restore(3, state)
    assert loop == {"chunk": 3, "x": [1.5, None]}
    assert back["w"].dtype == np.float32 and np.array_equal(back["w"], state["w"] + 3)
    assert back["contacts"].shape == (2, 0) and np.array_equal(back["key"], state["key"])
    with pytest.raises(CheckpointError, match=r"array .* is float32\[2, 3\], this run's is float32\[3, 3\]"):
        ckpt.restore(3, {**state, "w": np.zeros((3, 3), np.float32)})
    with pytest.raises(CheckpointError, match="holds 2 arrays, this run's state has 3"):
        ckpt.restore(3, {**state, "b": np.ones(2, np.float32)})
    ckpt.close()


@pytest.mark.slow  # a run stopped and resumed is checked in the default suite, and a sweep resumed (test_processes)
def test_a_sweep_stopped_twice_and_resumed_is_the_uninterrupted_sweep(tmp_path, monkeypatch):
    """In process: the progress callback sends the signal, as a Ctrl-C between chunks would.

    The checkout "moves" at every look (a new commit per call of ``git_commit``): each process must
    record the commit it started with, once, and the summary every process's, in order.
    """
    import itertools

    from sottac_jax.defaults import default_config
    from sottac_jax.runs import provenance
    from sottac_jax.runs.interrupts import RunInterrupted
    from sottac_jax.runs.run import RunOptions, resume, run_sweep

    config = default_config("cartpole", "acgn2", seeds=(1, 2), num_envs=4, rollout_steps=32, iterations_per_chunk=2,
                            eval_episodes=2, eval_every=2, final_eval_episodes=16, total_steps=12 * 256)
    grid = {"actor_lr": (3.0, 6.0), "critic_hidden": ((8,), (16,))}  # traced x static: two programs
    ref, run = tmp_path / "ref", tmp_path / "run"
    run_sweep(config, grid, ref, progress=False)
    looks = itertools.count()
    monkeypatch.setattr(provenance, "git_commit", lambda: f"commit-{next(looks)}")
    calls = {"n": 0}

    def stop_at(chunk):
        def progress_fn(steps, _):
            calls["n"] += 1
            if calls["n"] == chunk:
                os.kill(os.getpid(), signal.SIGINT)
        return progress_fn

    options = RunOptions(checkpoint_every=0)
    with pytest.raises(RunInterrupted) as exc:  # inside the first program
        run_sweep(config, grid, run, progress=False, progress_fn=stop_at(5), options=options)
    assert exc.value.exit_code == 130 and exc.value.step == 5
    assert _summary(run)["commits"] == ["commit-0"] and _summary(run)["provenance"]["git_commit"] == "commit-0"
    calls["n"] = 0
    with pytest.raises(RunInterrupted) as exc:  # inside the second
        resume(run, progress=False, progress_fn=stop_at(10), options=options)
    assert exc.value.step == 12 + 3
    summary = resume(run, progress=False, options=options)
    assert summary["status"] == "complete" and len(summary["resumes"]) == 2
    assert summary["commits"] == ["commit-0", "commit-1", "commit-2"] == _summary(run)["commits"]
    assert summary["provenance"]["git_commit"] == "commit-2"
    for name in ("metrics.csv", "sweep.csv", "config.json"):
        assert (run / name).read_bytes() == (ref / name).read_bytes(), name
    assert _comparable(_summary(run)) == _comparable(_summary(ref))


# Observation normalisation on: its running statistics are part of the state a checkpoint must hold.
NORMALIZED = dict(seeds=(1, 2), num_envs=4, rollout_steps=32, iterations_per_chunk=2, eval_episodes=2, eval_every=2,
                  final_eval_episodes=16, total_steps=12 * 256, normalize_obs=True, actor_schedule="constant")
NORMALIZED_CHUNK_STEPS = 2 * 128  # iterations per chunk x batch


class _Died(BaseException):
    """A process gone between chunks without a checkpoint (as after SIGKILL), raised from the progress callback."""


@pytest.fixture(scope="module")
def normalized_reference(tmp_path_factory) -> Path:
    from sottac_jax.defaults import default_config
    from sottac_jax.runs.run import run_experiment

    out = tmp_path_factory.mktemp("normalized") / "run"
    run_experiment(default_config("cartpole", "acgn2", **NORMALIZED), out, progress=False)
    return out


def _progress(stop_at: int | None = None, check=None, die: bool = False):
    """A progress callback: ``check(steps)`` at every chunk; at the ``stop_at``-th call SIGINT (a
    checkpoint, then ``RunInterrupted``) or, with ``die``, ``_Died`` (no checkpoint)."""
    calls = {"n": 0}

    def progress_fn(steps, _):
        calls["n"] += 1
        if check is not None:
            check(steps)
        if calls["n"] == stop_at:
            if die:
                raise _Died
            os.kill(os.getpid(), signal.SIGINT)
    return progress_fn


def test_a_run_with_normalized_observations_resumes_bit_for_bit(normalized_reference, tmp_path):
    from sottac_jax.defaults import default_config
    from sottac_jax.runs.interrupts import RunInterrupted
    from sottac_jax.runs.run import RunOptions, resume, run_experiment

    config, run = default_config("cartpole", "acgn2", **NORMALIZED), tmp_path / "run"
    assert config.normalize_obs
    options = RunOptions(checkpoint_every=0)
    with pytest.raises(RunInterrupted) as exc:
        run_experiment(config, run, progress=False, progress_fn=_progress(5), options=options)
    assert exc.value.step == 5
    assert resume(run, progress=False, options=options)["status"] == "complete"
    _assert_same_run(run, normalized_reference)


@pytest.mark.parametrize("env", ["reacher", pytest.param("Hopper-v5", marks=pytest.mark.slow)])
def test_a_native_physics_run_resumes_and_extends_bit_for_bit(env, tmp_path):
    """Reacher (brax's) and Hopper-v5 (Gymnasium's, its integration state and warm start) on native
    MuJoCo physics: a checkpoint holds every lane's envs exactly (mid-episode: 32-step rollouts of 50-step
    episodes; Hopper's end at random), so a run interrupted and resumed is the uninterrupted run, and one
    extended by ``resume(total_steps=...)`` is the longer run, byte for byte."""
    from sottac_jax.defaults import default_config
    from sottac_jax.runs.interrupts import RunInterrupted
    from sottac_jax.runs.run import RunOptions, resume, run_experiment

    fields = dict(NORMALIZED, total_steps=8 * 256, physics="native")
    config, options = default_config(env, "npg", **fields), RunOptions(checkpoint_every=0)
    ref, run, short = tmp_path / "ref", tmp_path / "run", tmp_path / "short"
    run_experiment(config, ref, progress=False)
    assert json.loads((ref / "config.json").read_text())["physics"] == "native"
    with pytest.raises(RunInterrupted):
        run_experiment(config, run, progress=False, progress_fn=_progress(3), options=options)
    assert resume(run, progress=False, options=options)["status"] == "complete"
    _assert_same_run(run, ref)
    run_experiment(config.replace(total_steps=4 * 256), short, progress=False)
    resume(short, total_steps=8 * 256, progress=False)
    assert (short / "metrics.csv").read_bytes() == (ref / "metrics.csv").read_bytes()


def test_the_streamed_metrics_hold_every_row_once_through_interrupts_and_resumes(normalized_reference, tmp_path):
    """SIGINT, resume, SIGINT, resume, a death without a checkpoint, resume: at every chunk of every
    process ``metrics.csv`` is the uninterrupted run's first rows, each once (read while it runs,
    before the run's last rewrite of the file)."""
    from sottac_jax.defaults import default_config
    from sottac_jax.runs.interrupts import RunInterrupted
    from sottac_jax.runs.run import RunOptions, resume, run_experiment

    ref = (normalized_reference / "metrics.csv").read_text().splitlines(keepends=True)
    rows_per_chunk = len(NORMALIZED["seeds"]) * NORMALIZED["iterations_per_chunk"]
    run = tmp_path / "run"
    looked = []

    def holds_the_first_rows(chunks: int):
        lines = (run / "metrics.csv").read_text().splitlines(keepends=True)
        assert lines == ref[:1 + chunks * rows_per_chunk], f"after chunk {chunks}: {len(lines) - 1} rows"
        looked.append(chunks)

    def check(steps):
        holds_the_first_rows(steps // NORMALIZED_CHUNK_STEPS)

    options = RunOptions(checkpoint_every=0)
    config = default_config("cartpole", "acgn2", **NORMALIZED)
    with pytest.raises(RunInterrupted) as exc:
        run_experiment(config, run, progress=False, progress_fn=_progress(3, check), options=options)
    assert exc.value.step == 3
    holds_the_first_rows(3)
    with pytest.raises(RunInterrupted) as exc:
        resume(run, progress=False, progress_fn=_progress(3, check), options=options)
    assert exc.value.step == 6
    holds_the_first_rows(6)
    with pytest.raises(_Died):  # two chunks past the checkpoint at 6, streamed, then gone
        resume(run, progress=False, progress_fn=_progress(2, check, die=True), options=options)
    holds_the_first_rows(8)
    assert _summary(run)["last_checkpoint"] == 6
    summary = resume(run, progress=False, progress_fn=_progress(check=check), options=options)
    assert summary["status"] == "complete"
    # The last resume started from chunk 6: its first look saw chunk 7's rows once, not the dead process's too.
    assert looked == [1, 2, 3, 3, 4, 5, 6, 6, 7, 8, 8, 7, 8, 9, 10, 11, 12]
    _assert_same_run(run, normalized_reference)


@pytest.mark.parametrize("env", ["cartpole", "Hopper-v5"])
def test_evaluating_more_or_less_often_changes_nothing_in_training(env, tmp_path):
    """The evaluations play their own envs from their own keys with the state as it is: a run that
    evaluates after every chunk and one that evaluates only at its end train the same lanes bit for
    bit (every training column of metrics.csv) to the same final evaluation. CartPole in one scanned
    program with normalised observations; Hopper-v5 on native physics, its envs stepped in C between
    the programs. So a study's trials may skip their periodic evaluations without changing a result."""
    import csv

    from sottac_jax.defaults import default_config
    from sottac_jax.runs.run import run_experiment

    fields = dict(NORMALIZED, total_steps=6 * 256, **({"physics": "native"} if env != "cartpole" else {}))
    often, once = tmp_path / "often", tmp_path / "once"
    run_experiment(default_config(env, "npg", **dict(fields, eval_every=1)), often, progress=False)
    run_experiment(default_config(env, "npg", **dict(fields, eval_every=1000)), once, progress=False)

    def rows(run):
        with open(run / "metrics.csv", newline="") as f:
            return list(csv.DictReader(f))
    a, b = rows(often), rows(once)
    assert len(a) == len(b) == 2 * 6 * 2  # seeds x chunks x iterations
    assert sum(r["eval_return"] != "" for r in a) == 2 * 6 and sum(r["eval_return"] != "" for r in b) == 2
    evals = {"eval_return", "eval_greedy_return"}
    for ra, rb in zip(a, b):
        assert {k: v for k, v in ra.items() if k not in evals} == {k: v for k, v in rb.items() if k not in evals}
    assert [s["final_return"] for s in _summary(often)["seeds"]] == [s["final_return"] for s in _summary(once)["seeds"]]
