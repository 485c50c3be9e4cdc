"""The speed page's generated blocks (``experiments.bench_pages``), ``bench_train``'s medians and the
other bench commands' tables, each from a hand-built record (nothing is timed)."""

from __future__ import annotations

import importlib
import json
import re
from pathlib import Path

import pytest

from experiments import (bench_compile, bench_curvature, bench_lunarlander, bench_pages, bench_physics, bench_sweep,
                         bench_train)

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"<!-- generated: python -m experiments\.(bench_\w+) --page (\S+) --record (\S+) -->\n(.*?)\n"
                   + re.escape(bench_pages.PAGE_END), re.S)
# Every results page with a block generated from a benchmark record.
SPEED_PAGES = sorted(p for p in (ROOT / "docs" / "results").glob("*.md") if BLOCK.search(p.read_text()))


def _head(command, **figures):
    return {"command": ["python", "-m", f"experiments.{command}"], "date": "2026-12-24T00:00:00+00:00",
            "machine": {"cpu": "CPU", "cpu_count": 2, "git_commit": "0123456789abcdef+dirty",
                        "load_average": [1.0, 1.0, 1.0], "load_average_end": [2.0, 2.0, 2.0]}, **figures}


def _record(runs):
    return {**_head("bench_train"), "repeats": 2, "runs": runs,
            "configs": {p: {"env": "Hopper-v5", "method": "ppo", "seeds": 5, "steps": 16384, "num_envs": 16,
                            "rollout_steps": 128, "budget_steps": 1_000_000} for p in ("native", "mjx")}}


def _run(physics, compile_s, rate, parts=None):
    out = {"physics": physics, "compile_s": compile_s, "wall_s": 1.0, "env_steps_per_s": rate / 2,
           "train_env_steps_per_s": rate, "mean_final_return": 0.0}
    if parts:
        out["parts"] = dict(zip(("rollout_s", "update_s", "eval_s"), parts), env_steps=1_000_000)
    return out


def test_medians_parts_and_projection():
    record = _record([_run("native", 10.0, 10_000, (70.0, 20.0, 5.0)), _run("mjx", 30.0, 2_000),
                      _run("native", 12.0, 12_000, (80.0, 30.0, 5.0)), _run("mjx", 40.0, 4_000)])
    med = bench_train.summarize(record)
    assert med["native"]["compile_s"] == 11.0 and med["native"]["train_env_steps_per_s"] == 11_000
    assert med["native"]["us_per_step"] == {"rollout_s": 75.0, "update_s": 25.0, "eval_s": 5.0}
    assert "us_per_step" not in med["mjx"]  # a scan-stepped run has no collector clocks
    assert med["mjx"]["projected_budget_s"] == pytest.approx(35.0 + 5 * 1_000_000 / 3_000)
    text = bench_train.page_markdown(record, "docs/results/speed/bench_train-Hopper-v5.json")
    assert "| native | 11.0 | 5,500 | 11,000 | 75 / 25 / 5 |" in text
    assert "| mjx |" in text and "0.27×" in text  # mjx's 1,500 against native's 5,500
    assert "(code 0123456+dirty)" in text and "(speed/bench_train-Hopper-v5.json)" in text


def test_varying_the_method_takes_each_methods_own_defaults():
    """``--vary method=ppo,acgn2``: each a run of that method as ``train`` would make it (its env
    defaults: ACGN2's actor step and damping, PPO's clip), not the first method's with another name."""
    from sottac_jax.defaults import default_config

    built = bench_train.varied_configs("Hopper-v5", "trpo", "method", ["ppo", "acgn2"], seeds=(1, 2))
    assert built == [default_config("Hopper-v5", m, seeds=(1, 2)).validate() for m in ("ppo", "acgn2")]
    assert built[0].actor_lr != built[1].actor_lr
    other = bench_train.varied_configs("Hopper-v5", "trpo", "curvature_subsample", [1, 5])
    assert [c.method for c in other] == ["trpo", "trpo"] and [c.curvature_subsample for c in other] == [1, 5]
    record = _record([_run("native", 10.0, 10_000)])
    record["configs"] = {label: {**record["configs"]["native"], "method": m}
                         for label, m in (("method=ppo", "ppo"), ("method=acgn2", "acgn2"))}
    record["runs"] = [{**_run("native", 10.0, 10_000), "physics": label} for label in record["configs"]]
    assert "Hopper-v5 / ppo / acgn2, 5 seeds" in bench_train.page_markdown(record, "r.json")


def test_write_page_replaces_only_its_block(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    record = tmp_path / "rec.json"
    record.write_text(json.dumps({"x": 1}))
    mark = bench_pages.marker("bench_x", "page.md", "rec.json")
    other = bench_pages.marker("bench_y", "page.md", "rec.json")
    (tmp_path / "page.md").write_text(f"head\n{mark}\nold\n{bench_pages.PAGE_END}\nmiddle\n{other}\nkept\n"
                                      f"{bench_pages.PAGE_END}\ntail\n")
    bench_pages.write_page("bench_x", "page.md", "rec.json", lambda rec, path: f"new {rec['x']} {path}")
    assert (tmp_path / "page.md").read_text() == (f"head\n{mark}\nnew 1 rec.json\n{bench_pages.PAGE_END}\nmiddle\n"
                                                  f"{other}\nkept\n{bench_pages.PAGE_END}\ntail\n")
    with pytest.raises(SystemExit, match="has no line"):
        bench_pages.write_page("bench_z", "page.md", "rec.json", lambda rec, path: "")


def test_curvature_cells_are_build_apply_and_apply_over_the_gradient():
    def timing(k):  # k times the gradient's seconds in every round
        return {"compile_s": 1.0, "inner": 2, "samples_s": [k * 1e-5, k * 3e-5]}

    policy = "LinearSoftmax 4→2"
    rows = [{"policy": policy, "n": 2048, "quantity": "gradient", "build_apply": timing(1), "apply": None}]
    rows += [{"policy": policy, "n": 2048, "quantity": q, "build_apply": timing(b), "apply": timing(a)}
             for q, b, a in (("h1", 2, 1), ("h2", 1.5, 0.5), ("fisher", 2, 1), ("acgn1", 3, 2), ("acgn2", 1, 1))]
    record = _head("bench_curvature", jax="0.0", device="cpu (cpu)", repeats=2, inner=2, min_time_s=0.25, rows=rows)
    text = bench_curvature.page_markdown(record, "docs/results/speed/bench_curvature.json")
    assert "| policy | N | gradient ms | h1 | h2 | fisher | acgn1 | acgn2 |" in text
    assert ("| LinearSoftmax 4→2 | 2048 | 0.0200 | 2.00× / 1.00× | 1.50× / 0.50× | 2.00× / 1.00× | "
            "3.00× / 2.00× | 1.00× / 1.00× |") in text
    assert ("Missed: LinearSoftmax 4→2 N=2048 acgn1 build+apply 3.00×; "
            "LinearSoftmax 4→2 N=2048 acgn1 apply 2.00×") in text


def test_compile_row_sums_the_programs_without_the_pieces():
    record = _head("bench_compile", env="cartpole", method="acgn2", seeds=[42, 100], devices=1, num_envs=16,
                   rollout_steps=128, iterations_per_chunk=8, repeats=2, pieces=True,
                   bare_loop_s=[5.0, 5.0], first_compile_s=[9.0, 11.0],
                   seconds={"the run's programs: lowered": [2.0, 4.0], "init": [1.0, 1.0], "chunk": [4.0, 6.0],
                            "evaluate": [2.0, 2.0], "piece: reset alone": [7.0, 7.0]})
    text = bench_compile.page_markdown(record, "docs/results/speed/bench_compile-cartpole.json")
    assert "| env | lowered | init | chunk | evaluate | piece: reset alone | lowered, then compiled" in text
    assert ("| cartpole | 3.0 s | 1.0 s | 5.0 s | 2.0 s | 7.0 s | 11.0 s | **10.0 s** | 5.0 s | "
            "**2.00×** (2.20×) |") in text


def test_physics_rows_are_medians_against_mjx():
    record = _head("bench_physics", num_envs=64, steps=200, repeats=3, threads=[1], peak_rss_mib=700.0, results={
        "humanoid": {"frame_skip": 5, "mjx_compile_s": {"init": 17.6, "step": 19.5},
                     "rates": {"native nthread=1": [10_000, 12_000, 11_000], "mjx": [5_000, 6_000, 5_500]}}})
    text = bench_physics.page_markdown(record, "docs/results/speed/bench_physics.json")
    assert "| env | native nthread=1 | mjx | MJX compile (init, step) |" in text
    assert "| humanoid | 11,000 (2.00× mjx) | 5,500 | 17.6 s, 19.5 s |" in text


def test_sweep_rows_and_medians():
    def run(kind, repeat, lanes, compile_s, rate):
        return {"run": kind, "repeat": repeat, "lanes": lanes, "devices": 2, "compile_s": compile_s, "wall_s": 0.5,
                "env_steps_per_s": rate, "peak_rss_mib": 696.0}

    record = _head("bench_sweep", env="cartpole", method="acgn2", seeds=5, points=16, steps_per_lane=131_072, repeats=2,
                   runs=[run("train", 0, 5, 10.0, 800_000), run("sweep", 0, 80, 12.0, 1_000_000),
                         run("train", 1, 5, 11.0, 900_000), run("sweep", 1, 80, 14.0, 1_200_000)])
    text = bench_sweep.page_markdown(record, "docs/results/speed/bench_sweep-cartpole.json")
    assert "| train 0 | 5 | 2 | 10.0 | 0.50 | 800,000 | 696 |" in text and "| sweep 1 | 80 | 2 | 14.0 |" in text
    assert ("Medians: train 850,000, sweep 1,100,000 env-steps/s, ratio 1.29; compile 10.5 s (train), "
            "13.0 s (sweep).") in text


def test_lunarlander_rows_and_the_best_of_each():
    def run(raw, trainer):
        return {"raw_env_steps_per_s": raw, "trainer_env_steps_per_s": trainer, "rollout_s": 0.6, "update_s": 0.3,
                "elapsed_s": 1.0}

    record = _head("bench_lunarlander", env="lunarlander", method="acgn2", seeds=5, num_envs=16, total_envs=80,
                   workers=2, chunks=2, repeats=2, raw_vector_steps=2048, trainer_env_steps=163_840, compile_s=8.2,
                   runs=[run(10_000, 8_000), run(12_000, 7_000)])
    text = bench_lunarlander.page_markdown(record, "docs/results/speed/bench_lunarlander.json")
    assert "| 0 | 10,000 | 8,000 | 0.80 | 60% / 30% |" in text and "| 1 | 12,000 | 7,000 | 0.58 |" in text
    assert "| best | **12,000** | **8,000** | **0.67** | |" in text and "compile (incl. worker start) 8.2 s" in text


def test_the_speed_pages_exist():
    assert ROOT / "docs" / "results" / "speed.md" in SPEED_PAGES


@pytest.mark.parametrize("page", SPEED_PAGES, ids=lambda p: p.name)
def test_every_generated_speed_table_is_its_record(page, monkeypatch):
    """Each block is what its command's ``--page`` writes from the committed record: no hand edits, no
    record missing, no block left stale by a changed renderer."""
    monkeypatch.chdir(ROOT)
    for command, page_arg, record, body in BLOCK.findall(page.read_text()):
        assert page_arg == page.relative_to(ROOT).as_posix()
        module = importlib.import_module(f"experiments.{command}")
        assert module.page_markdown(json.loads(Path(record).read_text()), record) == body, (command, record)
