"""The results pages' tables: made from run folders, checked against the summary's own finals."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from experiments import results_table as command
from sottac_jax.actors.methods import METHODS
from sottac_jax.analysis import results_table

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

ROOT = Path(__file__).resolve().parent.parent
# Every results page with a generated table (the env pages: the paper's four and the MuJoCo suite's).
PAGES = sorted(p for p in (ROOT / "docs" / "results").glob("*.md")
               if "<!-- generated: python -m experiments.results_table" in p.read_text())
README = ROOT / "README.md"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A real five-seed CartPole run, one chunk, with one hyperparameter off its default."""
    out = tmp_path_factory.mktemp("results") / "vanilla"
    subprocess.run([sys.executable, "-m", "experiments.train", "--env", "cartpole", "--method", "vanilla",
                    "--seeds", "1", "2", "3", "4", "5", "--total-steps", "16384", "--actor-lr", "30",
                    "--quiet", "--out", str(out)],
                   cwd=ROOT, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True)
    return out


def table_rows(text: str) -> list[dict[str, str]]:
    """The table's rows, each cell under its column's heading."""
    cells = lambda ln: [c.strip() for c in ln.strip().strip("|").split("|")]  # noqa: E731
    lines = [ln for ln in text.splitlines() if ln.startswith("| ")]
    head = cells(lines[0])
    return [dict(zip(head, cells(ln), strict=True)) for ln in lines[1:]]


def num(cell: str) -> float:
    return float(cell.replace("−", "-").replace(",", "").strip("*"))


def test_the_table_gives_the_summarys_finals_with_the_sample_std(run_dir):
    summary = json.loads((run_dir / "summary.json").read_text())
    finals = np.array([s["final_return"] for s in summary["seeds"]])
    text = results_table.markdown([results_table.read_run(run_dir)])
    [row] = table_rows(text)
    method, mean_std, median, iqm, seeds, per_seed, budget, machine, cmd = (row[k] for k in (
        "method", "final return, mean ± std", "median", "IQM [95 % CI]", "seeds", "final per seed",
        "budget (steps per seed)", "machine, code", "command"))
    mean, std = (num(v) for v in mean_std.split(" ± "))
    # Within half of the last digit shown (a mean on a .x5 boundary rounds by its last bit).
    assert abs(mean - finals.mean()) <= 0.05 + 1e-9 and abs(std - finals.std(ddof=1)) <= 0.05 + 1e-9
    assert num(median) == pytest.approx(round(float(np.median(finals)), 1))
    value, low, high = (num(v) for v in re.match(r"(\S+) \[(\S+), (\S+)\]", iqm).groups())
    assert value == pytest.approx(round(float(sps.trim_mean(finals, 0.25)), 1)) and low <= value <= high
    assert [num(v) for v in per_seed.split(", ")] == pytest.approx([round(v, 1) for v in finals])
    assert seeds == "5: 1–5" and num(budget) == summary["budget_steps"] == 16384
    assert machine.startswith(summary["provenance"]["cpu"]) and summary["commits"][0][:7] in machine
    # The row names what is off the defaults, and its command makes the same run again.
    assert "not at its defaults: actor_lr=30.0" in method
    assert cmd == ("`python -m experiments.train --env cartpole --method vanilla --seeds 1 2 3 4 5 "
                   "--total-steps 16384 --actor-lr 30.0`")
    assert "ddof 1" in text and results_table.DEGENERATE not in text


@pytest.fixture
def few(run_dir, tmp_path) -> Path:
    """The same run folder cut to its first three seeds."""
    out = tmp_path / "few"
    shutil.copytree(run_dir, out)
    summary = json.loads((out / "summary.json").read_text())
    config = json.loads((out / "config.json").read_text())
    summary["seeds"], config["seeds"] = summary["seeds"][:3], config["seeds"][:3]
    (out / "summary.json").write_text(json.dumps(summary))
    (out / "config.json").write_text(json.dumps(config))
    return out


def test_the_machine_column_keeps_a_dirty_trees_mark(few):
    summary = json.loads((few / "summary.json").read_text())
    summary["commits"] = ["0123456789abcdef+dirty", "fedcba9876543210"]
    (few / "summary.json").write_text(json.dumps(summary))
    assert results_table.read_run(few).machine.endswith("code 0123456+dirty/fedcba9")


def test_below_five_seeds_the_iqm_and_interval_are_left_out_and_the_table_says_why(few):
    summary = json.loads((few / "summary.json").read_text())
    text = results_table.markdown([results_table.read_run(few)])
    [row] = table_rows(text)
    finals = np.array([s["final_return"] for s in summary["seeds"]])
    assert num(row["final return, mean ± std"].split(" ± ")[1]) == pytest.approx(round(finals.std(ddof=1), 1))
    assert row["IQM [95 % CI]"] == "–" and results_table.DEGENERATE in text


def test_only_a_complete_train_run_makes_a_row(run_dir, tmp_path):
    running = tmp_path / "running"
    shutil.copytree(run_dir, running)
    summary = json.loads((running / "summary.json").read_text())
    (running / "summary.json").write_text(json.dumps({**summary, "status": "running"}))
    with pytest.raises(ValueError, match="status 'running'"):
        results_table.read_run(running)
    summary["seeds"][1]["final_return"] = None
    (running / "summary.json").write_text(json.dumps({**summary, "status": "complete"}))
    with pytest.raises(ValueError, match=r"no final return for seeds \[2\]"):
        results_table.read_run(running)
    with pytest.raises(ValueError, match="not a run folder"):
        results_table.read_run(tmp_path / "nothing")


def test_the_block_is_replaced_and_the_rest_of_the_page_kept():
    page = "# Title\n\nintro\n\n<!-- generated: old -->\nold table\n<!-- end generated -->\n\nafter\n"
    new = results_table.replace_block(page, "cmd", "new table\n")
    assert new == "# Title\n\nintro\n\n<!-- generated: cmd -->\nnew table\n<!-- end generated -->\n\nafter\n"
    assert results_table.replace_block(new, "cmd", "new table\n") == new
    inserted = results_table.replace_block("# Title\n\ntext\n", "cmd", "t\n")
    assert inserted == "# Title\n\n<!-- generated: cmd -->\nt\n<!-- end generated -->\n\ntext\n"
    with pytest.raises(ValueError, match="no '<!-- end generated -->'"):
        results_table.replace_block("# T\n<!-- generated: x -->\nt\n", "cmd", "t\n")
    with pytest.raises(ValueError, match="2 '<!-- generated"):
        results_table.replace_block(page + page, "cmd", "t\n")


def test_the_command_writes_the_page_and_checks_it(few, tmp_path, capsys):
    run_dir = few
    page = tmp_path / "env.md"
    page.write_text("# Env\n\nabove\n\n<!-- generated: x -->\nstale\n<!-- end generated -->\n\nbelow\n")
    assert command.main([str(run_dir), "--out", str(page)]) == 0
    text = page.read_text()
    assert "stale" not in text and text.startswith("# Env\n\nabove\n\n") and text.endswith("\n\nbelow\n")
    assert f"<!-- generated: python -m experiments.results_table {run_dir} --out {page} -->" in text
    assert command.main([str(run_dir), "--out", str(page), "--check"]) == 0
    page.write_text(text.replace("below", "below, edited").replace("| vanilla", "| typed by hand"))
    assert command.main([str(run_dir), "--out", str(page), "--check"]) == 1
    assert "not up to date" in capsys.readouterr().err


def test_a_recorded_row_fills_in_only_a_method_no_run_folder_gives(few, tmp_path):
    """Run folders and a recorded file in one block: the folder's vanilla row supersedes the recorded
    vanilla, the recorded npg stays under its heading, and the summary reads both back."""
    recorded = tmp_path / "recorded.json"
    rows = [dict(method=m, seeds=[1, 2, 3], finals=[f, f + 1, f + 2], budget_steps=100, machine="m",
                 command=f"cmd {m}") for m, f in (("vanilla", 10.0), ("npg", 20.0))]
    recorded.write_text(json.dumps(dict(env="cartpole", source="s.", regenerate="r.", rows=rows)))
    page = tmp_path / "cartpole.md"
    page.write_text("# CartPole\n")
    assert command.main([str(few), "--recorded", str(recorded), "--out", str(page)]) == 0
    text = page.read_text()
    mine, theirs = text.split("**Recorded in earlier sessions")
    assert [r["method"].split(" ")[0] for r in table_rows(mine)] == ["vanilla"]
    assert [r["method"] for r in table_rows(theirs)] == ["npg"] and "cmd vanilla" not in text
    assert [r.method for r in results_table.page_rows(page)] == ["vanilla", "npg"]
    assert command.main([str(few), "--recorded", str(recorded), "--out", str(page), "--check"]) == 0


def test_measure_runs_each_record_again_by_its_own_command_and_writes_the_page(run_dir, tmp_path, capsys):
    """A record whose finals were overwritten comes back with the real ones: its row's command, run
    again, gives the run's numbers (same code, config and seeds), and the page is written from them."""
    record = tmp_path / "records" / "vanilla"
    shutil.copytree(run_dir, record)
    real = [s["final_return"] for s in json.loads((run_dir / "summary.json").read_text())["seeds"]]
    summary = json.loads((record / "summary.json").read_text())
    for s in summary["seeds"]:
        s["final_return"] = 123.0
    (record / "summary.json").write_text(json.dumps(summary))
    page = tmp_path / "cartpole.md"
    page.write_text("# CartPole\n")
    assert command.main([str(record), "--out", str(page)]) == 0
    assert "**123.0 ± 0.0**" in page.read_text()
    work = tmp_path / "work"
    assert command.main(["--measure", str(page), "--work", str(work)]) == 0
    assert [s["final_return"] for s in json.loads((record / "summary.json").read_text())["seeds"]] == real
    assert "123.0" not in page.read_text() and (work / "cartpole" / "0-vanilla" / "metrics.csv").exists()
    assert command.main([str(record), "--out", str(page), "--check"]) == 0
    with pytest.raises(SystemExit) as exit_info:  # its folder exists: a run would resume it, so nothing runs
        command.main(["--measure", str(page), "--work", str(work)])
    assert exit_info.value.code == 2 and "already exist" in capsys.readouterr().err


def test_every_results_page_is_what_its_command_gives():
    """The env pages and the README's summary (made from the pages' own sources) are up to date."""
    for page in PAGES + [README]:
        marker = re.search(r"<!-- generated: python -m experiments\.results_table (.*?) -->", page.read_text())
        assert marker, f"{page.name} has no generated table"
        argv = shlex.split(marker.group(1))
        old = Path.cwd()
        os.chdir(ROOT)
        try:
            assert command.main(argv + ["--check"]) == 0, f"{page.name} is stale: {marker.group(0)}"
        finally:
            os.chdir(old)


def test_the_summary_line_of_a_page_is_each_methods_mean_and_sample_std(tmp_path):
    rows = results_table.page_rows(ROOT / "docs" / "results" / "humanoid.md")  # recorded finals, and rows reported without them
    line = next(ln for ln in results_table.summary_markdown([("h.md", rows)]).splitlines() if ln.startswith("| [h"))
    cells = [c.strip() for c in line.strip("|").split("|")][1:]
    for method, cell in zip(METHODS, cells):
        row = next((r for r in rows if r.method == method), None)
        if row is None:
            assert cell == "–"
        elif not row.finals:
            assert cell.startswith(row.reported)
        else:
            x = np.asarray(row.finals)
            assert cell.startswith(f"{x.mean():,.1f} ± {x.std(ddof=1):,.1f} ({x.size} seeds")
    with pytest.raises(ValueError, match="no '<!-- generated"):
        (tmp_path / "p.md").write_text("# p\n")
        results_table.page_rows(tmp_path / "p.md")


def test_the_committed_cartpole_runs_are_at_todays_defaults():
    runs = sorted((ROOT / "docs" / "results" / "run-records" / "cartpole").iterdir())
    rows = [results_table.read_run(d) for d in runs]
    assert sorted(r.method for r in rows) == ["acgn1", "acgn2", "npg", "ppo", "trpo", "vanilla"]
    assert all(r.not_default == () and r.seeds == (42, 100, 2026, 777, 1234) for r in rows)


def test_a_kept_record_has_the_runs_learning_curve_and_the_page_draws_it(run_dir, tmp_path, capsys):
    """``--save-record`` keeps summary.json and config.json byte for byte and a curve.csv whose points
    are the run's periodic evaluations (metrics.csv's rows with one) at the chunk's wall-clock
    (timing.csv); ``--curves`` draws it and links it under the table, naming a record without one."""
    import csv

    from sottac_jax.analysis import curves

    record = tmp_path / "records" / "vanilla"
    assert command.main(["--save-record", str(run_dir), str(record)]) == 0
    for name in results_table.RECORD_FILES:
        assert (record / name).read_bytes() == (run_dir / name).read_bytes()
    with open(run_dir / "metrics.csv", newline="") as f:
        evals = [r for r in csv.DictReader(f) if r["eval_return"] != ""]
    with open(run_dir / "timing.csv", newline="") as f:
        wall = {int(r["env_steps"]): float(r["wall_s"]) for r in csv.DictReader(f)}
    with open(record / curves.CURVE_FILE, newline="") as f:
        kept = list(csv.DictReader(f))
    assert evals and len(kept) == len(evals)
    for k, m in zip(kept, evals):
        assert (int(k["seed"]), int(k["env_steps"])) == (int(m["seed"]), int(m["env_steps"]))
        assert float(k["eval_return"]) == float(m["eval_return"]) and float(k["train_return"]) == float(m["mean_return"])
        assert float(k["wall_s"]) == wall[int(m["env_steps"])]
    c = curves.read_curve(record)
    assert c.seeds == (1, 2, 3, 4, 5) and c.eval_return.shape == (5, len(evals) // 5)
    np.testing.assert_array_equal(c.eval_return[1], [float(m["eval_return"]) for m in evals if m["seed"] == "2"])

    bare = tmp_path / "records" / "bare"  # a record kept before records kept curves
    bare.mkdir()
    for name in results_table.RECORD_FILES:
        (bare / name).write_bytes((run_dir / name).read_bytes())
    page, figure = tmp_path / "cartpole.md", tmp_path / "curves" / "cartpole.png"
    figure.parent.mkdir()
    page.write_text("# CartPole\n")
    assert command.main([str(record), str(bare), "--out", str(page), "--curves", str(figure)]) == 0
    text = page.read_text()
    assert figure.stat().st_size > 0 and "](curves/cartpole.png)" in text
    assert f"--out {page} --curves {figure} -->" in text and "Not drawn: vanilla (a record kept before" in text
    assert command.main([str(record), str(bare), "--out", str(page), "--curves", str(figure), "--check"]) == 0
    figure.unlink()  # the figure is part of the page: gone, the page is stale
    assert command.main([str(record), str(bare), "--out", str(page), "--curves", str(figure), "--check"]) == 1

    before = page.read_text()
    with pytest.raises(SystemExit) as exit_info:  # no record has a curve: nothing to draw, nothing written
        command.main([str(bare), "--out", str(page), "--curves", str(figure)])
    assert exit_info.value.code == 2 and "--save-record" in capsys.readouterr().err
    assert page.read_text() == before and not figure.exists()
    for bad in (["--save-record", str(tmp_path / "nowhere"), str(tmp_path / "r")],   # not a run folder
                [str(record), "--curves", str(figure)],                               # no --out
                [str(record), "--out", str(page), "--curves", str(tmp_path / "c.svg")]):  # not a .png
        with pytest.raises(SystemExit) as exit_info:
            command.main(bad)
        assert exit_info.value.code == 2, bad
    assert not (tmp_path / "r").exists()
