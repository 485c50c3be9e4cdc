"""Aggregates across tasks: normalised scores from run records, rliable's estimates, the command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as sps

from experiments import aggregate as aggregate_cli
from sottac_jax import stats
from sottac_jax.analysis import aggregate

REFERENCE = {"A": {"random": 10.0, "published": 110.0, "published_source": "a paper"},
             "B": {"random": -50.0, "published": 50.0, "published_source": "another"}}
FINALS = {("A", "x"): {1: 60.0, 2: 110.0, 3: 10.0, 9: 0.0}, ("A", "y"): {1: 35.0, 2: 60.0, 3: 85.0},
          ("B", "x"): {1: 0.0, 2: 25.0, 3: -50.0}, ("B", "y"): {1: 50.0, 2: -25.0, 3: 0.0, 7: 1.0}}


def _records(tmp_path):
    for (env, method), finals in FINALS.items():
        folder = tmp_path / env / method
        folder.mkdir(parents=True)
        seeds = [{"seed": s, "final_return": r} for s, r in finals.items()]
        (folder / "summary.json").write_text(json.dumps({"seeds": seeds}))
    return tmp_path


def test_scores_are_normalised_per_task_on_the_seeds_every_record_has(tmp_path):
    scores = aggregate.normalised_scores(_records(tmp_path), ["A", "B"], ["x", "y"], REFERENCE)
    assert scores.seeds == (1, 2, 3)
    np.testing.assert_array_equal(scores.methods["x"], [[0.5, 0.5], [1.0, 0.75], [0.0, 0.0]])
    np.testing.assert_array_equal(scores.methods["y"], [[0.25, 1.0], [0.5, 0.25], [0.75, 0.5]])
    with pytest.raises(ValueError, match="no reference scores"):
        aggregate.normalised_scores(tmp_path, ["A", "B"], ["x"], {"A": REFERENCE["A"]})
    with pytest.raises(ValueError, match="no run record for A/z"):
        aggregate.normalised_scores(tmp_path, ["A"], ["z"], REFERENCE)


def test_the_aggregates_are_rliables_estimates_with_seeded_intervals(tmp_path, monkeypatch):
    monkeypatch.setattr(aggregate, "REPS", 500)
    monkeypatch.setattr(aggregate, "PAIR_REPS", 200)
    monkeypatch.setattr(aggregate, "PROFILE_REPS", 200)
    scores = aggregate.normalised_scores(_records(tmp_path), ["A", "B"], ["x", "y"], REFERENCE)
    result = aggregate.aggregates(scores)
    for m, x in scores.methods.items():
        e = result["methods"][m]
        assert e["iqm"]["value"] == pytest.approx(sps.trim_mean(x.ravel(), 0.25))
        assert e["mean"]["value"] == pytest.approx(x.mean())
        assert e["median"]["value"] == pytest.approx(np.median(x.mean(axis=0)))  # of the tasks' means
        for name in ("iqm", "mean", "median"):
            assert e[name]["low"] <= e[name]["value"] <= e[name]["high"]
    (pair,) = result["improvement"]
    per_task = [stats.probability_of_improvement(scores.methods["x"][:, j], scores.methods["y"][:, j]) for j in (0, 1)]
    assert (pair["x"], pair["y"]) == ("x", "y") and pair["value"] == pytest.approx(np.mean(per_task))
    # the profile at τ is the fraction of all runs above it
    taus = np.asarray(result["taus"])
    fraction = [(scores.methods["x"] > t).mean() for t in taus]
    np.testing.assert_allclose(result["profiles"]["x"]["fraction"], fraction)
    assert aggregate.aggregates(scores) == result  # the same page each time


@pytest.mark.run
def test_a_random_policys_return_is_gymnasiums_random_return_on_the_same_task():
    """On Hopper-v5 the port's envs give the return Gymnasium's own give to uniform actions: the two
    means over 40 episodes each lie within a few standard errors (different draws, same distribution)."""
    import gymnasium

    measured = aggregate.random_return("Hopper-v5", episodes=40, seed=3)
    assert measured == aggregate.random_return("Hopper-v5", episodes=40, seed=3)
    env = gymnasium.make("Hopper-v5")
    env.action_space.seed(0)
    theirs = []
    for i in range(40):
        env.reset(seed=i)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + r, terminated or truncated
        theirs.append(total)
    se = np.hypot(measured["std"], np.std(theirs, ddof=1)) / np.sqrt(40)
    assert abs(measured["mean"] - np.mean(theirs)) < 4 * se
    with pytest.raises(ValueError, match="steps inside JAX"):
        aggregate.random_return("cartpole", episodes=2)


@pytest.mark.parametrize("argv, message", [
    ([], "give --envs, --methods and --page"),
    (["--measure-random", "nope"], "no published figure for nope"),
    (["--measure-random", "Hopper-v5", "--episodes", "1"], "at least 2"),
])
def test_bad_aggregates_exit_2(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        aggregate_cli.main(argv + ["--reference", str(tmp_path / "ref.json")])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_command_writes_the_pages_block_its_figure_and_numbers(tmp_path, monkeypatch):
    monkeypatch.setattr(aggregate, "REPS", 200)
    monkeypatch.setattr(aggregate, "PAIR_REPS", 100)
    monkeypatch.setattr(aggregate, "PROFILE_REPS", 100)
    records = _records(tmp_path / "records")
    (tmp_path / "ref.json").write_text(json.dumps(REFERENCE))
    page = tmp_path / "agg.md"
    page.write_text("# Title\n\nIntro.\n")
    argv = ["--envs", "A", "B", "--methods", "x", "y", "--baselines", "--records", str(records), "--reference",
            str(tmp_path / "ref.json"), "--page", str(page)]
    assert aggregate_cli.main(argv) == 0
    text = page.read_text()
    assert "Intro." in text and "| A | 10.0 | 110 (a paper) | 0.50 (60.0) | 0.50 (60.0) |" in text
    assert "| x | y | " in text and (tmp_path / "agg" / "profiles.png").stat().st_size > 0
    saved = json.loads((tmp_path / "agg" / "aggregate.json").read_text())
    assert saved["seeds"] == [1, 2, 3] and saved["tasks"] == ["A", "B"]


def _ten_seed_records(tmp_path):
    """z ahead of x and y on A (every seed higher), level with them on B."""
    rng = np.random.default_rng(0)
    base = {t: rng.normal(size=10) for t in ("A", "B")}
    finals = {("A", "x"): base["A"], ("A", "y"): base["A"] + 0.1, ("A", "z"): base["A"] + 5.0,
              ("B", "x"): base["B"], ("B", "y"): base["B"][::-1].copy(), ("B", "z"): base["B"] + 0.01}
    for (env, method), values in finals.items():
        folder = tmp_path / env / method
        folder.mkdir(parents=True)
        seeds = [{"seed": s, "final_return": float(v)} for s, v in enumerate(values)]
        (folder / "summary.json").write_text(json.dumps({"seeds": seeds}))
    return tmp_path, finals


def test_a_candidate_is_ahead_where_holms_adjusted_one_sided_tests_say_so(tmp_path):
    records, finals = _ten_seed_records(tmp_path)
    (entry,) = aggregate.ahead_of_baselines(records, ["A", "B"], ["z", "x", "y"], ["x", "y"])
    assert entry["method"] == "z" and entry["min_seeds"] == 10
    raw = [sps.mannwhitneyu(finals[(t, "z")], finals[(t, b)], alternative="greater").pvalue
           for t in ("A", "B") for b in ("x", "y")]
    assert [r["p"] for r in entry["rows"]] == pytest.approx(raw)
    assert [r["p_holm"] for r in entry["rows"]] == pytest.approx(stats.holm(raw))
    assert [r["ahead"] for r in entry["rows"]] == [True, True, False, False] and entry["ahead_on"] == ["A"]
    assert [r["verdict"] for r in entry["rows"]] == ["ahead", "ahead", "inconclusive", "inconclusive"]
    # a pair's probability of improvement in the other order is flipped
    poi = aggregate.with_improvement([entry], [{"x": "x", "y": "z", "value": 0.2, "low": 0.1, "high": 0.4},
                                               {"x": "z", "y": "y", "value": 0.7, "low": 0.55, "high": 0.9}])
    assert poi[0]["improvement"]["x"] == pytest.approx({"value": 0.8, "low": 0.6, "high": 0.9})
    assert poi[0]["improvement"]["y"] == {"value": 0.7, "low": 0.55, "high": 0.9}
    assert poi[0]["target_met"] is False  # ahead on one task of the two
    met = aggregate.with_improvement([{**entry, "ahead_on": ["A", "B"]}],
                                     [{"x": "z", "y": "ppo", "value": 0.7, "low": 0.55, "high": 0.9}])[0]
    assert met["target_met"] is False  # P(z > ppo) needs ppo among the baselines
    met = aggregate.with_improvement([{**entry, "ahead_on": ["A", "B"], "baselines": ["x", "ppo"]}],
                                     [{"x": "z", "y": "ppo", "value": 0.7, "low": 0.55, "high": 0.9}])[0]
    assert met["target_met"] is True
    assert aggregate.with_improvement([{**entry, "ahead_on": ["A", "B"], "baselines": ["ppo"], "min_seeds": 9}],
                                      [{"x": "z", "y": "ppo", "value": 0.7, "low": 0.55, "high": 0.9}])[0][
        "target_met"] is False  # fewer than ten seeds
    text = "\n".join(aggregate._ahead_markdown(poi[0]))
    assert "Ahead of every baseline on: A." in text and "**no**" in text  # one task of the two
    assert "| A | x | 10 |" in text and "| ahead |" in text and "| inconclusive |" in text
    assert aggregate.ahead_of_baselines(records, ["A"], ["z", "x"], []) == []


def test_the_command_writes_each_candidates_tests(tmp_path, monkeypatch):
    for name, reps in (("REPS", 200), ("PAIR_REPS", 100), ("PROFILE_REPS", 100)):
        monkeypatch.setattr(aggregate, name, reps)
    records, _ = _ten_seed_records(tmp_path / "records")
    (tmp_path / "ref.json").write_text(json.dumps(REFERENCE))
    page = tmp_path / "agg.md"
    page.write_text("# Title\n")
    assert aggregate_cli.main(["--envs", "A", "B", "--methods", "z", "x", "y", "--baselines", "x", "y", "--records",
                               str(records), "--reference", str(tmp_path / "ref.json"), "--page", str(page)]) == 0
    text = page.read_text()
    assert "--baselines x y" in text and "z against the baselines" in text and "P(z > x)" in text
    saved = json.loads((tmp_path / "agg" / "aggregate.json").read_text())
    assert [e["method"] for e in saved["ahead"]] == ["z"] and saved["ahead"][0]["ahead_on"] == ["A"]


def test_too_few_common_seeds_or_a_baseline_not_compared_exit_2(tmp_path, capsys):
    records = _records(tmp_path / "records")  # x and y share 3 seeds on each task
    (tmp_path / "ref.json").write_text(json.dumps(REFERENCE))
    page = tmp_path / "agg.md"
    page.write_text("# Title\n")
    common = ["--envs", "A", "B", "--records", str(records), "--reference", str(tmp_path / "ref.json"),
              "--page", str(page)]
    for argv, message in [(["--methods", "x", "y", "--baselines", "y"], "A: x and y share 3 seed(s)"),
                          (["--methods", "x", "y", "--baselines", "ppo"], "--baselines ppo: not among --methods")]:
        with pytest.raises(SystemExit) as exc:
            aggregate_cli.main(common + argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agg.md", "records", "ref.json"]
    assert page.read_text() == "# Title\n"
