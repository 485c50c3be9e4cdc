"""One compile for every device: a CPU program compiled once, loaded for each other device.

A lane program runs the same one-device program on each device over its own
lanes (``lanes.LaneProgram``), so the devices' programs differ only in the
device they are placed on. XLA:CPU compiles each of them for as long as the
first (measured: CartPole's five-seed programs took 26.1 s on two devices
against 13.8 s on one), and what it builds is the same code: the device is
named only in the executable's device assignment. So the first device's
executable is loaded again for each other device with that device's
assignment, the way JAX's persistent compilation cache serves one entry to
every GPU. Two ways, for the two states of that cache:

- cache on: its key leaves out the device assignment on CPU too (as JAX's
  does on GPU), so the other devices load the entry the first one wrote;
  an executable loaded from the cache cannot be serialized again whole
  (measured: it then fails with "Function ... not found");
- cache off: the first executable, freshly compiled, is serialized and
  loaded for each other device (measured: 0.1 to 0.4 s for a chunk program
  instead of a compile).

Either way it is the same binary, so a lane gives the same numbers on
every device (the outputs were compared bit for bit with each device's own
compile). This reaches under JAX's public API (``jax._src.cache_key``,
``jax._src.compiler``, ``jax.experimental.serialize_executable``); where it
does not hold, each device's program is compiled, as JAX would.
"""

from __future__ import annotations

import io
import logging
import threading

import jax
import numpy as np

logger = logging.getLogger(__name__)


def compile_all(lowered: list, devices: list) -> list:
    """``jax.stages.Compiled`` for each of ``lowered`` (the same program lowered for each of
    ``devices``): compiled once, loaded for the other devices."""
    if len(lowered) == 1:
        return [lowered[0].compile()]
    if jax.config.jax_compilation_cache_dir:
        share_cpu_cache_entries()
        return [low.compile() for low in lowered]  # the first writes the entry the others load
    first = lowered[0].compile()
    text, serialized = lowered[0].as_text(), _serialize(first, devices[0])
    out = [first]
    for low, device in zip(lowered[1:], devices[1:]):
        copy = None
        if serialized is not None and device.platform == "cpu" and low.as_text() == text:
            copy = _load_for(serialized, devices[0], device)
        out.append(copy if copy is not None else low.compile())
    return out


_shared = threading.local()


def share_cpu_cache_entries():
    """Key CPU programs in the persistent cache without their device assignment (idempotent)."""
    from jax._src import cache_key

    if getattr(cache_key.get, "_sottac_shared", False):
        return
    original_hash = getattr(cache_key, "_hash_serialized_compile_options", None)
    if original_hash is None:  # another JAX: keep its keys, and each device compiles (or finds) its own
        logger.info("this JAX's cache keys are not shared between CPU devices")
        return
    original_get = cache_key.get

    def get(module, devices, compile_options, backend, *args, **kwargs):
        _shared.cpu = backend.platform == "cpu"
        try:
            return original_get(module, devices, compile_options, backend, *args, **kwargs)
        finally:
            _shared.cpu = False

    def hash_options(hash_obj, compile_options, strip_device_assignment=False):
        strip = strip_device_assignment or getattr(_shared, "cpu", False)
        return original_hash(hash_obj, compile_options, strip_device_assignment=strip)

    get._sottac_shared = True
    cache_key.get, cache_key._hash_serialized_compile_options = get, hash_options


def _serialize(compiled, device):
    if device.platform != "cpu":
        return None
    try:
        from jax.experimental import serialize_executable

        return serialize_executable.serialize(compiled)
    except Exception as err:  # noqa: BLE001 -- not serializable here: each device compiles its own
        logger.info("compiling for every device: the executable cannot be serialized: %s", err)
        return None


def _load_for(serialized, source, target):
    """The executable ``serialized`` (compiled for ``source``) loaded for ``target``, or ``None``
    where that does not work here."""
    try:
        from jax._src import compiler
        from jax.experimental import serialize_executable as se

        class _Retarget(se._JaxPjrtUnpickler):
            # Every device reference (shardings, the device list) becomes the target, and the
            # executable is loaded with the target's device assignment.
            def persistent_load(self, pid):
                if pid[0] == "exec":
                    options = compiler.get_compile_options(num_replicas=1, num_partitions=1,
                                                           device_assignment=np.array([target]))
                    return self.backend.deserialize_executable(pid[1], self.execution_devices, options)
                if pid[0] == "device":
                    if pid[1] != source.id:
                        raise ValueError(f"the executable names device {pid[1]}, not its own {source.id}")
                    return target
                return super().persistent_load(pid)

        payload, in_tree, out_tree = serialized
        unloaded, args_info, no_kwargs = _Retarget(io.BytesIO(payload), source.client, [target]).load()
        return jax.stages.Compiled(unloaded.load(), [], in_tree.unflatten(args_info), out_tree, no_kwargs=no_kwargs)
    except Exception as err:  # noqa: BLE001 -- any failure here means: compile it instead
        logger.info("compiling for %s instead of loading %s's executable: %s", target, source, err)
        return None
