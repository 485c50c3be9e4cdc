"""One run over two processes on this machine (gloo collectives): a lane gives one process's numbers."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys

import pytest

from experiments import train as train_cli
from sottac_jax.defaults import default_config
from sottac_jax.runs.run import resume, run_sweep
from tiny import CHUNK_STEPS, FLAGS, TINY  # the programs are tiny.py's

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

STEPS = 2 * CHUNK_STEPS  # two chunks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(argv: list[str], timeout: float = 300) -> list[subprocess.CompletedProcess]:
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-m", *argv, "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    return [_finished(p, timeout, procs) for p in procs]


def _finished(proc: subprocess.Popen, timeout: float, group: list[subprocess.Popen] = ()) -> subprocess.CompletedProcess:
    """``proc``'s output once it exits; past ``timeout`` every process of ``group`` is killed (none is
    left running after a failed test) and the timeout raised with what ``proc`` had printed."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        for p in group or [proc]:
            p.kill()
        out, err = proc.communicate()
        raise subprocess.TimeoutExpired(proc.args, timeout, out, err) from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_a_sweep_over_two_processes_is_bit_for_bit_one_process_and_resumes_on_one(tmp_path):
    """Four lanes (two points × two seeds), two on each process's device (the program of tiny.py's
    two-lane runs, from the session's compilation cache): process 0 writes the files, which are one
    process's; its checkpoint continues on one process exactly."""
    seeds, grid = (42, 100), {"actor_lr": (3.0, 6.0)}
    laid = tmp_path / "laid"
    procs = _two_processes(["experiments.sweep", "--env", "cartpole", "--method", "acgn2", "--seeds", "42", "100",
                            "--grid", "actor_lr=3,6", "--total-steps", str(STEPS), "--quiet", "--out", str(laid),
                            *FLAGS])
    for p in procs:
        assert p.returncode == 0, p.stderr
    assert "wrote" in procs[0].stdout and "wrote" not in procs[1].stdout  # (gloo prints its connection there)
    summary = json.loads((laid / "summary.json").read_text())
    assert (summary["processes"], summary["devices"], summary["lanes"]) == (2, 2, 4)

    config = default_config("cartpole", "acgn2", seeds=seeds, total_steps=2 * STEPS, **TINY)
    one = run_sweep(config, grid, tmp_path / "one", progress=False)  # four chunks in one go
    one_rows = _rows(tmp_path / "one" / "metrics.csv")
    laid_rows = _rows(laid / "metrics.csv")
    assert len(laid_rows) == 4 * config.num_iterations // 2
    two_chunks = {(r["seed"], r["iteration"], r["hp_actor_lr"]) for r in laid_rows}
    assert laid_rows == [r for r in one_rows if (r["seed"], r["iteration"], r["hp_actor_lr"]) in two_chunks]

    # The checkpoint holds the four real lanes, not a layout's padding: one process continues it.
    resumed = resume(laid, total_steps=2 * STEPS, progress=False)
    assert resumed["devices"] == 1
    assert _rows(laid / "metrics.csv") == one_rows
    assert resumed["points"] == one["points"]


def test_an_existing_folder_stops_every_process_with_exit_2(tmp_path):
    (tmp_path / "run").mkdir()
    procs = _two_processes(["experiments.train", "--out", str(tmp_path / "run"), "--quiet"], timeout=120)
    assert [p.returncode for p in procs] == [2, 2], [p.stderr for p in procs]
    assert "already exists" in procs[0].stderr and "process 0 refused the output folder" in procs[1].stderr
    assert list((tmp_path / "run").iterdir()) == []


@pytest.mark.slow
def test_host_stepped_lanes_over_two_processes_are_bit_for_bit_one_process(tmp_path):
    """LunarLander: each process steps the gymnasium envs of its own three lanes."""
    pytest.importorskip("gymnasium")
    argv = ["experiments.sweep", "--env", "lunarlander", "--method", "acgn2", "--seeds", "42", "100", "7",
            "--grid", "actor_lr=3,6", "--total-steps", str(STEPS), "--quiet", "--no-compile-cache", *FLAGS]
    procs = _two_processes(argv + ["--out", str(tmp_path / "laid")])
    for p in procs:
        assert p.returncode == 0, p.stderr
    config = default_config("lunarlander", "acgn2", seeds=(42, 100, 7), total_steps=STEPS, **TINY)
    one = run_sweep(config, {"actor_lr": (3.0, 6.0)}, tmp_path / "one", progress=False)
    assert _rows(tmp_path / "laid" / "metrics.csv") == _rows(tmp_path / "one" / "metrics.csv")
    assert json.loads((tmp_path / "laid" / "summary.json").read_text())["points"] == one["points"]


@pytest.mark.slow
@pytest.mark.parametrize("env", ["reacher", "Hopper-v5"])
def test_native_physics_lanes_over_two_processes_are_one_process_and_resume_on_one(env, tmp_path):
    """brax's Reacher and Gymnasium's Hopper on native MuJoCo: each process steps its own three lanes'
    envs, and the checkpoint (every lane's envs, gathered) continues on one process as one process's run
    of the whole budget."""
    argv = ["experiments.sweep", "--env", env, "--physics", "native", "--method", "npg", "--seeds", "42",
            "100", "7", "--grid", "actor_lr=3,6", "--total-steps", str(STEPS), "--quiet", "--no-compile-cache",
            *FLAGS]
    laid = tmp_path / "laid"
    procs = _two_processes(argv + ["--out", str(laid)])
    for p in procs:
        assert p.returncode == 0, p.stderr
    assert json.loads((laid / "summary.json").read_text())["processes"] == 2
    config = default_config(env, "npg", physics="native", seeds=(42, 100, 7), total_steps=2 * STEPS, **TINY)
    one = run_sweep(config, {"actor_lr": (3.0, 6.0)}, tmp_path / "one", progress=False)
    one_rows = _rows(tmp_path / "one" / "metrics.csv")
    iters = {r["iteration"] for r in _rows(laid / "metrics.csv")}
    assert _rows(laid / "metrics.csv") == [r for r in one_rows if r["iteration"] in iters]
    resumed = resume(laid, total_steps=2 * STEPS, progress=False)
    assert _rows(laid / "metrics.csv") == one_rows and resumed["points"] == one["points"]


@pytest.mark.parametrize("argv, message", [
    (["--coordinator", "127.0.0.1:1234"], "together"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"], "--process-id must be in [0, 2)"),
    (["--num-processes", "0", "--process-id", "0", "--coordinator", "h:1"], "--num-processes must be a positive"),
    (["--distributed", "--coordinator", "127.0.0.1:1234"], "not both"),
])
def test_bad_process_flags_exit_2_and_write_nothing(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        train_cli.main(["--out", str(tmp_path / "run"), *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_distributed_without_a_launcher_exits_2(tmp_path):
    # A fresh process: jax.distributed must start before JAX does, which this one already has.
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_", "PMI_"))}
    proc = subprocess.run([sys.executable, "-m", "experiments.train", "--distributed", "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "found no cluster launcher" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists()


def test_the_process_flags_are_in_help(capsys):
    with pytest.raises(SystemExit):
        train_cli.main(["--help"])
    out = capsys.readouterr().out
    assert all(f in out for f in ("--distributed", "--coordinator", "--num-processes", "--process-id"))


def test_the_collectives_over_two_processes_of_two_devices_give_every_process_the_same_values():
    """``agree`` (process 0's values), ``gather_lanes`` (each process's lanes in process order) and
    ``to_host`` (a lane array over all four devices) in the layout that hung a refused --out, two CPU
    devices per process (tests/collectives_probe.py)."""
    port = _free_port()
    probe = os.path.join(os.path.dirname(__file__), "collectives_probe.py")
    procs = [subprocess.Popen([sys.executable, probe, str(port), str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    for r in [_finished(p, 120, procs) for p in procs]:
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout.strip().splitlines()[-1]) == {
            "agree": [1, 7],
            "gather_lanes": [0, 1, 2, 10, 11, 12],
            "to_host": [[0, 1, 2], [100, 101, 102], [10, 11, 12], [110, 111, 112]],
        }
