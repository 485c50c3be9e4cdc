"""A run's folder on disk: its files, each written whole, and its status.

The folder exists from a run's start. ``summary.json`` carries ``status``:
``running`` while it goes, ``interrupted`` once it stopped on a signal or an
error (continue it with ``--resume``), ``complete`` or ``nonfinite`` at the
end. ``metrics.csv`` grows by a chunk's rows at a time, so a run can be
followed while it goes; every other file is replaced whole (written beside
itself, then renamed), so no reader ever sees half a file. A run killed
outright (``kill -9``) keeps ``running``: its process is gone, and
``--resume`` continues it from its last checkpoint.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import numpy as np

RESUMABLE = ("running", "interrupted")


def fmt(value) -> str:
    """One CSV cell: ints as ints, floats as their shortest exact repr, tuples as ``16/16``."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, str):
        return value
    if isinstance(value, (tuple, list)):  # network widths, as --grid takes them
        return "/".join(str(int(v)) for v in value)
    return repr(float(value))


def write_text(path: Path, text: str):
    """Replace ``path`` with ``text`` whole (a reader sees the old file or the new one)."""
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path: Path, obj, allow_nan: bool = False):
    write_text(path, json.dumps(obj, indent=2, allow_nan=allow_nan) + "\n")


def csv_text(columns, rows) -> str:
    """``rows`` (dicts) as CSV text under ``columns``."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([fmt(row.get(c)) for c in columns])
    return buf.getvalue()


def read_csv_numbers(path: Path) -> list[dict]:
    """A CSV that ``csv_text`` wrote (``metrics.csv``, ``timing.csv``), read back: every cell a float,
    ``None`` where it is empty."""
    with open(path, newline="") as f:
        return [{k: (float(v) if v != "" else None) for k, v in row.items()} for row in csv.DictReader(f)]


class MetricsStream:
    """``metrics.csv`` written as the run goes: whole once, then appended a chunk at a time."""

    def __init__(self, path: Path, columns):
        self.path = path
        self.columns = list(columns)

    def rewrite(self, rows):
        write_text(self.path, csv_text(self.columns, rows))

    def append(self, rows):
        if not rows:
            return
        text = csv_text(self.columns, rows).split("\n", 1)[1]  # without the header
        with open(self.path, "a") as f:
            f.write(text)
            f.flush()


def read_summary(out_dir: Path) -> dict | None:
    """The folder's ``summary.json``, or ``None`` when it has none that reads."""
    try:
        return json.loads((Path(out_dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return None


def check_new_out(out_dir: Path, resume_command: str):
    """``ValueError`` when ``out_dir`` exists: a resumable run says how to continue it."""
    out_dir = Path(out_dir)
    if not out_dir.exists():
        return
    summary = read_summary(out_dir)
    status = summary.get("status") if summary else None
    if status in RESUMABLE:
        raise ValueError(f"{out_dir} holds a run that did not finish (status {status}); "
                         f"continue it with: {resume_command} --resume {out_dir}")
    what = f"a {status} run" if status else "files"
    raise ValueError(f"output folder {out_dir} already exists and holds {what}; choose a new --out")


def save_figure(fig, path: Path, dpi: int = 120):
    """``fig.savefig`` into ``path`` whole."""
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)
