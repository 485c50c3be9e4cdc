"""One run over several processes (hosts): one lane mesh over every process's devices.

Every process runs the same command with the same flags. ``initialize``
joins them (``jax.distributed.initialize``), after which ``jax.devices()``
lists every process's devices and ``lanes.LaneMesh`` lays the lanes over
all of them: each process computes the lanes on its own devices, with the
one-device program, so a lane gives the numbers it gives in a one-process
run. The host loop of every process sees every lane's outputs (``to_host``
all-gathers them), so every process takes the same decisions (a lane that
became non-finite, the last chunk); the two decisions that depend on one
process's clock or signals, a checkpoint due and a stop requested, are
process 0's, broadcast (``agree``). Process 0 writes the run folder; the
others write only a private temporary copy, removed at the end
(``sottac_jax.runs.run``).

On CPUs the processes talk through gloo (JAX's CPU collectives), so a
cluster of CPU hosts, or several processes on one machine, works too.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None):
    """Join this process to the others; call before the first JAX computation.

    With no arguments the cluster is detected from its launcher's
    environment (SLURM, Open MPI, Kubernetes, ... as ``jax.distributed``
    knows them); otherwise all three are given: the coordinator's
    ``host:port`` (process 0 listens there), how many processes, and this
    one's index in ``[0, num_processes)``.
    """
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise ValueError("give --coordinator, --num-processes and --process-id together (or none of them, "
                         "to detect the cluster from its launcher)")
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"--num-processes must be a positive integer, got {num_processes}")
    if process_id is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    # Without collectives a CPU process sees only its own devices (gloo is jax 0.10's default; older
    # versions had none).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
    except ValueError as err:
        if coordinator is not None:
            raise
        raise ValueError(f"--distributed found no cluster launcher to join ({err}); start the command under one "
                         "(srun, mpirun, ...) or give --coordinator, --num-processes and --process-id") from None


def count() -> int:
    """How many processes run this program."""
    return jax.process_count()


def index() -> int:
    return jax.process_index()


def is_writer() -> bool:
    """Whether this process writes the run's files (process 0)."""
    return jax.process_index() == 0


def local_devices(devices) -> list[tuple[int, Any]]:
    """``(position, device)`` for each of ``devices`` this process drives, in their order."""
    me = jax.process_index()
    return [(i, d) for i, d in enumerate(devices) if d.process_index == me]


def to_host(tree):
    """``tree`` as numpy arrays over all lanes on every process (an all-gather where another process holds some).

    Every process must call it at the same point, with the same tree."""

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def agree(values: np.ndarray) -> np.ndarray:
    """Process 0's ``values`` on every process (itself when one process runs)."""
    if jax.process_count() == 1:
        return values
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(values))


def gather_lanes(tree):
    """Host arrays of this process's lanes (leading axis) as all lanes, on every process."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(np.asarray(x), tiled=True)), tree)
