"""Methods compared on one environment: their runs, the statistics, the figures.

``run_comparison(configs, out_dir)`` trains each method's config (one run
folder per method under ``out_dir``, as ``train`` writes it; a complete one
is kept, an unfinished one resumed), times one iteration's phases with a
benchmark pass (``sottac_jax.analysis.phases``, kept as ``<method>/phases.json``),
and writes:

- ``comparison.csv`` / ``comparison.md``: a row per method (final return
  mean ± sample std, median, IQM with its 95 % bootstrap interval where
  the seed count gives them meaning (``stats.iqm_reason``), worst seed,
  steps to threshold, probability of improvement over vanilla and Welch's t
  and Mann–Whitney p against it, raw and Holm-corrected over the methods
  tested against vanilla, rejected-step fraction, speed, compile and wall
  time) and, in the markdown, every pair of methods (raw p and Holm's over
  the pairs);
- ``learning_curves.png``: the training return against env steps and
  against wall-clock seconds, mean with a 95 % bootstrap band over seeds;
- ``runtime.png``: wall time per iteration (mean ± std over chunks) and
  the benchmark's split of one iteration into rollout, critic and actor;
- ``comparison.json``: all of it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from sottac_jax import envs, stats
from sottac_jax.analysis.curves import mean_band
from sottac_jax.analysis.phases import phase_seconds
from sottac_jax.config import TrainConfig
from sottac_jax.runs import run_folder
from sottac_jax.runs.run import RunOptions, resume, run_experiment
from sottac_jax.runs.run_record import load_run
from sottac_jax.runs.summaries import per_seed_curves, rejected_fraction

# The paper's colours (its Figure 1).
COLOURS = {"vanilla": "tab:blue", "npg": "tab:green", "acgn1": "tab:red", "acgn2": "tab:orange",
           "trpo": "tab:purple", "ppo": "tab:brown", "acgn2_gn": "tab:olive", "ppo_ng": "tab:cyan",
           "ppo_acgn2": "tab:pink", "acktr": "tab:gray"}
BASELINE = "vanilla"
COLUMNS = ("method", "seeds", "final_mean", "final_std", "final_median", "final_iqm", "iqm_ci_low", "iqm_ci_high",
           "final_worst", "mean_curve_steps_to_threshold", "steps_to_threshold", "probability_of_improvement",
           "welch_t", "welch_p", "welch_p_holm", "mann_whitney_p", "mann_whitney_p_holm", "rejected_fraction", "env_steps_per_s", "compile_s", "wall_s",
           "iteration_s", "rollout_s", "critic_s", "actor_s")


def check_folders(configs: dict[str, TrainConfig], out_dir: Path):
    """``ValueError`` when a method's folder under ``out_dir`` holds a run of another config."""
    for method, config in configs.items():
        folder = out_dir / method
        if not (folder / "config.json").exists():
            continue
        saved, _ = load_run(folder)
        diff = saved.diff(config)
        if diff:
            raise ValueError(f"{folder} holds a run with other settings ({', '.join(diff)}); "
                             "choose a new --out or give the same flags")


def run_comparison(configs: dict[str, TrainConfig], out_dir: str | os.PathLike, progress: bool = True,
                   options: RunOptions = RunOptions(), phase_repeats: int = 5) -> dict:
    """Run (or resume, or keep) each method's run, then write the comparison's files; its summary."""
    out_dir = Path(out_dir)
    check_folders(configs, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = {}
    for method, config in configs.items():
        folder = out_dir / method
        status = (run_folder.read_summary(folder) or {}).get("status")
        if status != "complete":
            if folder.exists():
                resume(folder, progress=progress, options=options)
            else:
                run_experiment(config, folder, progress=progress, options=options)
        runs[method] = load_method(folder)
    for method, config in configs.items():
        # Measured once per run folder (phases.json), so a second call costs nothing here.
        path = out_dir / method / "phases.json"
        saved = json.loads(path.read_text()) if path.exists() else None
        if saved is None or saved.get("repeats") != phase_repeats:
            saved = {**phase_seconds(config, repeats=phase_repeats), "repeats": phase_repeats}
            run_folder.write_json(path, saved)
        runs[method]["phases"] = saved
    result = comparison(runs, next(iter(configs.values())).env)
    write_comparison(out_dir, result, runs)
    return result


def load_method(folder: Path) -> dict:
    """A run folder's summary, metrics rows (floats) and timing rows."""
    config, _ = load_run(folder)
    return {"config": config, "summary": run_folder.read_summary(folder),
            "rows": run_folder.read_csv_numbers(folder / "metrics.csv"),
            "timing": run_folder.read_csv_numbers(folder / "timing.csv")}


def _finals(run: dict) -> np.ndarray:
    return np.asarray([s["final_return"] for s in run["summary"]["seeds"] if s["final_return"] is not None], float)


def comparison(runs: dict[str, dict], env: str) -> dict:
    """The table's rows (``COLUMNS``) and every pair's tests.

    ``final_std`` is the sample std (``ddof=1``); ``final_iqm`` and its
    interval are ``None`` where ``iqm_note`` says why (``stats.iqm_reason``).
    Each ``*_p_holm`` is Holm's correction over its family: the methods
    tested against vanilla in ``methods``, every pair in ``pairs``.
    """
    rows = []
    base = _finals(runs[BASELINE]) if BASELINE in runs else None
    for method, run in runs.items():
        x, summary, phases = _finals(run), run["summary"], run.get("phases", {})
        note = stats.iqm_reason(x.size)
        low, high = stats.iqm_ci(x) if note is None else (None, None)
        vs = stats.pair(x, base) if base is not None and method != BASELINE else {}
        per_chunk = [t["chunk_s"] for t in run["timing"]]
        k = run["config"].iterations_per_chunk
        rows.append({
            "method": method, "seeds": int(x.size), "final_mean": float(x.mean()), "final_std": stats.std(x),
            "final_median": float(np.median(x)), "final_iqm": stats.iqm(x) if note is None else None,
            "iqm_ci_low": low, "iqm_ci_high": high, "iqm_note": note,
            "final_worst": float(x.min()),
            "mean_curve_steps_to_threshold": summary["mean_curve_steps_to_threshold"],
            "steps_to_threshold": [s["steps_to_threshold"] for s in summary["seeds"]],
            "probability_of_improvement": vs.get("probability_of_improvement"), "welch_t": vs.get("welch_t"),
            "welch_p": vs.get("welch_p"), "mann_whitney_p": vs.get("mann_whitney_p"),
            "rejected_fraction": rejected_fraction(run["rows"]),
            "env_steps_per_s": summary["env_steps_per_s"], "compile_s": summary["compile_s"],
            "wall_s": summary["wall_s"],
            # Per iteration of all seeds: the median chunk and its 25-75 % range (the first
            # chunks can carry the allocator's warm-up).
            "iteration_s": float(np.median(per_chunk)) / k if per_chunk else None,
            "iteration_s_q25": float(np.percentile(per_chunk, 25)) / k if per_chunk else None,
            "iteration_s_q75": float(np.percentile(per_chunk, 75)) / k if per_chunk else None,
            "rollout_s": phases.get("rollout_s"), "critic_s": phases.get("critic_s"),
            "actor_s": phases.get("actor_s"),
        })
    names = list(runs)
    pairs = [{"a": a, "b": b, **stats.pair(_finals(runs[a]), _finals(runs[b]))}
             for i, a in enumerate(names) for b in names[i + 1:]]
    for family in (rows, pairs):
        for test in ("welch_p", "mann_whitney_p"):
            for entry, adjusted in zip(family, stats.holm([e[test] for e in family])):
                entry[f"{test}_holm"] = adjusted
    return {"env": env, "return_threshold": envs.get_spec(env).return_threshold, "methods": rows, "pairs": pairs}


def _cell(value) -> str:
    """A CSV cell: missing is an empty field; a per-seed list (steps to threshold) is ``a/b/c``
    with ``never`` for a seed without one, and an empty field when no seed has one."""
    if value is None:
        return ""
    if isinstance(value, list):
        return "" if all(v is None for v in value) else "/".join("never" if v is None else str(v) for v in value)
    return run_folder.fmt(value)


def _md(value, digits: int = 1) -> str:
    if value is None:
        return "–"
    if isinstance(value, list):
        return " / ".join("–" if v is None else f"{v:,}" for v in value)
    if isinstance(value, str):
        return value
    if isinstance(value, int):  # counts and env steps
        return f"{value:,}"
    return f"{value:,.{digits}f}" if abs(value) >= 1e-3 or value == 0 else f"{value:.2e}"


def _p(raw, adjusted) -> str:
    """A raw p with Holm's beside it: ``0.040 (Holm 0.120)``."""
    return "–" if raw is None else f"{_md(raw, 3)} (Holm {_md(adjusted, 3)})"


def write_comparison(out_dir: Path, result: dict, runs: dict[str, dict]):
    rows = result["methods"]
    run_folder.write_text(out_dir / "comparison.csv",
                          run_folder.csv_text(COLUMNS, [{c: _cell(r.get(c)) for c in COLUMNS} for r in rows]))
    n = rows[0]["seeds"] if rows else 0
    notes = sorted({r["iqm_note"] for r in rows if r["iqm_note"]})
    iqm_text = ("IQM: the 25 %-trimmed mean, with a 95 % BCa bootstrap interval over seeds"
                + (f"; not given here ({'; '.join(notes)})" if notes else "") + ".")
    lines = [f"# {result['env']}: {', '.join(r['method'] for r in rows)} over {n} seeds", "",
             "Final return: fresh episodes after the budget, one value per seed; ± is the sample standard "
             f"deviation (ddof = 1). {iqm_text} Tests against vanilla: probability of improvement "
             "P(X > Y) + ½P(X = Y), Welch's t and two-sided p, two-sided Mann–Whitney p; each p with Holm's "
             "correction beside it, over the methods tested against vanilla (in the table of pairs: over every "
             "pair). A Holm p above 0.05 means "
             f"these {n} seeds cannot separate the two: inconclusive.", "",
             "| method | final mean ± std | median | IQM [95 % CI] | worst | steps to threshold (mean curve) | "
             "P(improve) | Welch t | Welch p | MW p | rejected | env-steps/s | compile s | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ci = f" [{_md(r['iqm_ci_low'])}, {_md(r['iqm_ci_high'])}]" if r["iqm_ci_low"] is not None else ""
        iqm = _md(r["final_iqm"]) if r["iqm_note"] is None else f"– ({r['seeds']} seeds)"
        lines.append(f"| {r['method']} | {_md(r['final_mean'])} ± {_md(r['final_std'])} | {_md(r['final_median'])} | "
                     f"{iqm}{ci} | {_md(r['final_worst'])} | "
                     f"{_md(r['mean_curve_steps_to_threshold'])} | {_md(r['probability_of_improvement'], 2)} | "
                     f"{_md(r['welch_t'], 2)} | {_p(r['welch_p'], r['welch_p_holm'])} | "
                     f"{_p(r['mann_whitney_p'], r['mann_whitney_p_holm'])} | {_md(r['rejected_fraction'], 3)} | "
                     f"{_md(r['env_steps_per_s'], 0)} | {_md(r['compile_s'])} | {_md(r['wall_s'])} |")
    lines += ["", f"Every pair (a against b), Holm over the {len(result['pairs'])} pairs:", "",
              "| a | b | P(a > b) | Welch t | Welch p | MW p |", "|---|---|---|---|---|---|"]
    for p in result["pairs"]:
        lines.append(f"| {p['a']} | {p['b']} | {_md(p['probability_of_improvement'], 2)} | {_md(p['welch_t'], 2)} | "
                     f"{_p(p['welch_p'], p['welch_p_holm'])} | {_p(p['mann_whitney_p'], p['mann_whitney_p_holm'])} |")
    lines += ["", "Per seed steps to threshold (periodic evaluation; – never):", ""]
    lines += [f"- {r['method']}: {_md(r['steps_to_threshold'])}" for r in rows]
    run_folder.write_text(out_dir / "comparison.md", "\n".join(lines) + "\n")
    run_folder.write_json(out_dir / "comparison.json", result)
    plot_learning_curves(out_dir / "learning_curves.png", result, runs)
    plot_runtime(out_dir / "runtime.png", result)


def curve(run: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(env steps [I], wall seconds [I], training return [seeds, I])`` over the iterations all seeds ran."""
    steps, ret = per_seed_curves(run["rows"], [s["seed"] for s in run["summary"]["seeds"]])
    chunk_end = {int(t["env_steps"]): t["wall_s"] for t in run["timing"]}
    wall = np.interp(steps, sorted(chunk_end), [chunk_end[s] for s in sorted(chunk_end)]) if chunk_end else steps * 0.0
    return steps, wall, ret


def plot_learning_curves(path: Path, result: dict, runs: dict[str, dict], axes=None):
    # matplotlib is imported where a figure is drawn: it is heavy, and a run imports this module.
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    own = axes is None
    if own:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for method, run in runs.items():
        steps, wall, ret = curve(run)
        mean, low, high = mean_band(np.nan_to_num(ret, nan=0.0))
        colour = COLOURS.get(method)
        for ax, x in zip(axes, (steps, wall)):
            ax.plot(x, mean, color=colour, label=method)
            ax.fill_between(x, low, high, color=colour, alpha=0.2)
    for ax, label in zip(axes, ("environment steps per seed", "wall-clock seconds (all seeds together)")):
        if result["return_threshold"] is not None:
            ax.axhline(result["return_threshold"], color="grey", ls="--", lw=1)
        ax.set_xlabel(label)
        ax.set_ylabel("training return")
    axes[0].xaxis.set_major_formatter(matplotlib.ticker.EngFormatter())  # 100 k, 1 M: plain digits overlap
    n = result["methods"][0]["seeds"] if result["methods"] else 0
    axes[0].set_title(f"{result['env']}: mean, 95 % bootstrap band over {n} seeds")
    axes[0].legend(loc="best")
    if own:
        fig.tight_layout()
        run_folder.save_figure(fig, path)
        plt.close(fig)


def plot_runtime(path: Path, result: dict):
    """Time per iteration (left) and the benchmark's split of one iteration (right)."""
    import matplotlib  # heavy: imported where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    bars_time(axes[0], result)
    bars_split(axes[1], result)
    fig.tight_layout()
    run_folder.save_figure(fig, path)
    plt.close(fig)


def _bars(ax, result):
    names = [r["method"] for r in result["methods"]]
    x = np.arange(len(names))
    ax.set_xticks(x, names)
    return result["methods"], x, [COLOURS.get(m, "grey") for m in names]


def bars_time(ax, result: dict):
    rows, x, colours = _bars(ax, result)
    mid = np.array([r["iteration_s"] or 0 for r in rows])
    spread = np.array([[m - (r["iteration_s_q25"] or m) for r, m in zip(rows, mid)],
                       [(r["iteration_s_q75"] or m) - m for r, m in zip(rows, mid)]])
    ax.bar(x, mid, yerr=spread, color=colours, capsize=4)
    ax.set_ylabel("seconds per iteration (all seeds)")
    ax.set_title(f"{result['env']}: training, median and 25–75 % over chunks")


def bars_split(ax, result: dict):
    rows, x, colours = _bars(ax, result)
    bottom = np.zeros(len(rows))
    for phase, hatch in (("rollout_s", ""), ("critic_s", "//"), ("actor_s", "..")):
        values = np.array([r[phase] or 0 for r in rows])
        ax.bar(x, values, bottom=bottom, color=colours, hatch=hatch, edgecolor="black", label=phase[:-2])
        bottom += values
    ax.set_ylim(0, 1.1 * max(bottom.max(), 1e-9))
    ax.set_title(f"{result['env']}: one iteration, benchmark pass (median)")
    ax.set_ylabel("seconds")
    ax.legend(loc="best")
