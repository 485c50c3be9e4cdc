"""A lane program compiled once for all of its CPU devices; a mesh of as many devices as it needs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import tiny

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

# Runs in a fresh process on two CPU devices: a lane program over both, compiled
# through ``LoweredLanes.compile``; prints how many XLA compiles and cache hits
# that took, and whether each device's outputs are bit for bit those of the
# device's own compile.
PROGRAM = r"""
import json, sys
import sottac_jax, jax, jax.numpy as jnp, numpy as np
from sottac_jax.training.lanes import LaneMesh


cache = sys.argv[1]
if cache != "off":
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
counts = {"compiles": 0, "hits": 0}
jax.monitoring.register_event_duration_secs_listener(
    lambda name, _s, **_: counts.__setitem__("compiles", counts["compiles"] + (name == "/jax/core/compile/backend_compile_duration")))
jax.monitoring.register_event_listener(
    lambda name, **_: counts.__setitem__("hits", counts["hits"] + (name == "/jax/compilation_cache/cache_hits")))

def lane(x, w):
    def body(h, _):
        h = jnp.tanh(h @ w) + 0.1 * jnp.sin(h)
        return h, h.sum()
    return jax.lax.scan(body, x, None, length=50)[1]

mesh = LaneMesh(jax.devices()[:2])
program = mesh.jit(jax.vmap(lane, (0, None)), (True, False))
x = np.linspace(-1.0, 1.0, 4 * 8 * 16, dtype=np.float32).reshape(4, 8, 16)
w = np.linspace(-0.3, 0.3, 16 * 16, dtype=np.float32).reshape(16, 16)
lowered = program.lower(x, w)
before = dict(counts)
compiled = lowered.compile()
took = {k: counts[k] - before[k] for k in counts}
took["compiles"] -= took["hits"]  # JAX times a load from the cache as a compile too
out = np.asarray(compiled(x, w))
own = [np.asarray(jax.jit(jax.vmap(lane, (0, None))).lower(*part).compile()(*part)) for part in program._split((x, w))]
placed = [str(jax.tree.leaves(e.input_shardings)[0]._device) for e in compiled._executables]
print(json.dumps({**took, "same": bool(np.array_equal(out, np.concatenate(own))), "placed": placed}))
"""


def _run(code: str, *args, env: dict) -> str:
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[-1]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES",
                                                           "JAX_COMPILATION_CACHE_DIR")}
    return {**env, **extra}


def test_without_the_cache_the_second_device_loads_the_first_ones_executable():
    got = json.loads(_run(PROGRAM, "off", env=_env(JAX_NUM_CPU_DEVICES="2")))
    assert got["compiles"] == 1, got  # one XLA compile for two devices
    assert got["same"], got
    assert got["placed"] == ["cpu:0", "cpu:1"], got


def test_with_the_cache_both_devices_share_one_entry(tmp_path):
    first = json.loads(_run(PROGRAM, str(tmp_path), env=_env(JAX_NUM_CPU_DEVICES="2")))
    assert (first["compiles"], first["hits"], first["same"]) == (1, 1, True), first
    again = json.loads(_run(PROGRAM, str(tmp_path), env=_env(JAX_NUM_CPU_DEVICES="2")))
    assert (again["compiles"], again["hits"], again["same"]) == (0, 2, True), again


def test_a_mesh_takes_as_many_devices_as_hold_two_real_lanes():
    """And one CPU device for an env whose programs must not run side by side (MJX's)."""
    cases = [(1, True, 1), (3, True, 1), (5, True, 2), (80, True, 2), (80, False, 1)]
    code = ("import json, sys, sottac_jax, jax; from sottac_jax.training.lanes import LaneMesh; "
            "print(json.dumps([LaneMesh.for_lanes(n, side_by_side=s).num_devices for n, s, _ in json.loads(sys.argv[1])]))")
    assert json.loads(_run(code, json.dumps(cases), env=_env(JAX_NUM_CPU_DEVICES="2"))) == [d for _, _, d in cases]


def test_an_mjx_run_takes_one_cpu_device():
    """MJX Humanoid keeps one device of two; CartPole and native-physics Humanoid (stepped on the host,
    only the update on the devices) take both."""
    code = ("import sottac_jax, jax; from sottac_jax.training.lanes import LaneMesh; "
            "from sottac_jax.defaults import default_config; "
            "mesh = lambda env, method, **kw: LaneMesh.for_config(default_config(env, method, seeds=tuple(range(8)), "
            "**kw)).num_devices; "
            "print(mesh('humanoid', 'trpo', physics='mjx'), mesh('cartpole', 'acgn2'), "
            "mesh('humanoid', 'trpo', physics='native'))")
    assert _run(code, env=_env(JAX_NUM_CPU_DEVICES="2")).split() == ["1", "2", "2"]


def test_the_commands_give_a_gymnax_env_a_cpu_device_per_core(tmp_path):
    out = tmp_path / "run"
    # Two lanes per device: the program of tiny.py's two-lane runs, from the session's compilation cache.
    proc = subprocess.run([sys.executable, "-m", "experiments.train", "--env", "cartpole", "--seeds", "42", "100", "7",
                           "9", *tiny.FLAGS, "--total-steps", str(tiny.CHUNK_STEPS), "--quiet", "--out", str(out)],
                          capture_output=True, text=True,
                          env=_env(JAX_COMPILATION_CACHE_DIR=os.environ["JAX_COMPILATION_CACHE_DIR"]))
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "summary.json").read_text())["devices"] == min(len(os.sched_getaffinity(0)), 2)


def test_use_cores_leaves_a_chosen_count_alone():
    code = "import sottac_jax, jax; from sottac_jax import xla_cpu; print(xla_cpu.use_cores(), jax.device_count())"
    assert _run(code, env=_env()).split() == [str(len(os.sched_getaffinity(0)))] * 2
    assert _run(code, env=_env(JAX_NUM_CPU_DEVICES="1")).split() == ["None", "1"]
    assert _run(code, env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=3")).split() == ["None", "3"]
