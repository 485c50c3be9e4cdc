"""Write a results page's table from run folders (or a recorded file).

    python -m experiments.results_table docs/results/run-records/cartpole/* --out docs/results/cartpole.md
    python -m experiments.results_table --recorded docs/results/recorded/humanoid.json --out docs/results/humanoid.md
    python -m experiments.results_table --summary docs/results/{cartpole,lunarlander,reacher,humanoid}.md --out README.md

Without ``--out`` the table is printed. With it, only the page's block
between ``<!-- generated: ... -->`` and ``<!-- end generated -->`` is
replaced (a page without one gets it under its title); ``--check`` writes
nothing and exits 1 when the page's block is not what the runs give.
``--summary PAGE...`` makes one line per results page instead (each method's
mean ± std), read again from the sources each page's marker names.
"""

from __future__ import annotations

import argparse
import shlex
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
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if bool(args.runs or args.recorded) == bool(args.summary):
        parser.error("give run folders and/or --recorded FILE, or --summary PAGE...")
    if args.summary and not args.out:
        parser.error("--summary needs --out PAGE (its links are relative to it)")
    if args.check and not args.out:
        parser.error("--check needs --out PAGE")
    try:
        if args.summary:
            body = results_table.summary_from_pages(args.summary, args.out)
        else:
            header, recorded = results_table.read_recorded(args.recorded) if args.recorded else (None, [])
            body = results_table.page_body([results_table.read_run(d) for d in args.runs], header, recorded)
    except (OSError, ValueError, KeyError) as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    if not args.out:
        sys.stdout.write(body)
        return 0
    words = ["python -m experiments.results_table", *map(shlex.quote, args.runs)]
    words += [f"--recorded {shlex.quote(args.recorded)}"] if args.recorded else []
    words += ["--summary", *map(shlex.quote, args.summary)] if args.summary else []
    command = " ".join(words + [f"--out {shlex.quote(args.out)}"])
    page = Path(args.out)
    old = page.read_text() if page.exists() else f"# {page.stem}\n"
    try:
        new = results_table.replace_block(old, command, body)
    except ValueError as err:
        parser.exit(2, f"{parser.prog}: error: {page}: {err}\n")
    if args.check:
        if new != old:
            print(f"{page} is not up to date; run: {command}", file=sys.stderr)
            return 1
        return 0
    page.write_text(new)
    print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
