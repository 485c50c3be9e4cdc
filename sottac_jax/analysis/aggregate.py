"""Methods compared across tasks, as rliable (Agarwal et al. 2021) computes it.

Each task's final returns are normalised to ``(x − random) / (published − random)``: 0 is a
uniformly random policy's return (measured here on the task's own envs: ``random_return``),
1 the best published final return at 1 M steps (``PUBLISHED``, each with its source). Over the
tasks the score matrix of a method is ``[seeds, tasks]``, on the seeds every (task, method)
record has; rliable gives its IQM, mean and median with stratified-bootstrap intervals (seeds
resampled within each task), the probability of improvement of each pair with its interval, and
the performance profile (the fraction of runs above each normalised score τ, with its band).
The bootstraps are seeded (``SEED``, ``_seeded``), so a page is the same each time it is written.
Each method that is not a baseline is then tested against each baseline task by task
(``ahead_of_baselines``: the project's one-sided Mann–Whitney rule, Holm over tasks × baselines).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np

from sottac_jax import envs, stats

SEED = 0
REPS = 20_000  # the aggregates' bootstrap
PAIR_REPS = 2_000  # the probabilities of improvement's (each resample compares every run with every run)
PROFILE_REPS = 2_000
CONFIDENCE = 0.95
# The second-order target (``with_improvement``): ahead of every baseline on two tasks, every test on
# ten seeds or more, the probability of improvement over PPO above 0.5 (its interval's low end).
TARGET_TASKS, TARGET_SEEDS, TARGET_OVER = 2, 10, "ppo"

# The best published final return at 1 M steps under an honest protocol (final or last-100-episode
# returns over seeds; ../shared/DESIGN.md), and where it is from. Theirs are older versions of the
# tasks (v3/v4; Ant-v3 saw no contact forces, Ant-v5 observes and pays for them), and CleanRL's
# Humanoid is Gymnasium's Humanoid-v4, not brax's humanoid that the paper and this project run.
PUBLISHED = {
    "Hopper-v5": (3372.0, "sb3-contrib TRPO, Hopper-v3, 3 seeds"),
    "HalfCheetah-v5": (1803.0, "sb3-contrib TRPO, HalfCheetah-v3, 3 seeds"),
    "Walker2d-v5": (4502.0, "sb3-contrib TRPO, Walker2d-v3, 3 seeds"),
    "Ant-v5": (3554.0, "sb3-contrib TRPO, Ant-v3, 3 seeds"),
    "humanoid": (716.0, "CleanRL PPO, Gymnasium Humanoid-v4, 3 seeds, last 100 training episodes"),
}


def random_return(env: str, episodes: int = 100, seed: int = 0) -> dict:
    """A uniformly random policy's return on ``episodes`` fresh episodes of a host-stepped env
    (Gymnasium's ``action_space.sample()``: uniform over the box or the discrete actions), on the
    physics a run of ``env`` gets on this machine; ``{"mean", "std", "episodes", "seed", "physics"}``."""
    physics = envs.resolve_physics(env, "auto")
    spec = envs.get_spec(env, physics)
    if not spec.host:
        raise ValueError(f"{env} steps inside JAX; random returns are measured on the host-stepped envs "
                         f"(the MuJoCo tasks, brax's on native physics, Gymnasium's)")
    made = spec.make()
    vec, space = made.vector_env(1), made.action_space  # evaluation envs are made per episode by eval_reset
    rng = np.random.default_rng(seed)
    try:
        vec.eval_reset([int(s) for s in np.random.SeedSequence(seed).generate_state(episodes)])
        total, done = np.zeros(episodes), np.zeros(episodes, bool)
        while not done.all():
            if space.discrete:
                actions = rng.integers(0, space.num_actions, size=episodes)
            else:
                actions = rng.uniform(space.low, space.high, size=(episodes, space.action_dim)).astype(np.float32)
            _, reward, done = vec.eval_step(actions)
            total += reward
    finally:
        vec.close()
    return {"mean": float(total.mean()), "std": float(total.std(ddof=1)), "episodes": episodes, "seed": seed,
            "physics": physics}


@dataclasses.dataclass(frozen=True)
class Scores:
    """Normalised final returns ``{method: [seeds, tasks]}`` with the tasks and seeds they are on."""

    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    methods: dict
    raw: dict  # {method: [seeds, tasks]} final returns before normalising


def load_finals(records: Path, env: str, method: str) -> dict[int, float]:
    """``{seed: final return}`` of the run record ``records/<env>/<method>/summary.json``."""
    path = Path(records) / env / method / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"no run record for {env}/{method}: cannot read {path} ({err})") from None
    return {s["seed"]: s["final_return"] for s in summary["seeds"] if s["final_return"] is not None}


def normalised_scores(records: Path, tasks, methods, reference: dict) -> Scores:
    """Each method's final returns on ``tasks``, normalised by ``reference`` (``{env: {"random",
    "published"}}``), on the seeds every record has (``ValueError`` when they share fewer than two)."""
    finals = {(t, m): load_finals(records, t, m) for t in tasks for m in methods}
    missing = [t for t in tasks if t not in reference]
    if missing:
        raise ValueError(f"no reference scores (random and published) for {', '.join(missing)}; "
                         f"known: {', '.join(reference)}")
    common = sorted(set.intersection(*(set(f) for f in finals.values())))
    if len(common) < 2:
        raise ValueError(f"the records of {', '.join(tasks)} x {', '.join(methods)} share {len(common)} seed(s); "
                         "an aggregate needs at least two")
    raw = {m: np.array([[finals[(t, m)][s] for t in tasks] for s in common]) for m in methods}
    lo = np.array([reference[t]["random"] for t in tasks])
    hi = np.array([reference[t]["published"] for t in tasks])
    return Scores(tuple(tasks), tuple(common), {m: (x - lo) / (hi - lo) for m, x in raw.items()}, raw)


@contextlib.contextmanager
def _seeded():
    """numpy's global generator seeded with ``SEED`` inside, restored after: rliable 1.2's stratified
    bootstrap draws its indices from it (``np.random.choice``), whatever ``random_state`` says
    (which seeds only arch's independent-samples bootstrap, and draws arch's deprecation warning)."""
    saved = np.random.get_state()
    np.random.seed(SEED)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            yield
    finally:
        np.random.set_state(saved)


def aggregates(scores: Scores) -> dict:
    """IQM, mean and median of the normalised scores with their intervals, per method; the
    probability of improvement of every ordered pair with its interval; the performance profiles."""
    from rliable import library as rly
    from rliable import metrics

    def three(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_median(x)])

    with _seeded():
        point, interval = rly.get_interval_estimates(scores.methods, three, reps=REPS,
                                                     confidence_interval_size=CONFIDENCE,
                                                     random_state=np.random.RandomState(SEED))
    per_method = {m: {name: {"value": float(point[m][i]), "low": float(interval[m][0][i]),
                             "high": float(interval[m][1][i])} for i, name in enumerate(("iqm", "mean", "median"))}
                  for m in scores.methods}
    names = list(scores.methods)
    # One order of each pair: P(Y > X) is 1 − P(X > Y).
    pairs = {f"{a},{b}": (scores.methods[a], scores.methods[b]) for i, a in enumerate(names) for b in names[i + 1:]}
    with _seeded():
        poi, poi_ci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=PAIR_REPS,
                                                 confidence_interval_size=CONFIDENCE,
                                                 random_state=np.random.RandomState(SEED))
    improvement = [{"x": k.split(",")[0], "y": k.split(",")[1], "value": float(poi[k]),
                    "low": float(np.ravel(poi_ci[k])[0]), "high": float(np.ravel(poi_ci[k])[1])} for k in pairs]
    top = max(1.0, max(float(x.max()) for x in scores.methods.values()))
    taus = np.linspace(min(0.0, min(float(x.min()) for x in scores.methods.values())), top, 41)
    with _seeded():
        profile, profile_ci = rly.create_performance_profile(scores.methods, taus, reps=PROFILE_REPS,
                                                             confidence_interval_size=CONFIDENCE)
    profiles = {m: {"fraction": profile[m].tolist(), "low": profile_ci[m][0].tolist(),
                    "high": profile_ci[m][1].tolist()} for m in names}
    return {"tasks": list(scores.tasks), "seeds": list(scores.seeds), "methods": per_method,
            "improvement": improvement, "taus": taus.tolist(), "profiles": profiles}


def ahead_of_baselines(records: Path, tasks, methods, baselines) -> list[dict]:
    """Each candidate (a method of ``methods`` not in ``baselines``) against each baseline on each task,
    by the project's verdict rule (``claims.greater``: one-sided Mann–Whitney of the final returns on the
    seeds both records have), the p values Holm-adjusted over the candidate's family of tasks ×
    baselines. A candidate is ahead on a task when it is ahead of every baseline there (adjusted p <
    ``claims.ALPHA``). One entry per candidate (``ValueError`` where a pair shares too few seeds)."""
    from sottac_jax.analysis import claims

    out = []
    for x in (m for m in methods if baselines and m not in baselines):
        rows = []
        for t in tasks:
            mine = load_finals(records, t, x)
            for b in baselines:
                theirs = load_finals(records, t, b)
                common = sorted(set(mine) & set(theirs))
                if len(common) < claims.MIN_SEEDS:
                    raise ValueError(f"{t}: {x} and {b} share {len(common)} seed(s); a one-sided test needs "
                                     f"at least {claims.MIN_SEEDS}")
                test = claims.greater(np.array([mine[s] for s in common]), np.array([theirs[s] for s in common]))
                rows.append({"task": t, "baseline": b, "seeds": len(common), **test})
        for row, adjusted in zip(rows, stats.holm([r["p"] for r in rows])):
            row["p_holm"] = adjusted
            row["ahead"] = adjusted < claims.ALPHA
            # (in place of claims' verdict on the raw p: this one is Holm's)
            row["verdict"] = "ahead" if row["ahead"] else ("behind" if row["p_reverse"] < claims.ALPHA
                                                           else "inconclusive")
        ahead = [t for t in tasks if all(r["ahead"] for r in rows if r["task"] == t)]
        out.append({"method": x, "baselines": list(baselines), "rows": rows, "ahead_on": ahead,
                    "min_seeds": min(r["seeds"] for r in rows)})
    return out


def with_improvement(entries: list[dict], improvement: list[dict]) -> list[dict]:
    """``ahead_of_baselines``' entries with each candidate's probability of improvement over each of
    its baselines across the tasks, from ``aggregates``' pairs (one order of each: P(Y > X) = 1 − P(X > Y)),
    and whether it meets the target (``TARGET_*``)."""
    out = []
    for e in entries:
        poi = {}
        for p in improvement:
            if p["x"] == e["method"] and p["y"] in e["baselines"]:
                poi[p["y"]] = {k: p[k] for k in ("value", "low", "high")}
            elif p["y"] == e["method"] and p["x"] in e["baselines"]:
                poi[p["x"]] = {"value": 1 - p["value"], "low": 1 - p["high"], "high": 1 - p["low"]}
        over = poi.get(TARGET_OVER)
        met = (len(e["ahead_on"]) >= TARGET_TASKS and e["min_seeds"] >= TARGET_SEEDS and over is not None
               and over["low"] > 0.5)
        out.append({**e, "improvement": poi, "target_met": met})
    return out


def plot_profiles(path: Path, result: dict):
    """The performance profiles: the fraction of runs with a normalised score above τ, with their bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sottac_jax.analysis.compare import COLOURS
    from sottac_jax.runs import run_folder

    taus = np.asarray(result["taus"])
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for m, p in result["profiles"].items():
        ax.plot(taus, p["fraction"], label=m, color=COLOURS.get(m))
        ax.fill_between(taus, p["low"], p["high"], alpha=0.2, color=COLOURS.get(m))
    ax.set_xlabel("normalised score τ (0 random, 1 best published)")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_title(f"{len(result['tasks'])} tasks x {len(result['seeds'])} seeds", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    run_folder.save_figure(fig, path)
    plt.close(fig)


def _interval(e: dict, d: int = 2) -> str:
    return f"{e['value']:.{d}f} [{e['low']:.{d}f}, {e['high']:.{d}f}]"


def markdown(result: dict, scores: Scores, reference: dict, figure: str) -> str:
    """The page's generated part: the references, each task's normalised mean, the aggregates,
    the probabilities of improvement and the profile figure."""
    tasks, methods = result["tasks"], list(result["methods"])
    pct = f"{CONFIDENCE:.0%}"
    lines = [f"{len(tasks)} tasks x {len(result['seeds'])} seeds ({', '.join(map(str, result['seeds']))}: the "
             f"seeds every record has), final return over fresh episodes with sampled actions, normalised as "
             f"(x − random) / (published − random).", "",
             "| task | random policy | best published (source) | " + " | ".join(methods) + " |",
             "|---|---|---|" + "---|" * len(methods)]
    for j, t in enumerate(tasks):
        ref = reference[t]
        cells = [f"{scores.methods[m][:, j].mean():.2f} ({scores.raw[m][:, j].mean():,.1f})" for m in methods]
        lines.append(f"| {t} | {ref['random']:,.1f} | {ref['published']:,.0f} ({ref['published_source']}) | "
                     + " | ".join(cells) + " |")
    lines += ["", f"Aggregates over the tasks, with {pct} stratified-bootstrap intervals (rliable, "
              f"{REPS:,} resamples, seed {SEED}):", "",
              "| method | IQM (of all runs) | mean | median (of the tasks' means) |", "|---|---|---|---|"]
    for m in methods:
        e = result["methods"][m]
        lines.append(f"| {m} | {_interval(e['iqm'])} | {_interval(e['mean'])} | {_interval(e['median'])} |")
    lines += ["", f"Probability of improvement P(X > Y) (a run of X against a run of Y on the same task, "
              f"averaged over the tasks; P(Y > X) is 1 − P(X > Y)), with its {pct} interval ({PAIR_REPS:,} "
              "resamples):", "",
              "| X | Y | P(X > Y) | above 0.5? |", "|---|---|---|---|"]
    for p in result["improvement"]:
        verdict = "yes" if p["low"] > 0.5 else ("no, below" if p["high"] < 0.5 else "inconclusive")
        lines.append(f"| {p['x']} | {p['y']} | {_interval(p)} | {verdict} |")
    lines += ["", f"![performance profiles]({figure})", ""]
    for entry in result.get("ahead", []):
        lines += _ahead_markdown(entry)
    return "\n".join(lines)


def _ahead_markdown(entry: dict) -> list[str]:
    """One candidate's tests against the baselines (``with_improvement``'s entry), and the target."""
    x = entry["method"]
    lines = [f"{x} against the baselines, task by task: one-sided Mann–Whitney ({x} > baseline) on the seeds "
             "both records have, p Holm-adjusted over the tasks × baselines; ahead where the adjusted p is "
             "below 0.05, behind where the test the other way gives p < 0.05.", "",
             "| task | baseline | seeds | mean " + x + " | mean baseline | p | p (Holm) | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for r in entry["rows"]:
        lines.append(f"| {r['task']} | {r['baseline']} | {r['seeds']} | {r['mean_a']:,.1f} | {r['mean_b']:,.1f} | "
                     f"{r['p']:.3g} | {r['p_holm']:.3g} | {r['verdict']} |")
    poi = "; ".join(f"P({x} > {b}) {_interval(p)}" for b, p in entry["improvement"].items())
    ahead = ", ".join(entry["ahead_on"]) or "none"
    lines += ["", f"Ahead of every baseline on: {ahead}. {poi + '. ' if poi else ''}"
              f"Ahead on {TARGET_TASKS} tasks or more, on ≥ {TARGET_SEEDS} seeds, with P({x} > {TARGET_OVER})'s "
              f"interval above 0.5: **{'yes' if entry['target_met'] else 'no'}** (fewest seeds in a test: {entry['min_seeds']}).",
              ""]
    return lines
