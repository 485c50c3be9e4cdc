"""The results pages' tables, made from run folders: read → rows → markdown.

A run folder (``experiments.train``'s ``--out``) gives one row: its method,
seeds, the final return of each seed (``summary.json``), its budget, the
machine it ran on and the command that makes it again, with every field of
its ``config.json`` that differs from today's ``sottac_jax.defaults`` named.
A page holds the table between two comments, ``<!-- generated: COMMAND -->``
and ``<!-- end generated -->``; ``replace_block`` rewrites only that part.

Measurements without a run folder (runs too long for the machine at hand)
are kept as a *recorded* file: JSON with the same fields per row, the
per-seed finals copied from the page that reported them. They render
through the same functions under a heading that says so; given with run
folders, a recorded row fills in only a method no folder gives.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import statistics
from pathlib import Path

from sottac_jax import stats
from sottac_jax.actors.methods import METHODS
from sottac_jax.analysis import curves
from sottac_jax.defaults import default_config
from sottac_jax.runs.run_record import ResumeError, load_run

# Below 4 seeds the 25 %-trimmed mean trims nothing (it is the mean), at 4 it
# is the median of the middle two; a bootstrap over so few seeds has so few
# distinct resamples that its 95 % interval reaches the extreme seeds.
MIN_SEEDS_IQM = 5
DEGENERATE = (f"IQM and its interval are shown from {MIN_SEEDS_IQM} seeds: below 4 the 25 %-trimmed mean "
              "trims nothing (it is the mean), at 4 it is the median, and a bootstrap over so few seeds "
              "reaches the extreme seeds.")
START = re.compile(r"<!-- generated: (.*?) -->\n")
END = "<!-- end generated -->"


@dataclasses.dataclass(frozen=True)
class Row:
    """One method's measurement: a run folder or a recorded one."""

    env: str
    method: str
    seeds: tuple[int, ...]
    finals: tuple[float, ...]  # final return per seed, in ``seeds`` order
    budget_steps: int  # env steps per seed
    machine: str
    command: str
    not_default: tuple[str, ...] = ()  # ``field=value`` where the run's config differs from the defaults
    reported: str = ""  # a recorded row without per-seed finals: its figures as they were reported
    threshold: float | None = None  # the env's return threshold, where it has one
    curve_steps: int | None = None  # where the mean over seeds of the training return first reaches it
    greedy: tuple[float, ...] = ()  # the greedy policy's final return per seed, where the record has it


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _config_flags(changed: dict) -> list[str]:
    out = []
    for name, value in changed.items():
        if isinstance(value, bool):
            out.append(flag(name) if value else "--no-" + flag(name)[2:])
        elif isinstance(value, (tuple, list)):
            out.append(" ".join([flag(name), *map(str, value)]))
        else:
            out.append(f"{flag(name)} {shlex.quote(str(value))}")
    return out


def read_run(out_dir) -> Row:
    """The row of a finished ``train`` run folder (``ValueError`` for anything else)."""
    out_dir = Path(out_dir)
    try:
        summary = json.loads((out_dir / "summary.json").read_text())
        config, grid = load_run(out_dir)
    except (OSError, ValueError, ResumeError) as err:
        raise ValueError(f"{out_dir} is not a run folder with summary.json and config.json: {err}") from None
    if grid:
        raise ValueError(f"{out_dir} is a sweep (grid {dict(grid)}); give the folder of one train run")
    if summary.get("status") != "complete":
        raise ValueError(f"{out_dir}: status {summary.get('status')!r}; only a complete run has final returns")
    by_seed = {s["seed"]: s["final_return"] for s in summary["seeds"]}
    greedy = {s["seed"]: s.get("final_greedy_return") for s in summary["seeds"]}
    missing = [s for s in config.seeds if by_seed.get(s) is None]
    if missing:
        raise ValueError(f"{out_dir}: summary.json has no final return for seeds {missing}")
    ours, theirs = config.to_dict(), default_config(config.env, config.method).to_dict()
    changed = {k: ours[k] for k in ours if k not in ("env", "method", "seeds", "total_steps", "physics")
               and _plain(ours[k]) != _plain(theirs[k])}
    command = [f"python -m experiments.train --env {config.env} --method {config.method}"]
    if config.physics != "auto":  # the physics the run had, wherever the command runs again
        command.append(f"--physics {config.physics}")
    if tuple(config.seeds) != tuple(theirs["seeds"]):
        command.append("--seeds " + " ".join(map(str, config.seeds)))
    if config.total_steps != theirs["total_steps"]:
        command.append(f"--total-steps {config.total_steps}")
    prov = summary.get("provenance", {})
    # A short commit, with "+dirty" kept where the tree had uncommitted changes when the run started.
    commits = "/".join(c[:7] + c[len(c.split("+")[0]):] for c in summary.get("commits", []) if c) or "?"
    physics = f"{config.physics} physics; " if config.physics != "auto" else ""
    machine = (f"{prov.get('cpu', summary.get('device', '?'))}, {prov.get('cpu_count', '?')} cores; {physics}"
               f"code {commits}")
    return Row(env=config.env, method=config.method, seeds=tuple(config.seeds),
               finals=tuple(float(by_seed[s]) for s in config.seeds), budget_steps=int(summary["budget_steps"]),
               machine=machine, command=" ".join(command + _config_flags(changed)),
               not_default=tuple(f"{k}={_plain(v)}" for k, v in changed.items()),
               threshold=summary.get("return_threshold"), curve_steps=summary.get("mean_curve_steps_to_threshold"),
               greedy=(tuple(float(greedy[s]) for s in config.seeds)
                       if all(greedy.get(s) is not None for s in config.seeds) else ()))


def _plain(value):
    return tuple(value) if isinstance(value, list) else value


def read_recorded(path) -> tuple[dict, list[Row]]:
    """A recorded file: its header (``env``, ``source``, ``regenerate``) and its rows."""
    body = json.loads(Path(path).read_text())
    missing = {"env", "source", "regenerate", "rows"} - set(body)
    if missing:
        raise ValueError(f"{path} lacks {', '.join(sorted(missing))}: a recorded file has env, source, "
                         "regenerate and rows")
    rows = []
    for r in body["rows"]:
        finals = r.get("finals", [])
        if ("reported" in r) == bool(finals) or (finals and len(r["seeds"]) != len(finals)):
            raise ValueError(f"{path}: {r['method']} needs a final per seed ({len(r['seeds'])} seeds, "
                             f"{len(finals)} finals) or, where none was recorded, 'reported'")
        rows.append(Row(env=body["env"], method=r["method"], seeds=tuple(r["seeds"]),
                        finals=tuple(float(v) for v in finals), budget_steps=int(r["budget_steps"]),
                        machine=r["machine"], command=r["command"], not_default=tuple(r.get("not_default", ())),
                        reported=r.get("reported", "")))
    return {k: v for k, v in body.items() if k != "rows"}, rows


def row_stats(row: Row) -> dict:
    """Mean, sample std (ddof 1), median; IQM and its 95 % BCa interval from ``MIN_SEEDS_IQM`` seeds."""
    x = list(row.finals)
    out = {"n": len(x), "mean": statistics.fmean(x), "std": statistics.stdev(x) if len(x) > 1 else None,
           "median": statistics.median(x), "iqm": None, "ci": None}
    if len(x) >= MIN_SEEDS_IQM:
        out["iqm"], out["ci"] = stats.iqm(x), stats.iqm_ci(x)
    return out


def decimals(rows: list[Row]) -> int:
    """One decimal where returns are in the tens or more, two below."""
    top = max((abs(v) for r in rows for v in r.finals), default=10.0)
    return 1 if top >= 10 else 2


def number(x: float, d: int) -> str:
    return f"{x:,.{d}f}".replace("-", "−")


def _seeds(seeds) -> str:
    s = list(seeds)
    if len(s) > 2 and s == list(range(s[0], s[0] + len(s))):
        return f"{s[0]}–{s[-1]}"
    return " ".join(map(str, s))


def markdown(rows: list[Row]) -> str:
    """The table of ``rows`` and the notes it needs."""
    if not rows:
        raise ValueError("no rows to tabulate: give at least one run folder")
    d = decimals(rows)
    thresholds = {r.threshold for r in rows if r.threshold is not None}
    curve = len(thresholds) == 1 and any(r.curve_steps is not None for r in rows)
    head = "| method | final return, mean ± std | greedy, mean ± std | median | IQM [95 % CI] | seeds | final per seed "
    if curve:
        head += f"| mean curve ≥ {thresholds.pop():g} (steps) "
    lines = [head + "| budget (steps per seed) | machine, code | command |",
             "|---" * (10 + curve) + "|"]
    for row in rows:
        reach = (f" {'never' if row.curve_steps is None else f'{row.curve_steps:,}'} |" if curve else "")
        if not row.finals:
            lines.append(f"| {row.method} | {row.reported} | – | – | – | {len(row.seeds)}: {_seeds(row.seeds)} "
                         f"| not recorded |{reach} {row.budget_steps:,} | {row.machine} | `{row.command}` |")
            continue
        s = row_stats(row)
        spread = "" if s["std"] is None else " ± " + number(s["std"], d)
        iqm = "–" if s["iqm"] is None else f"{number(s['iqm'], d)} [{number(s['ci'][0], d)}, {number(s['ci'][1], d)}]"
        method = row.method + (f" (not at its defaults: {', '.join(row.not_default)})" if row.not_default else "")
        per_seed = ", ".join(number(v, d) for v in row.finals)
        greedy = "–"
        if row.greedy:
            g_spread = f" ± {number(statistics.stdev(row.greedy), d)}" if len(row.greedy) > 1 else ""
            greedy = f"{number(statistics.fmean(row.greedy), d)}{g_spread}"
        lines.append(f"| {method} | **{number(s['mean'], d)}{spread}** | {greedy} | {number(s['median'], d)} | {iqm} "
                     f"| {len(row.seeds)}: {_seeds(row.seeds)} | {per_seed} |{reach} {row.budget_steps:,} "
                     f"| {row.machine} | `{row.command}` |")
    notes = ["Final return: fresh episodes after the budget, one value per seed, actions sampled from the "
             "policy; greedy: the same episodes' starts with the policy's mean (SB3's protocol; – where the "
             "record has none); ± is the sample standard deviation over seeds (ddof 1). IQM: the 25 %-trimmed mean, with a 95 % BCa bootstrap interval "
             "over seeds (`sottac_jax.stats`)."]
    if curve:
        notes.append("Mean curve: the first step at which the mean over seeds of the training episodes' "
                     "return reaches the threshold (`summary.json`'s `mean_curve_steps_to_threshold`), "
                     "one number per run, without an interval.")
    if any(0 < len(r.finals) < MIN_SEEDS_IQM for r in rows):
        notes.append(DEGENERATE)
    if any(not r.finals for r in rows):
        notes.append("A row whose per-seed finals were not recorded shows its figures as reported, with the "
                     "population std (ddof 0) that `compare` wrote then; its median and IQM are not recomputed.")
    return "\n".join(lines) + "\n\n" + " ".join(notes) + "\n"


def recorded_markdown(header: dict, rows: list[Row]) -> str:
    """A recorded file's table, under the heading that says where its numbers come from."""
    return (f"**Recorded in earlier sessions (to be regenerated by the MuJoCo-speed issue)**, no run folder "
            f"kept: {header['source']} To regenerate: {header['regenerate']}\n\n" + markdown(rows))


def not_run(runs: list[Row], recorded: list[Row]) -> list[Row]:
    """The recorded rows of the methods no run folder gives (a run folder supersedes its method's record)."""
    ran = {r.method for r in runs}
    return [r for r in recorded if r.method not in ran]


def page_body(runs: list[Row], header: dict | None = None, recorded: list[Row] = ()) -> str:
    """The run folders' table, then the recorded rows of the other methods under their heading."""
    rest = not_run(runs, list(recorded))
    parts = [markdown(runs)] if runs else []
    if rest:
        parts.append(recorded_markdown(header, rest))
    return "\n".join(parts)


def block(command: str, body: str) -> str:
    """``body`` between the markers, the opening one naming the command that wrote it."""
    return f"<!-- generated: {command} -->\n{body}{END}\n"


def replace_block(page: str, command: str, body: str) -> str:
    """``page`` with its generated block replaced by ``body``, the rest untouched.

    A page without a block gets one under its title (its first line); a page
    with an opening marker but no end, or with two blocks, is an error.
    """
    starts = list(START.finditer(page))
    if len(starts) > 1:
        raise ValueError(f"the page has {len(starts)} '<!-- generated: ... -->' blocks; it may have one")
    new = block(command, body)
    if not starts:
        title, _, rest = page.partition("\n")
        return f"{title}\n\n{new}" + ("\n" + rest.lstrip("\n") if rest.strip() else "")
    end = page.find(END, starts[0].end())
    if end < 0:
        raise ValueError(f"the page opens a generated block but has no '{END}' after it")
    after = page[end + len(END):]
    return page[:starts[0].start()] + new + after.removeprefix("\n")


def marker_argv(page) -> list[str]:
    """The arguments of the ``results_table`` command a page's marker names (``ValueError`` without one)."""
    found = START.search(Path(page).read_text())
    if found is None:
        raise ValueError(f"{page} has no '<!-- generated: ... -->' block to read its sources from")
    return shlex.split(found[1])[3:]  # after "python -m experiments.results_table"


def page_sources(page) -> tuple[list[str], str | None]:
    """``(run folders, recorded file or None)`` that a results page's marker names, as written there
    (relative to the working directory the command runs in)."""
    words = marker_argv(page)
    recorded = None
    if "--recorded" in words:
        at = words.index("--recorded")
        recorded = words[at + 1]
        words = words[:at] + words[at + 2:]
    if "--summary" in words:
        raise ValueError(f"{page}'s block is a summary of pages, not a table of runs")
    return [w for w in words[:words.index("--out")] if not w.startswith("--")], recorded


def page_rows(page) -> list[Row]:
    """The rows of a results page, read again from the sources its marker's command names
    (run folders, or ``--recorded FILE``), relative to the working directory as the command is."""
    folders, recorded_file = page_sources(page)
    recorded = read_recorded(recorded_file)[1] if recorded_file else []
    runs = [read_run(w) for w in folders]
    return runs + not_run(runs, recorded)


RECORD_FILES = ("summary.json", "config.json")  # what a run record keeps of a run folder, with its curve


def measure_commands(page, work_dir) -> list[tuple[Path, list[str], Path]]:
    """``(record, train argv, run folder)`` for each run record of ``page``: its row's own command
    (``Row.command``, the run at today's defaults with what the record changed), run into a fresh
    folder under ``work_dir``."""
    out = []
    for i, record in enumerate(page_sources(page)[0]):
        row = read_run(record)
        argv = shlex.split(row.command)[3:]  # after "python -m experiments.train"
        out.append((Path(record), argv, Path(work_dir) / f"{i}-{row.method}"))
    return out


def copy_record(run_folder, record) -> None:
    """A run folder's ``RECORD_FILES`` over a run record's (made where it is not), and its learning
    curve (``curves.CURVE_FILE``); ``ValueError``, before anything is written, unless the folder
    holds a complete train run."""
    read_run(run_folder)  # a complete train run, or ValueError
    rows = curves.curve_rows(run_folder)
    record = Path(record)
    record.mkdir(parents=True, exist_ok=True)
    for name in RECORD_FILES:
        (record / name).write_bytes((Path(run_folder) / name).read_bytes())
    curves.write_curve(record, rows)


def curves_markdown(records: list, rows: list[Row], figure, page) -> str:
    """The page's figure of its records' learning curves (``figure``, linked relative to ``page``)
    and what it shows; the records without a curve named. ``figure`` is not written here."""
    kept = [(r.method, (Path(d) / curves.CURVE_FILE).is_file()) for d, r in zip(records, rows)]
    drawn, missing = [m for m, k in kept if k], [m for m, k in kept if not k]
    link = os.path.relpath(Path(figure).resolve(), Path(page).resolve().parent)
    text = (f"\n![learning curves: {', '.join(drawn) or 'none'}]({link})\n\n"
            "Learning curves: the periodic evaluations' return (fresh episodes, sampled actions) against env "
            "steps and against each run's own wall-clock (all its seeds together, as it ran: a run beside "
            "other jobs, or stopped a while, is slower there, as the notes below a page's table say; the "
            "speed page has each method's cost measured alone), mean and 95 % bootstrap band over seeds.")
    if missing:
        text += f" Not drawn: {', '.join(missing)} (a record kept before records kept their curves)."
    return text + "\n"


def write_curves_figure(records: list, rows: list[Row], figure) -> None:
    """``curves_markdown``'s figure: each record's curve, labelled by its row's method."""
    drawn = [(r.method, curves.read_curve(d)) for d, r in zip(records, rows)]
    drawn = [(m, c) for m, c in drawn if c is not None]
    if not drawn:
        raise ValueError(f"none of {', '.join(map(str, records))} has a learning curve ({curves.CURVE_FILE}): "
                         "keep each again from its run folder with --save-record, or leave --curves out")
    env = rows[0].env
    curves.plot_curves(figure, drawn, f"{env}: evaluation return, mean and 95 % bootstrap band over seeds")


def _budget(steps: int) -> str:
    return f"{steps / 1e6:.1f} M" if steps >= 950_000 else f"{steps / 1e3:.0f} k"


def summary_markdown(pages: list[tuple[str, list[Row]]]) -> str:
    """One line per env (``(link, rows)``: its page and its rows), one column per method: the mean ±
    sample std over seeds, with the seed count and the budget; "–" where a method has no row."""
    lines = ["| env | " + " | ".join(METHODS) + " |", "|---" * (len(METHODS) + 1) + "|"]
    for link, rows in pages:
        if not rows:
            raise ValueError(f"{link}: no rows")
        d = decimals(rows)
        by_method = {r.method: r for r in rows}
        cells = []
        for method in METHODS:
            row = by_method.get(method)
            if row is None:
                cells.append("–")
                continue
            seen = f" ({len(row.seeds)} seeds, {_budget(row.budget_steps)})"
            if not row.finals:
                cells.append(row.reported + seen)
                continue
            st = row_stats(row)
            spread = "" if st["std"] is None else " ± " + number(st["std"], d)
            cells.append(number(st["mean"], d) + spread + seen)
        lines.append(f"| [{rows[0].env}]({link}) | " + " | ".join(cells) + " |")
    return ("\n".join(lines) + "\n\nFinal return over fresh episodes after the budget, mean ± sample std over "
            "seeds (ddof 1; \"ddof 0\" where only the reported figures were kept); each env's page gives the "
            "median, IQM, interval, machine and command of every cell.\n")


def summary_from_pages(pages: list, out) -> str:
    """``summary_markdown`` of the results ``pages``, each linked relative to the page ``out``."""
    here = Path(out).resolve().parent
    return summary_markdown([(os.path.relpath(Path(p).resolve(), here), page_rows(p)) for p in pages])
