"""Shared fixtures for the core test suite.

Float64 is switched on per test (``x64``) with ``jax.enable_x64`` as a context
manager, never globally: the trainer tests run in JAX's float32 default.
``variant`` plays the part of ``chex.variants(with_jit=True, without_jit=True)``
for pytest: a test that takes it runs once under ``jax.jit`` and once eagerly.
Compiled programs, every one, are cached on disk across sessions (``JAX_COMPILATION_CACHE_DIR``).
The test process runs on one CPU device, chosen here before any test runs (the
processes the tests start choose their own).
"""

from __future__ import annotations

import os
import tempfile

# One persistent compilation cache for the session's processes, the run
# processes the tests start included (JAX reads the variable when imported):
# the same program compiled twice is loaded the second time.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), f"sottac-jax-test-xla-cache-{os.getuid()}"))
# Every program, however quick to compile (JAX's default keeps only those over 1 s): the tests'
# many small programs and eager operations are most of a warm run's compile time.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

# MuJoCo picks its OpenGL layer when imported; EGL renders without a display (sottac_jax.runs.video).
os.environ.setdefault("MUJOCO_GL", "egl")

import sottac_jax  # noqa: F401, I001  isort: skip  first: sets the XLA:CPU flag before any computation (sottac_jax.xla_cpu)

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest


X64_AT_START = bool(jax.config.jax_enable_x64)

# The commands give CartPole a CPU device per core (``xla_cpu.use_cores``) when JAX has not started
# and no count was chosen. A test that calls a command's ``main`` in this process before anything
# had started JAX would then set the device count of every test after it (a resume expecting one
# device got two). Chosen here, the count is the same in any test order and the commands keep it.
if jax.config.jax_num_cpu_devices < 0 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    jax.config.update("jax_num_cpu_devices", 1)


@pytest.fixture
def x64():
    """Run the test (and the fixtures that depend on this one) in float64."""
    with jax.enable_x64(True):
        assert jnp.zeros(()).dtype == jnp.float64
        yield


def _without_jit(fn, **kwargs):
    del kwargs
    return fn


@pytest.fixture(params=["with_jit", "without_jit"])
def variant(request):
    """``jax.jit`` or the identity, like a chex variant."""
    return jax.jit if request.param == "with_jit" else _without_jit


def to_float64(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), tree)


def ravel(tree) -> jax.Array:
    return jax.flatten_util.ravel_pytree(tree)[0]


def dense_from_operator(operator, params) -> np.ndarray:
    """kfac-jax style: apply ``operator`` to every basis vector, stack the columns."""
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    eye = np.eye(flat.shape[0], dtype=flat.dtype)
    operator = jax.jit(operator)  # one program for every column (eager, each column retraces it)
    columns = [ravel(operator(unravel(jnp.asarray(e)))) for e in eye]
    return np.stack([np.asarray(c) for c in columns], axis=1)
