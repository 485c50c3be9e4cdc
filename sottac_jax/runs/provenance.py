"""Where a run's numbers came from: the machine, XLA's settings, the package versions, the commit.

XLA:CPU compiles for the host's instruction set and its kernels pick their
blocking from the host, so the same seed can round differently on another
CPU; a result is reproducible where this record matches.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
from pathlib import Path

PACKAGES = ("jax", "jaxlib", "optax", "flax", "chex", "gymnax", "brax", "mujoco", "mujoco-mjx", "gymnasium",
            "box2d", "numpy", "scipy", "orbax-checkpoint")
# Highest first: the widest vector instruction set the host's /proc/cpuinfo flags name.
ISAS = (("avx512f", "AVX512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4_2"))


def _cpuinfo() -> tuple[str | None, set[str]]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or None, set()
    model, flags = None, set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, flags


def host_isa(flags: set[str]) -> str | None:
    return next((name for flag, name in ISAS if flag in flags), None)


def xla_isa(xla_flags: str, host: str | None) -> str | None:
    """The instruction set XLA:CPU compiles for: ``--xla_cpu_max_isa`` where it caps the host's."""
    cap = None
    for flag in xla_flags.split():
        if flag.startswith("--xla_cpu_max_isa="):
            cap = flag.split("=", 1)[1].upper()
    order = [name for _, name in ISAS]
    if cap is None or host is None:
        return cap or host
    key = cap.split("_")[0] if cap.startswith("AVX512") else cap
    if key in order and order.index(key) > order.index(host):  # a cap below the host's
        return cap
    return host


def _versions() -> dict[str, str | None]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_commit() -> str | None:
    """The checkout's commit (``+dirty`` with uncommitted changes), ``None`` outside one."""
    root = Path(__file__).resolve().parents[2]  # sottac_jax/runs/provenance.py -> the checkout
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode:
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def provenance(devices) -> dict:
    """The record ``summary.json`` keeps as ``provenance``."""
    model, flags = _cpuinfo()
    host = host_isa(flags)
    xla_flags = os.environ.get("XLA_FLAGS", "")
    devices = list(devices)
    return {
        "cpu": model,
        "cpu_isa": host,
        "xla_cpu_isa": xla_isa(xla_flags, host),
        "cpu_count": os.cpu_count(),
        "device_kind": devices[0].device_kind if devices else None,
        "device_count": len(devices),
        "xla_flags": xla_flags,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": _versions(),
        "git_commit": git_commit(),
    }
