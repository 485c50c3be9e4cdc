"""The speed page's generated blocks (``experiments.bench_pages``) and ``bench_train``'s medians."""

from __future__ import annotations

import json

import pytest

from experiments import bench_pages, bench_train


def _record(runs):
    return {"command": ["python", "-m", "experiments.bench_train"], "date": "2026-12-24T00:00:00+00:00",
            "machine": {"cpu": "CPU", "cpu_count": 2, "git_commit": "0123456789abcdef+dirty",
                        "load_average": [1.0, 1.0, 1.0], "load_average_end": [2.0, 2.0, 2.0]},
            "repeats": 2, "runs": runs,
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
