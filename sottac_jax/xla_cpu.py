"""The XLA:CPU setting that makes a seed's lane of a vmap independent of its width.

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
