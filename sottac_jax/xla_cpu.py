"""XLA:CPU settings: a lane independent of the vmap's width; a CPU device per core (``use_cores``).

XLA:CPU (jaxlib 0.10) hands large reductions to YNNPACK (``__ynn_fusion``),
whose summation order depends on the whole array's size, batch dimension
included. A sum over the samples of a ``[seeds, 4096, 64]`` array then rounds
differently at 5 seeds than at 2 or 3 (measured: 1.5e-5 on sums of size ~60),
and every MLP bias gradient is such a sum. Through training the difference
grows until runs of one seed alone and of the same seed among others part
(LunarLander's θ differed by 3e-8 after three updates, Reacher's by 4e-6).
XLA's own reduction emitter sums each lane in one order at every width, so
YNNPACK's reduce fusion is switched off; its dot and elementwise fusions stay
(batched dots were measured lane-for-lane identical at widths 2 to 6).

``XLA_FLAGS`` is read once, when the first computation starts the CPU
backend, so this module must run before that: ``sottac_jax`` imports it
first. A flag the user already set for this option is left alone.
"""

from __future__ import annotations

import importlib.metadata
import os
import warnings

FLAG_NAME = "xla_cpu_experimental_ynn_fusion_type"
FLAG = f"--{FLAG_NAME}=-reduce"
# An XLA build without the option aborts the process on an unknown flag, so it
# is only set where it was verified to exist.
VERIFIED_JAXLIB = ("0.10.",)


def apply_flag() -> bool:
    """Add ``FLAG`` to ``XLA_FLAGS``; return whether it is in effect for this process."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG_NAME in flags:
        return FLAG in flags.split()
    if not importlib.metadata.version("jaxlib").startswith(VERIFIED_JAXLIB):
        return False
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        warnings.warn(
            f"sottac_jax was imported after JAX started its backends, so {FLAG} is not in effect: "
            "seeds run in one vmap may differ in the last bits from the same seeds run alone. "
            "Import sottac_jax before the first JAX computation, or set the flag in XLA_FLAGS.",
            stacklevel=3,
        )
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True


IN_EFFECT = apply_flag()


def use_cores() -> int | None:
    """One CPU device per usable core, unless the number was chosen (``JAX_NUM_CPU_DEVICES``,
    ``--xla_force_host_platform_device_count``, ``jax_num_cpu_devices``) or JAX has started;
    the number set, or ``None``.

    XLA:CPU runs a program like a chunk on about one core, so one device leaves
    the others idle; each device runs the lane program over its own lanes
    (``lanes.LaneMesh``), and a lane gives the same numbers on any number of
    devices. Measured on 2 cores: CartPole's 80-lane sweep 1.84× and its
    five-seed run 1.36× faster on two devices, compiling once
    (``device_copies``). Not for MJX, whose programs must not run side by side
    (``EnvSpec.side_by_side``): the commands call this only for other envs.
    """
    import jax
    from jax._src import xla_bridge

    from sottac_jax.envs.host_vector import usable_cores

    # JAX reads JAX_NUM_CPU_DEVICES into jax_num_cpu_devices; the XLA flag it leaves to XLA.
    chosen = jax.config.jax_num_cpu_devices >= 0 or "xla_force_host_platform_device_count" in os.environ.get(
        "XLA_FLAGS", "")
    if chosen or xla_bridge.backends_are_initialized():
        return None
    count = usable_cores()
    jax.config.update("jax_num_cpu_devices", count)
    return count
