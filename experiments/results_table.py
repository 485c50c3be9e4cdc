"""Write a results page's table from run folders (or a recorded file).

    python -m experiments.results_table docs/results/run-records/cartpole/* --out docs/results/cartpole.md
    python -m experiments.results_table --recorded docs/results/recorded/humanoid.json --out docs/results/humanoid.md
    python -m experiments.results_table --summary docs/results/{cartpole,lunarlander,reacher,humanoid}.md --out README.md
    python -m experiments.results_table --measure docs/results/cartpole.md docs/results/reacher.md
    python -m experiments.results_table --save-record runs/ant-acgn2 docs/results/run-records/Ant-v5/acgn2
    python -m experiments.results_table docs/results/run-records/Ant-v5/* --out docs/results/ant-v5.md --curves docs/results/curves/ant-v5.png

Without ``--out`` the table is printed. With it, only the page's block
between ``<!-- generated: ... -->`` and ``<!-- end generated -->`` is
replaced (a page without one gets it under its title); ``--check`` writes
nothing and exits 1 when the page's block is not what the runs give.
``--summary PAGE...`` makes one line per results page instead (each method's
mean ± std), read again from the sources each page's marker names.
``--curves PNG`` (with run folders and ``--out``) draws the records' learning
curves (each record's ``curve.csv``) into PNG and links it under the table.
``--save-record RUN_DIR RECORD_DIR`` keeps a finished train run folder as a
run record: ``summary.json``, ``config.json`` and ``curve.csv``.
``--measure PAGE...`` measures pages again: every run record a page's marker
names is run again by its row's own command (``train`` at today's defaults,
with what the record changed), each into a fresh folder under ``--work``;
when every run has completed, their ``summary.json`` and ``config.json``
replace the records' and each page is written again by its marker's command
(a failed run changes no record). The README's summary is then made again
with ``--summary``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path

from sottac_jax.analysis import results_table


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.results_table", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="*", metavar="RUN_DIR", help="finished train run folders, one row each, in order")
    p.add_argument("--recorded", metavar="FILE", help="a recorded JSON file: its rows of the methods no run "
                   "folder gives")
    p.add_argument("--out", metavar="PAGE", help="the markdown page whose generated block is replaced")
    p.add_argument("--check", action="store_true", help="with --out: exit 1 if the page is not up to date")
    p.add_argument("--summary", nargs="+", metavar="PAGE", help="results pages: one line each, every method's "
                   "mean ± std (the README's table)")
    p.add_argument("--measure", nargs="+", metavar="PAGE", help="results pages to measure again: each run record "
                   "run again by its row's command, the records replaced and the pages written again")
    p.add_argument("--work", default="runs/measure", metavar="DIR",
                   help="with --measure: where the new runs' folders go (default: %(default)s)")
    p.add_argument("--curves", metavar="PNG", help="with run folders and --out: draw their learning curves "
                   "(each record's curve.csv) into PNG, linked under the page's table")
    p.add_argument("--save-record", nargs=2, metavar=("RUN_DIR", "RECORD_DIR"),
                   help="keep a complete train run folder as a run record: its summary.json, config.json and "
                        "learning curve (curve.csv, from metrics.csv and timing.csv) into RECORD_DIR")
    return p


def measure(parser, pages: list[str], work: str) -> int:
    """``--measure``: run every record of ``pages`` again, then replace the records and write the pages."""
    plan = []
    try:
        for page in pages:
            plan += [(page, *job) for job in results_table.measure_commands(page, Path(work) / Path(page).stem)]
    except (OSError, ValueError, KeyError) as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    taken = [str(folder) for *_, folder in plan if folder.exists()]
    if taken:
        parser.exit(2, f"{parser.prog}: error: run folders already exist (a run would resume them): "
                       f"{', '.join(taken)}; remove them or give another --work\n")
    package_root = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
    for k, (page, record, argv, folder) in enumerate(plan, 1):
        cmd = [sys.executable, "-m", "experiments.train", *argv, "--out", str(folder)]
        print(f"[{k}/{len(plan)}] {page}: {record} <- python -m experiments.train "
              f"{shlex.join(argv + ['--out', str(folder)])}", flush=True)
        if subprocess.run(cmd, env=env).returncode != 0:
            parser.exit(2, f"{parser.prog}: error: the run for {record} failed; no record was changed\n")
    for _, record, _, folder in plan:
        results_table.copy_record(folder, record)
    for page in pages:
        if main(results_table.marker_argv(page)) != 0:
            return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.save_record:
        if args.runs or args.recorded or args.summary or args.out or args.check or args.measure or args.curves:
            parser.error("--save-record RUN_DIR RECORD_DIR takes nothing else")
        try:
            results_table.copy_record(*args.save_record)
        except (OSError, ValueError) as err:
            parser.exit(2, f"{parser.prog}: error: {err}\n")
        print(f"wrote {args.save_record[1]}: {', '.join(results_table.RECORD_FILES)}, curve.csv")
        return 0
    if args.measure:
        if args.runs or args.recorded or args.summary or args.out or args.check or args.curves:
            parser.error("--measure takes results pages only (their markers name the runs and the page)")
        return measure(parser, args.measure, args.work)
    if bool(args.runs or args.recorded) == bool(args.summary):
        parser.error("give run folders and/or --recorded FILE, or --summary PAGE...")
    if args.summary and not args.out:
        parser.error("--summary needs --out PAGE (its links are relative to it)")
    if args.check and not args.out:
        parser.error("--check needs --out PAGE")
    if args.curves and not (args.runs and args.out):
        parser.error("--curves PNG needs run folders and --out PAGE (the figure is linked from the page)")
    if args.curves and not args.curves.endswith(".png"):
        parser.error(f"--curves takes a .png file, got {args.curves!r}")
    try:
        if args.summary:
            body = results_table.summary_from_pages(args.summary, args.out)
        else:
            header, recorded = results_table.read_recorded(args.recorded) if args.recorded else (None, [])
            rows = [results_table.read_run(d) for d in args.runs]
            body = results_table.page_body(rows, header, recorded)
            if args.curves:
                body += results_table.curves_markdown(args.runs, rows, args.curves, args.out)
    except (OSError, ValueError, KeyError) as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    if not args.out:
        sys.stdout.write(body)
        return 0
    words = ["python -m experiments.results_table", *map(shlex.quote, args.runs)]
    words += [f"--recorded {shlex.quote(args.recorded)}"] if args.recorded else []
    words += ["--summary", *map(shlex.quote, args.summary)] if args.summary else []
    words += [f"--out {shlex.quote(args.out)}"]
    words += [f"--curves {shlex.quote(args.curves)}"] if args.curves else []  # after --out: not a run folder
    command = " ".join(words)
    page = Path(args.out)
    old = page.read_text() if page.exists() else f"# {page.stem}\n"
    try:
        new = results_table.replace_block(old, command, body)
    except ValueError as err:
        parser.exit(2, f"{parser.prog}: error: {page}: {err}\n")
    if args.check:
        if new != old or (args.curves and not Path(args.curves).is_file()):
            print(f"{page} is not up to date; run: {command}", file=sys.stderr)
            return 1
        return 0
    if args.curves:
        try:
            results_table.write_curves_figure(args.runs, rows, args.curves)
        except (OSError, ValueError) as err:
            parser.exit(2, f"{parser.prog}: error: {err}\n")
    page.write_text(new)
    print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
