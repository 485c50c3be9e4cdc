"""Benchmark records and the speed page generated from them.

A ``bench_*`` command writes its figures to a JSON record (``docs/results/speed/<command>.json`` by
default: the command line, the date, the machine and code, the figures), and ``--page PAGE`` writes
the record's tables into the block of ``PAGE`` that its marker names, as the results pages are
generated from run records:

    <!-- generated: python -m experiments.bench_train --page docs/results/speed.md --record docs/results/speed/bench_train-Hopper-v5.json -->
    ... the tables, rewritten on every --page ...
    <!-- end generated -->

One current table per topic: a new measurement replaces the record (the old one is in git).
"""

from __future__ import annotations

import datetime
import json
import os
import pathlib
import sys

PAGE_END = "<!-- end generated -->"
RESULTS = pathlib.Path("docs/results")


def marker(command: str, page: str, record: str) -> str:
    """The line that opens ``command``'s generated block of ``page`` from ``record``."""
    return f"<!-- generated: python -m experiments.{command} --page {page} --record {record} -->"


def new_record(command: str, argv: list[str] | None, jax_devices: bool = True) -> dict:
    """The head every record shares: the command line, the UTC date, the machine and code
    (``sottac_jax.runs.provenance``, with the load average at the start)."""
    import jax

    from sottac_jax.runs.provenance import provenance

    machine = provenance(jax.devices() if jax_devices else [])
    machine["load_average"] = os.getloadavg()
    return {"command": ["python", "-m", f"experiments.{command}"] + list(sys.argv[1:] if argv is None else argv),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "machine": machine}


def write_record(record: dict, out: str | os.PathLike) -> pathlib.Path:
    """``record`` (with the load average at the end) as JSON at ``out``."""
    record["machine"]["load_average_end"] = os.getloadavg()
    path = pathlib.Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def headline(record: dict, record_path: str, what: str) -> str:
    """The sentence above a record's tables: its command, machine, date, code and load, then ``what``."""
    machine = record.get("machine", {})
    start, end = machine.get("load_average"), machine.get("load_average_end")
    load = "" if not (start and end) else f"; load average {start[0]:.1f} at the start, {end[0]:.1f} at the end"
    commit = str(machine.get("git_commit") or "?")
    code = commit[:7] + ("+dirty" if commit.endswith("+dirty") else "")
    path = pathlib.Path(record_path)
    link = path.relative_to(RESULTS) if path.is_relative_to(RESULTS) else path
    return (f"`{' '.join(record['command'])}` on {machine.get('cpu', '?')}, {machine.get('cpu_count', '?')} cores, "
            f"{record['date']} (code {code}); {what}{load}. Record: [{path.name}]({link}).")


def add_arguments(parser, default_out: str) -> None:
    """A bench command's ``--out`` (default ``None``: then ``default_out``, as the help says), ``--page``
    and ``--record``."""
    parser.add_argument("--out", default=None, help=f"the JSON record (default {default_out})")
    parser.add_argument("--page", metavar="PAGE", help="write PAGE's generated table from --record (runs nothing)")
    parser.add_argument("--record", help="with --page: the record")


def page_only(parser, args, command: str, render) -> bool:
    """With ``--page`` (which needs ``--record``), write the page's block from the record and say so:
    the command then measures nothing."""
    if not args.page:
        return False
    if not args.record:
        parser.error("--page needs --record")
    write_page(command, args.page, args.record, render)
    return True


def write_page(command: str, page: str, record_path: str, render) -> None:
    """Replace ``page``'s block under ``command``'s marker with ``render(record, record_path)``."""
    path = pathlib.Path(page)
    text = path.read_text()
    mark = marker(command, page, record_path)
    if mark not in text:
        raise SystemExit(f"{page} has no line {mark!r}: add it (and {PAGE_END!r} after it) where the tables go")
    head, rest = text.split(mark, 1)
    if PAGE_END not in rest:
        raise SystemExit(f"{page}: no {PAGE_END!r} after the generated marker")
    tail = rest.split(PAGE_END, 1)[1]
    record = json.loads(pathlib.Path(record_path).read_text())
    path.write_text(head + mark + "\n" + render(record, record_path) + "\n" + PAGE_END + tail)
    print(f"wrote {page}")
