"""The lane layout: lanes of (hyperparameter point, seed), their padding, and the device mesh over them.

A lane is one (hyperparameter point, seed): its ``HParams`` and its raw PRNG
key (``Lanes``, ``config_lanes``). A lane program (``LaneProgram``) runs a
lane-vmapped function with its lane axis laid over a one-dimensional device
mesh (``LaneMesh``); the lanes are padded to the mesh's width with copies of
the first (``pad_lanes``) and the padding is dropped from what is kept
(``real_lanes``). The drivers (``sottac_jax.training.drivers``) build their programs
on it.
"""

from __future__ import annotations

import concurrent.futures
import math
from typing import Mapping, NamedTuple, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from sottac_jax import envs
from sottac_jax.training import device_copies, processes
from sottac_jax.training.learner import HParams, stack_hparams

LANE_AXIS = "lanes"


class LaneMesh:
    """A one-dimensional mesh over the lane axis of every input and output.

    ``width(n)`` is the number of lanes a program runs for ``n`` real ones:
    a multiple of the device count with at least two lanes per device,
    because on XLA:CPU a vmap of width 1 rounds differently from a lane of a
    wider one (the simplifier drops the batch dimension and the dot over the
    samples sums in another order), and lanes of widths >= 2 agree bit for
    bit. The extra lanes are copies of the first and are dropped from every
    output by the caller.
    """

    def __init__(self, devices=None):
        self.devices = list(jax.devices() if devices is None else devices)
        self.mesh = jax.sharding.Mesh(np.asarray(self.devices), (LANE_AXIS,))
        self.lane = NamedSharding(self.mesh, PartitionSpec(LANE_AXIS))
        self.replicated = NamedSharding(self.mesh, PartitionSpec())

    @classmethod
    def for_lanes(cls, lanes: int, devices=None, side_by_side: bool = True) -> "LaneMesh":
        """The mesh for programs of up to ``lanes`` real lanes: ``devices`` when given; otherwise
        from each process the same number of its devices, as many as hold two real lanes each
        (at least one; one CPU device where the env's programs must not run
        ``side_by_side``, ``EnvSpec``). More devices would only run padding lanes (a lone
        seed on two devices is four lanes, two of them copies), and each takes memory and
        a load of every program (``device_copies``)."""
        if devices is None:
            by_process: dict[int, list] = {}
            for d in jax.devices():
                by_process.setdefault(d.process_index, []).append(d)
            fewest = min(len(ds) for ds in by_process.values())
            k = max(1, min(fewest, lanes // (2 * len(by_process))))
            if not side_by_side and jax.devices()[0].platform == "cpu":
                k = 1
            devices = [d for p in sorted(by_process) for d in by_process[p][:k]]
        return cls(devices)

    @classmethod
    def for_config(cls, config, lanes: int | None = None, devices=None) -> "LaneMesh":
        """``for_lanes`` for a run of ``config``: ``lanes`` real lanes (default: one per seed)."""
        return cls.for_lanes(len(config.seeds) if lanes is None else lanes, devices,
                             envs.get_spec(config.env, config.physics).side_by_side)

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def width(self, lanes: int) -> int:
        per_device = max(2, math.ceil(lanes / self.num_devices))
        return per_device * self.num_devices

    def put(self, tree):
        """Host arrays over all lanes (leading axis), split over the lanes' devices; under
        several processes each places the lanes of its own devices."""
        return jax.tree.map(lambda x: jax.make_array_from_callback(np.shape(x), self.lane, lambda i: np.asarray(x)[i]),
                            tree)

    def local_lanes(self, width: int) -> slice:
        """Which of ``width`` lanes this process's devices hold (all of them on one process)."""
        owners = [d.process_index for d in self.devices]
        if owners != sorted(owners):  # so that all-gathered lanes (in process order) are in lane order
            raise ValueError(f"the lane mesh's devices are not in process order: {owners}")
        mine = [i for i, _ in processes.local_devices(self.devices)]
        k = width // self.num_devices
        return slice(mine[0] * k, (mine[-1] + 1) * k)

    def to_local(self, tree):
        """This process's lanes of lane-sharded arrays, as numpy (all lanes on one process)."""
        if processes.count() == 1:
            return jax.tree.map(np.asarray, tree)

        def mine(x):
            shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
            return np.concatenate([np.asarray(s.data) for s in shards])

        return jax.tree.map(mine, tree)

    def from_local(self, tree):
        """Host arrays of this process's lanes as lane-sharded arrays over all of them (unchanged
        on one process, where they are all the lanes)."""
        if processes.count() == 1:
            return tree
        return jax.tree.map(lambda x: jax.make_array_from_process_local_data(self.lane, np.asarray(x)), tree)

    def jit(self, fn, lane_args: tuple[bool, ...], donate_argnums=()) -> "LaneProgram":
        """``fn`` compiled over the lanes: argument ``i`` split over them where
        ``lane_args[i]`` (the same on every device otherwise), every output
        split over them (``LaneProgram``)."""
        donate = (donate_argnums,) if isinstance(donate_argnums, int) else tuple(donate_argnums)
        return LaneProgram(self, fn, tuple(lane_args), donate)


class LaneProgram:
    """A jitted lane function laid over a ``LaneMesh``; inputs and outputs sharded over the lanes.

    On one device it is ``jax.jit`` with the lane shardings. On several,
    every device runs the one-device program over its own lanes, and the
    outputs are assembled without a copy into arrays sharded over the lane
    axis (``mesh.lane``). Why not one program partitioned over the mesh: on
    XLA:CPU the partitioned program (jit shardings, ``shard_map`` and
    ``pmap`` alike, measured) fuses differently and rounds differently from
    the one-device program, so a lane would not give the numbers it gives on
    one device, while the one-device program gives every lane bit for bit
    at any width >= 2. XLA compiles the program once, for the first device;
    the others load that executable (``device_copies``).
    """

    def __init__(self, mesh: LaneMesh, fn, lane_args: tuple[bool, ...], donate_argnums: tuple[int, ...] = (),
                 executables: list | None = None):
        self.mesh, self.fn, self.lane_args, self.donate_argnums = mesh, fn, lane_args, donate_argnums
        if mesh.num_devices == 1:
            shardings = tuple(mesh.lane if lane else mesh.replicated for lane in lane_args)
            self._jit = jax.jit(fn, in_shardings=shardings, out_shardings=mesh.lane, donate_argnums=donate_argnums)
        else:
            self._jit = jax.jit(fn, donate_argnums=donate_argnums)
        self._executables = executables

    def eval_shape(self, *args):
        """The outputs' ``ShapeDtypeStruct`` s over all lanes."""
        return jax.eval_shape(self.fn, *args)

    def lower(self, *args) -> "LoweredLanes":
        """The program for these arguments (arrays or ``ShapeDtypeStruct`` s over all lanes), one per
        device this process drives."""
        devices = [d for _, d in processes.local_devices(self.mesh.devices)]
        return LoweredLanes(self, [self._jit.lower(*part) for part in self._split(args)], devices)

    def __call__(self, *args):
        if self.mesh.num_devices == 1:
            return (self._executables[0] if self._executables else self._jit)(*args)
        parts = self._split(args)
        run = self._executables or [self._jit] * len(parts)
        return self._assemble([f(*part) for f, part in zip(run, parts)])

    def _split(self, args) -> list[tuple]:
        """The arguments of each device this process drives: its lanes of the lane
        arguments, the others whole."""
        if self.mesh.num_devices == 1:
            return [args]
        devices = self.mesh.devices
        if len(args) != len(self.lane_args):
            raise TypeError(f"this lane program takes {len(self.lane_args)} arguments, got {len(args)}")

        def part(x, d: int, lane: bool):
            device = devices[d]
            if lane and np.shape(x)[0] % len(devices):
                raise ValueError(f"{np.shape(x)[0]} lanes cannot be split over {len(devices)} devices; "
                                 "pad them to LaneMesh.width(n)")
            if isinstance(x, jax.ShapeDtypeStruct):
                shape = (x.shape[0] // len(devices),) + x.shape[1:] if lane else x.shape
                return jax.ShapeDtypeStruct(shape, x.dtype, sharding=jax.sharding.SingleDeviceSharding(device))
            if not lane:
                return jax.device_put(x, device)
            if isinstance(x, jax.Array) and x.sharding == self.mesh.lane:
                return next(s.data for s in x.addressable_shards if s.device == device)
            k = np.shape(x)[0] // len(devices)
            return jax.device_put(x[d * k:(d + 1) * k], device)

        return [tuple(jax.tree.map(lambda x, d=d, lane=lane: part(x, d, lane), a)
                      for a, lane in zip(args, self.lane_args)) for d, _ in processes.local_devices(devices)]

    def _assemble(self, outs: list):
        # Every device holds as many lanes; under several processes only this one's are in outs.
        def whole(*parts):
            shape = (parts[0].shape[0] * self.mesh.num_devices,) + parts[0].shape[1:]
            return jax.make_array_from_single_device_arrays(shape, self.mesh.lane, list(parts))

        return jax.tree.map(whole, *outs)


class LoweredLanes:
    """A ``LaneProgram`` lowered for its arguments: one ``jax.stages.Lowered`` per device this
    process drives (``devices``, in the same order)."""

    def __init__(self, program: LaneProgram, lowered: list, devices: list):
        self.program, self.lowered, self.devices = program, lowered, devices

    def compile(self) -> LaneProgram:
        """The program with every device's executable: the first device's compiled, loaded again
        for the others (``device_copies``)."""
        executables = device_copies.compile_all(self.lowered, self.devices)
        p = self.program
        return LaneProgram(p.mesh, p.fn, p.lane_args, p.donate_argnums, executables)


K = TypeVar("K")


def compile_all(lowered: Mapping[K, "LoweredLanes | jax.stages.Lowered"]) -> dict[K, object]:
    """Every lowered program compiled, side by side in threads (XLA compiles without the GIL):
    a run's programs compile in about the time of the longest when there are cores for them
    (measured, native Humanoid's init, rollout-key and update programs on 2 cores: 6.2 s
    against 8.1 s one after another). ``{name: compiled}`` in ``lowered``'s order."""
    if len(lowered) <= 1:
        return {name: low.compile() for name, low in lowered.items()}
    with concurrent.futures.ThreadPoolExecutor(len(lowered), thread_name_prefix="compile") as pool:
        futures = {name: pool.submit(low.compile) for name, low in lowered.items()}
        return {name: f.result() for name, f in futures.items()}


class Lanes(NamedTuple):
    """The per-lane inputs: raw keys ``[L, 2]`` and ``HParams`` of ``[L]`` leaves."""

    keys: np.ndarray
    hparams: HParams

    def pad(self, width: int) -> "Lanes":
        """``width`` lanes: these, then copies of the first."""
        return pad_lanes(self, width)


def pad_lanes(tree, width: int):
    """Host arrays of ``n`` lanes (leading axis) as ``width``: these, then copies of the first.

    A padding lane runs what the first runs, bit for bit (``LaneMesh``), so
    a state saved without its padding (``real_lanes``) comes back whole."""
    n = np.shape(jax.tree.leaves(tree)[0])[0]
    if width < n:
        raise ValueError(f"cannot pad {n} lanes to {width}")
    take = np.concatenate([np.arange(n), np.zeros((width - n,), int)])
    return jax.tree.map(lambda x: np.asarray(x)[take], tree)


def real_lanes(tree, n: int):
    """The first ``n`` lanes of every leaf (host arrays or ``ShapeDtypeStruct`` s): without the padding."""
    def first(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.ShapeDtypeStruct((n,) + x.shape[1:], x.dtype)
        return x[:n]

    return jax.tree.map(first, tree)


def seed_keys(seeds) -> np.ndarray:
    """``[S, 2]`` raw PRNG keys, one per run seed."""
    return np.asarray(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, dtype=jnp.uint32)))


def config_lanes(config, seeds=None) -> Lanes:
    """The lanes of one point: ``config``'s hyperparameters for each of ``seeds``
    (default ``config.seeds``), unpadded."""
    seeds = list(config.seeds if seeds is None else seeds)
    return Lanes(seed_keys(seeds), stack_hparams([HParams.from_config(config)] * len(seeds)))
