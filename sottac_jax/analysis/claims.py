"""The paper's claims, each with a verdict on measured runs.

The rule (written into ``RESULTS.md``): "a > b" holds when a one-sided
Mann–Whitney test of a's per-seed values against b's gives p < 0.05; it
does not hold when the test the other way does; otherwise the seeds run
cannot separate them and the verdict is *inconclusive*. A claim made of
several such comparisons holds when every one holds and does not hold when
any one is reversed. Per seed:

- *convergence speed*: the mean training return over the whole run (the
  area under the learning curve over the budget: a run that rises earlier
  has the larger one, whatever the threshold);
- *final return*: the final evaluation's fresh episodes;
- *time per iteration*: a chunk's wall time over its iterations, one value
  per chunk (seeds share a program, so the chunks are the samples);
- *collapse*: a final return below the seed's best periodic evaluation by
  more than half its rise from the first evaluation.

Each comparison also reports how many seeds per method a two-sided Welch
test would need to separate the measured means with 80 % power
(``stats.seeds_needed``).
"""

from __future__ import annotations

import numpy as np

from sottac_jax import stats

ALPHA = 0.05
# A one-sided Mann–Whitney test of n against n seeds cannot go below 1 / C(2n, n):
# 0.05 at n = 3, so p < 0.05 needs at least 4 seeds per method.
MIN_SEEDS = 4
HOLDS, FAILS, OPEN = "holds", "does not hold", "inconclusive"


def speed(run: dict) -> np.ndarray:
    """Per seed, the mean training return over the run."""
    seeds = [s["seed"] for s in run["summary"]["seeds"]]
    return np.array([np.nanmean([r["mean_return"] for r in run["rows"] if r["seed"] == s]) for s in seeds])


def finals(run: dict) -> np.ndarray:
    return np.array([s["final_return"] for s in run["summary"]["seeds"]], float)


def iteration_times(run: dict) -> np.ndarray:
    k = run["config"].iterations_per_chunk
    return np.array([t["chunk_s"] / k for t in run["timing"]])


def collapsed(run: dict) -> list[int]:
    """The seeds whose final return fell back by more than half their rise (see the module doc)."""
    out = []
    for s in run["summary"]["seeds"]:
        ev = [r["eval_return"] for r in run["rows"] if r["seed"] == s["seed"] and r["eval_return"] is not None]
        if len(ev) >= 2 and s["final_return"] is not None:
            first, best = ev[0], max(ev)
            if best > first and s["final_return"] < best - 0.5 * (best - first):
                out.append(s["seed"])
    return out


def greater(a: np.ndarray, b: np.ndarray) -> dict:
    """``a > b``: the verdict, both one-sided p, the means and the seeds a separation would need."""
    from scipy.stats import mannwhitneyu

    p_up = float(mannwhitneyu(a, b, alternative="greater").pvalue)
    p_down = float(mannwhitneyu(a, b, alternative="less").pvalue)
    verdict = HOLDS if p_up < ALPHA else (FAILS if p_down < ALPHA else OPEN)
    need = stats.seeds_needed(a, b)
    return {"verdict": verdict, "p": p_up, "p_reverse": p_down, "mean_a": float(np.mean(a)),
            "mean_b": float(np.mean(b)), "n": [int(a.size), int(b.size)],
            "seeds_needed": None if need is None else max(need, MIN_SEEDS)}


def combine(parts: list[dict]) -> str:
    verdicts = [p["verdict"] for p in parts]
    if any(v == FAILS for v in verdicts):
        return FAILS
    return HOLDS if verdicts and all(v == HOLDS for v in verdicts) else OPEN


def _order(values: dict[str, np.ndarray], ranking: list[str], larger_first: bool) -> list[dict]:
    """Each consecutive pair of ``ranking``: first > second (or < where ``larger_first`` is False)."""
    parts = []
    for a, b in zip(ranking, ranking[1:]):
        x, y = (values[a], values[b]) if larger_first else (-values[a], -values[b])
        part = greater(x, y)
        if not larger_first:
            part["mean_a"], part["mean_b"] = -part["mean_a"], -part["mean_b"]
        parts.append({"a": a, "b": b, **part})
    return parts


def _claim(number: int, text: str, env: str, parts: list[dict], verdict: str | None = None, note: str = "") -> dict:
    return {"claim": number, "text": text, "env": env, "verdict": verdict or combine(parts), "parts": parts,
            "note": note}


def evaluate_claims(results: dict[str, dict], policy_dims: dict[str, int]) -> list[dict]:
    """Every claim the measured envs allow; ``results[env][method]`` is a ``compare.load_method`` run."""
    out = []
    for env in ("cartpole", "lunarlander"):
        if env in results and _has(results[env], "acgn2", "acgn1", "npg", "vanilla"):
            sp = {m: speed(r) for m, r in results[env].items()}
            out.append(_claim(1, "ACGN2 converges fastest, ACGN1 second, NPG third, vanilla slowest", env,
                              _order(sp, ["acgn2", "acgn1", "npg", "vanilla"], True)))
    if "reacher" in results and _has(results["reacher"], "acgn2", "acgn1", "npg", "vanilla"):
        r = results["reacher"]
        sp = {m: speed(x) for m, x in r.items()}
        parts = [{"a": "acgn2", "b": m, **greater(sp["acgn2"], sp[m])} for m in ("acgn1", "npg", "vanilla")]
        out.append(_claim(2, "ACGN2 converges faster than the others", "reacher", parts))
        out.append(_variance_claim(2, "ACGN2 has higher variance (final return)", "reacher", finals(r["acgn2"]),
                                   [(m, finals(r[m])) for m in ("acgn1", "npg", "vanilla")]))
        eq = greater(sp["acgn1"], sp["npg"])
        out.append(_claim(2, "ACGN1 comparable to NPG (convergence speed)", "reacher", [{"a": "acgn1", "b": "npg", **eq}],
                          verdict=HOLDS if eq["verdict"] == OPEN else FAILS,
                          note="holds when neither is detected faster: no difference found, not an equivalence test"))
    if "humanoid" in results and _has(results["humanoid"], "acgn2", "acgn1", "npg"):
        h = results["humanoid"]
        sp = {m: speed(x) for m, x in h.items()}
        out.append(_claim(3, "ACGN1 and NPG converge faster than ACGN2", "humanoid",
                          [{"a": m, "b": "acgn2", **greater(sp[m], sp["acgn2"])} for m in ("acgn1", "npg")]))
        out.append(_variance_claim(3, "ACGN1 and NPG more stable than ACGN2 (lower variance of the final return)",
                                   "humanoid", finals(h["acgn2"]), [(m, finals(h[m])) for m in ("acgn1", "npg")]))
        out.append(_claim(3, "ACGN2 reaches a higher final return", "humanoid",
                          [{"a": "acgn2", "b": m, **greater(finals(h["acgn2"]), finals(h[m]))} for m in ("acgn1", "npg")]))
    parts = [{"env": env, "a": m, "b": "vanilla", **greater(finals(r[m]), finals(r["vanilla"]))}
             for env, r in results.items() if "vanilla" in r for m in ("npg", "acgn1", "acgn2") if m in r]
    if parts:
        out.append(_claim(4, "every second-order method beats vanilla (final return) on every environment",
                          ", ".join(results), parts))
    parts = []
    for env, r in results.items():
        if _has(r, "vanilla", "npg", "acgn2", "acgn1"):
            times = {m: iteration_times(x) for m, x in r.items()}
            parts += [{"env": env, **p} for p in _order(times, ["vanilla", "npg", "acgn2", "acgn1"], False)]
    if parts:
        out.append(_claim(5, "runtime per iteration: vanilla < NPG < ACGN2 < ACGN1 on every environment",
                          ", ".join(results), parts))
        out.append(_gap_claim(results, policy_dims))
    parts = []
    for env, r in results.items():
        if "acgn2" in r:
            rejected = float(np.mean([row["rejected"] for row in r["acgn2"]["rows"]]))
            parts.append({"env": env, "rejected_fraction": rejected, "collapsed_seeds": collapsed(r["acgn2"]),
                          "verdict": HOLDS if rejected < 0.05 and not collapsed(r["acgn2"]) else FAILS})
    if parts:
        out.append(_claim(6, "ACGN2's updates are stable: under 5 % of steps rejected, no seed collapses",
                          ", ".join(results), parts))
    return out


def _has(runs: dict, *methods) -> bool:
    return all(m in runs for m in methods)


def _variance_claim(number, text, env, acgn2, others) -> dict:
    """ACGN2's final returns vary more than each of ``others`` (``[(method, values)]``)."""
    from scipy.stats import levene

    parts = []
    for name, small in others:
        big = acgn2
        p = float(levene(big, small).pvalue)
        larger = np.var(big) > np.var(small)
        verdict = (HOLDS if larger else FAILS) if p < ALPHA else OPEN
        parts.append({"a": "acgn2", "b": name, "verdict": verdict, "levene_p": p, "std_a": float(np.std(big)),
                      "std_b": float(np.std(small)), "n": [int(big.size), int(small.size)]})
    return _claim(number, text, env, parts, note="Levene's test (two-sided) with the direction of the variances")


def _gap_claim(results, policy_dims) -> dict:
    """The ACGN1 / vanilla time ratio per env, in order of policy dimension: descriptive."""
    rows = []
    for env, r in results.items():
        if _has(r, "vanilla", "acgn1") and env in policy_dims:
            rows.append({"env": env, "policy_dim": policy_dims[env],
                         "ratio": float(np.median(iteration_times(r["acgn1"])) / np.median(iteration_times(r["vanilla"])))})
    rows.sort(key=lambda x: x["policy_dim"])
    grows = all(r["ratio"] > 1 for r in rows) and all(a["ratio"] < b["ratio"] for a, b in zip(rows, rows[1:]))
    verdict = OPEN if len(rows) < 2 else (HOLDS if grows else FAILS)
    for row in rows:
        row["verdict"] = verdict
    return _claim(5, "the gaps grow with the policy's dimension (ACGN1 / vanilla time per iteration)",
                  ", ".join(r["env"] for r in rows), rows, verdict=verdict,
                  note="descriptive: holds when ACGN1 is the slower everywhere and the median ratios rise "
                       "with the number of policy parameters; no test")


def results_markdown(claims: list[dict], seeds: list[int], budgets: dict[str, int]) -> str:
    lines = ["# The paper's claims, measured", "",
             f"Seeds: {', '.join(map(str, seeds))} ({len(seeds)} per method). Budgets (env steps per seed): "
             + ", ".join(f"{e} {b:,}" for e, b in budgets.items()) + ".", "",
             "## Verdict rule", "", _rule(), "",
             "## Claims", "", "| claim | environment | verdict | the numbers |", "|---|---|---|---|"]
    for c in claims:
        lines.append(f"| {c['claim']}. {c['text']} | {c['env']} | **{c['verdict']}** | {_numbers(c)} |")
    return "\n".join(lines) + "\n"


def _rule() -> str:
    """The module doc's rule and definitions, as markdown."""
    text = "\n\n".join(__doc__.split("\n\n")[1:]).replace("``", "`")
    return text.replace("The rule (written into `RESULTS.md`): ", "").strip()


def _numbers(claim: dict) -> str:
    bits = []
    for p in claim["parts"]:
        where = f"{p['env']}: " if "env" in p and "," in claim["env"] else ""
        if "p" in p:
            need = p["seeds_needed"]
            bits.append(f"{where}{p['a']} {p['mean_a']:.4g} vs {p['b']} {p['mean_b']:.4g}, p {p['p']:.3g}"
                        + (f" (reverse p {p['p_reverse']:.3g})" if p["verdict"] == FAILS else "")
                        + (f", ~{need} seeds to separate" if need else ""))
        elif "levene_p" in p:
            bits.append(f"std {p['std_a']:.3g} vs {p['b']} {p['std_b']:.3g}, Levene p {p['levene_p']:.3g}")
        elif "ratio" in p:
            bits.append(f"{p['env']} (θ {p['policy_dim']:,}): {p['ratio']:.2f}×")
        elif "rejected_fraction" in p:
            bits.append(f"{p['env']}: {100 * p['rejected_fraction']:.1f} % rejected, collapsed seeds "
                        f"{p['collapsed_seeds'] or 'none'}")
    text = "; ".join(bits)
    return text + (f" — {claim['note']}" if claim["note"] else "")
