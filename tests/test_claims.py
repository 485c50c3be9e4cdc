"""The claims' verdicts on runs made up so that the answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from sottac_jax.analysis import claims
from sottac_jax.config import TrainConfig

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

METHODS = ("vanilla", "npg", "acgn1", "acgn2")


def _run(level: float, n: int = 6, spread: float = 1.0, time: float = 1.0, rejected: float = 0.0, fall=False):
    """A method's run: training return rising to ``level`` (+ a seed's offset), chunks of ``time`` s."""
    rows, seeds = [], []
    for s in range(n):
        off = spread * (s - (n - 1) / 2)
        for i in range(8):
            # Evaluations after iterations 0, 3, 7: a low start, the level, then the level or a fall.
            ev = {0: -10.0, 3: level + off, 7: 0.0 if fall else level + off}.get(i)
            rows.append({"seed": s, "iteration": i, "env_steps": 100 * (i + 1),
                         "mean_return": (level + off) * (i + 1) / 8, "rejected": rejected, "eval_return": ev})
        seeds.append({"seed": s, "final_return": 0.0 if fall else level + off})
    timing = [{"chunk_s": 2 * time * (1 + 0.01 * c)} for c in range(6)]
    return {"config": TrainConfig(iterations_per_chunk=2), "summary": {"seeds": seeds}, "rows": rows,
            "timing": timing}


def _by_claim(found):
    return {(c["claim"], c["text"][:20], c["env"]): c for c in found}


def test_an_ordered_grid_holds_and_a_reversed_one_does_not():
    ordered = {"cartpole": {"vanilla": _run(10, time=1), "npg": _run(20, time=2), "acgn1": _run(30, time=4),
                            "acgn2": _run(40, time=3)}}
    found = claims.evaluate_claims(ordered, {"cartpole": 10})
    verdicts = {c["claim"]: c["verdict"] for c in found if c["claim"] != 5 or "runtime" in c["text"]}
    assert verdicts == {1: "holds", 4: "holds", 5: "holds", 6: "holds"}
    reversed_ = {"cartpole": {m: _run(v) for m, v in zip(METHODS, (40, 30, 20, 10))}}
    one = [c for c in claims.evaluate_claims(reversed_, {"cartpole": 10}) if c["claim"] == 1][0]
    assert one["verdict"] == "does not hold"
    assert [p["verdict"] for p in one["parts"]] == ["does not hold"] * 3


def test_seeds_that_cannot_separate_are_inconclusive_and_say_how_many_would():
    noisy = {"cartpole": {m: _run(10 + 0.5 * i, n=3, spread=5.0) for i, m in enumerate(METHODS)}}
    one = [c for c in claims.evaluate_claims(noisy, {"cartpole": 10}) if c["claim"] == 1][0]
    assert one["verdict"] == "inconclusive"
    assert all(p["seeds_needed"] >= claims.MIN_SEEDS for p in one["parts"])
    three = claims.greater(np.array([3.0, 4.0, 5.0]), np.array([0.0, 1.0, 2.0]))
    assert three["p"] == pytest.approx(0.05) and three["verdict"] == "inconclusive"  # 1 / C(6, 3): not below


def test_stability_rejections_and_collapse():
    runs = {"cartpole": {"acgn2": _run(40, rejected=0.1)}, "reacher": {"acgn2": _run(40, fall=True)},
            "humanoid": {"acgn2": _run(40)}}
    six = [c for c in claims.evaluate_claims(runs, {}) if c["claim"] == 6][0]
    by_env = {p["env"]: p for p in six["parts"]}
    assert six["verdict"] == "does not hold"
    assert by_env["cartpole"]["verdict"] == "does not hold" and by_env["cartpole"]["rejected_fraction"] == pytest.approx(0.1)
    assert by_env["reacher"]["collapsed_seeds"] == list(range(6))
    assert by_env["humanoid"]["verdict"] == "holds"


def test_results_markdown_has_a_row_per_claim_and_the_rule():
    grid = {"cartpole": {m: _run(10 * (i + 1)) for i, m in enumerate(METHODS)},
            "humanoid": {m: _run(10 * (4 - i), spread=1 + 3 * (m == "acgn2")) for i, m in enumerate(METHODS)}}
    found = claims.evaluate_claims(grid, {"cartpole": 10, "humanoid": 1000})
    text = claims.results_markdown(found, list(range(6)), {"cartpole": 800, "humanoid": 800})
    assert "one-sided" in text and "6 per method" in text
    assert text.count("\n| ") - 1 == len(found)  # the header row, then one per claim
    assert {c["claim"] for c in found} == {1, 3, 4, 5, 6}


def test_reproduce_quick_writes_the_figures_and_a_row_per_claim(tmp_path):
    """The paper's quick grid on all four environments: both figures, each env's comparison tables, a
    row per claim (claims 2 and 3 are reacher's and humanoid's), every run complete."""
    import json

    from experiments import reproduce

    out = tmp_path / "paper"
    assert reproduce.main(["--quick", "--quiet", "--out", str(out)]) == 0
    for name in ("figure1.png", "figure2.png", "RESULTS.md", "claims.json"):
        assert (out / name).exists(), name
    found = json.loads((out / "claims.json").read_text())["claims"]
    assert {c["claim"] for c in found} == {1, 2, 3, 4, 5, 6}
    assert {c["env"] for c in found if c["claim"] == 2} == {"reacher"}
    assert {c["env"] for c in found if c["claim"] == 3} == {"humanoid"}
    text = (out / "RESULTS.md").read_text()
    assert text.count("\n| ") - 1 == len(found) and "2 per method" in text
    for env in reproduce.ENVS:
        for name in ("comparison.csv", "comparison.md", "comparison.json", "learning_curves.png", "runtime.png"):
            assert (out / env / name).exists(), f"{env}/{name}"
        for method in ("vanilla", "npg", "acgn1", "acgn2"):
            assert json.loads((out / env / method / "summary.json").read_text())["status"] == "complete"
            phases = json.loads((out / env / method / "phases.json").read_text())  # through each env's driver
            assert phases["lanes"] == 2 and phases["repeats"] == 1, (env, method)
            assert all(phases[k] > 0 for k in ("rollout_s", "critic_s", "update_s", "iteration_s")), (env, method)
            assert phases["actor_s"] == max(phases["update_s"] - phases["critic_s"], 0.0)
            assert phases["iteration_s"] == phases["rollout_s"] + phases["update_s"]
