"""Drivers: a learner and a collector composed over lanes, laid over the local devices.

A lane is one (hyperparameter point, seed): its ``HParams`` and its raw PRNG
key. A driver runs every lane of one static configuration in one
``jit(vmap(...))`` program per phase (init, a chunk of iterations,
evaluation), its lane axis sharded over a one-dimensional device mesh
(``LaneMesh``). ``make_driver`` picks the driver for the env family:

- ``JaxDriver``: the scan collector, so a chunk of ``iterations_per_chunk``
  iterations (rollout, critic, actor) is one ``lax.scan``;
- ``HostDriver``: the host collector (gymnasium) and one jitted update per
  iteration.

Both take and return the same ``RunState`` and metrics, so the host loop in
``sottac_jax.run`` does not know which one it drives.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from sottac_jax import collectors, device_copies, envs, learner, processes
from sottac_jax.episodes import EpisodeStats, EvalMetrics, Transition
from sottac_jax.learner import HParams, IterationMetrics, LearnerSpec, LearnerState, PolicyView, stack_hparams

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
                             envs.get_spec(config.env).side_by_side)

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


@flax.struct.dataclass
class RunState:
    """Everything one lane carries: its learner, its envs (``None`` when the host
    steps them) and its hyperparameters."""

    learner: LearnerState
    env: Any
    hparams: HParams


def seed_keys(seeds) -> np.ndarray:
    """``[S, 2]`` raw PRNG keys, one per run seed."""
    return np.asarray(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, dtype=jnp.uint32)))


def config_lanes(config, seeds=None) -> Lanes:
    """The lanes of one point: ``config``'s hyperparameters for each of ``seeds``
    (default ``config.seeds``), unpadded."""
    seeds = list(config.seeds if seeds is None else seeds)
    return Lanes(seed_keys(seeds), stack_hparams([HParams.from_config(config)] * len(seeds)))


def _collector_key(key):
    # The learner uses the other four of these five (learner.init).
    return jax.random.split(key, 5)[2]


class JaxDriver:
    """Environments stepped inside the jitted scan (gymnax, brax/MJX)."""

    def __init__(self, config, env, mesh: LaneMesh | None = None):
        self.config = config
        self.env = env
        self.mesh = mesh or LaneMesh.for_config(config)
        self.spec = LearnerSpec.from_config(config, env)
        spec, k = self.spec, config.iterations_per_chunk

        def init_lane(args):
            hp, key = args
            return RunState(
                learner=learner.init(spec, hp, key),
                env=collectors.scan_reset(spec, env, _collector_key(key)),
                hparams=hp,
            )

        def iteration(state: RunState, _):
            key, k_roll = jax.random.split(state.learner.key)
            carry, traj, ep = collectors.scan_rollout(spec, state.hparams, env, state.learner, state.env, k_roll)
            new, metrics = learner.update(spec, state.hparams, state.learner.replace(key=key), traj, ep)
            return state.replace(learner=new, env=carry), metrics

        def chunk(state: RunState):
            return jax.lax.scan(iteration, state, None, length=k)

        # Lanes initialise one after another (lax.map, not vmap): on jaxlib 0.10 the
        # orthogonal initialisers' batched QRs run side by side and can deadlock
        # XLA:CPU's intra-op thread pool (every worker waits in ParallelBatchMap).
        self._init = self._init_fn = self.mesh.jit(lambda hp, keys: jax.lax.map(init_lane, (hp, keys)), (True, True))
        self._chunk = self.mesh.jit(jax.vmap(chunk), (True,), donate_argnums=0)
        self._eval_lane = lambda state, n: collectors.scan_evaluate(spec, state.hparams, env, state.learner, n)
        self._eval = {}
        self._returns = {}

    def _eval_fn(self, num_episodes: int):
        if num_episodes not in self._eval:
            fn = jax.vmap(functools.partial(self._eval_lane, n=num_episodes))
            self._eval[num_episodes] = self.mesh.jit(fn, (True,))
        return self._eval[num_episodes]

    def lower(self, lanes: Lanes) -> dict:
        """``{"init", "chunk", episodes: LoweredLanes}``: the programs a run compiles for ``lanes``,
        one evaluation per episode count (periodic and final)."""
        shapes = self._init_fn.eval_shape(lanes.hparams, lanes.keys)
        lowered = {"init": self._init_fn.lower(lanes.hparams, lanes.keys), "chunk": self._chunk.lower(shapes)}
        for n in sorted({self.config.eval_episodes, self.config.final_eval_episodes}):
            lowered[n] = self._eval_fn(n).lower(shapes)
        return lowered

    def compile(self, lanes: Lanes) -> float:
        """Compile init, the chunk and both evaluations for ``lanes``; the seconds it took."""
        start = time.perf_counter()
        programs = {name: low.compile() for name, low in self.lower(lanes).items()}
        self._init, self._chunk = programs.pop("init"), programs.pop("chunk")
        self._eval.update(programs)
        return time.perf_counter() - start

    def init(self, lanes: Lanes) -> RunState:
        return self._init(lanes.hparams, lanes.keys)

    def state_shapes(self, lanes: Lanes) -> RunState:
        """The ``RunState`` of ``lanes`` as ``ShapeDtypeStruct`` s (what a checkpoint holds)."""
        return self._init_fn.eval_shape(lanes.hparams, lanes.keys)

    def restore(self, lanes: Lanes, state: RunState) -> RunState:
        """A saved ``RunState`` (host arrays) back on the lanes' devices, to continue exactly."""
        return self.mesh.put(state)

    def chunk(self, state: RunState) -> tuple[RunState, IterationMetrics]:
        return self._chunk(state)

    def evaluate(self, state: RunState, num_episodes: int) -> EvalMetrics:
        return self._eval_fn(num_episodes)(state)

    def episode_returns(self, state: RunState, num_episodes: int) -> jax.Array:
        """``[L, 2E]``: each lane's fresh episodes' returns, sampled then greedy (what ``evaluate`` averages)."""
        if num_episodes not in self._returns:
            spec, env = self.spec, self.env
            fn = jax.vmap(lambda s: collectors.scan_episode_returns(spec, s.hparams, env, s.learner, num_episodes))
            self._returns[num_episodes] = self.mesh.jit(fn, (True,))
        return self._returns[num_episodes](state)

    def close(self):
        pass


class HostDriver:
    """Host-stepped environments (gymnasium): the host collector, one jitted update.

    Per iteration, for all lanes at once: the host steps every lane's envs
    for ``rollout_steps`` steps (one call of a jitted, lane-vmapped ``act``
    per step), then one jitted ``vmap(learner.update)`` runs critic then
    actor on the batch. What a batch holds is what the scan collector gives.
    Under several processes each steps the envs of its own devices' lanes
    (``LaneMesh.local_lanes``), and the evaluations are all-gathered.
    """

    def __init__(self, config, env, mesh: LaneMesh | None = None, num_workers: int | None = None):
        self.config = config
        self.env = env
        self.mesh = mesh or LaneMesh.for_config(config)
        self.spec = LearnerSpec.from_config(config, env)
        self.collector = collectors.HostCollector(self.spec, env, self.mesh, num_workers)
        self.timing = self.collector.timing
        self._identity = None
        spec, horizon = self.spec, config.rollout_steps

        def begin_rollout(state: LearnerState):
            # As the scan driver's iteration: one split for the rollout, one key per step.
            key, k_roll = jax.random.split(state.key)
            return state.replace(key=key), jax.random.split(k_roll, horizon)

        def init_lane(args):
            hp, key = args
            return learner.init(spec, hp, key)

        self._init = self._init_fn = self.mesh.jit(lambda hp, keys: jax.lax.map(init_lane, (hp, keys)), (True, True))
        self._begin = self.mesh.jit(jax.vmap(begin_rollout), (True,))
        self._update = self.mesh.jit(
            jax.vmap(functools.partial(learner.update, spec)), (True, True, True, True), donate_argnums=1
        )

    def compile(self, lanes: Lanes) -> float:
        """Start the env workers; compile init, act, update and evaluation's act for ``lanes``."""
        start = time.perf_counter()
        shapes = self._init.eval_shape(lanes.hparams, lanes.keys)
        hp = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), lanes.hparams)
        self._identity = collectors.lane_identity(*self._local(lanes))
        self.collector._set_lanes(self._identity)
        traj, ep = self._batch_shapes(lanes.keys.shape[0])
        step_keys = self._begin.eval_shape(shapes)[1]
        view = PolicyView(shapes.policy_params, shapes.obs_stats)
        self.collector.compile(hp, view, step_keys, sorted({self.config.eval_episodes, self.config.final_eval_episodes}))
        self._init = self._init.lower(lanes.hparams, lanes.keys).compile()
        self._begin = self._begin.lower(shapes).compile()
        self._update = self._update.lower(hp, shapes, traj, ep).compile()
        return time.perf_counter() - start

    def init(self, lanes: Lanes) -> RunState:
        """Fresh learners for the lanes and freshly seeded, reset training envs."""
        state = self._init(lanes.hparams, lanes.keys)
        mine = self._local(lanes)
        self._identity = collectors.lane_identity(*mine)
        # The envs are seeded from the lane's own key (its numpy SeedSequence), not a split of it.
        self.collector.reset(self._identity, mine.keys)
        return RunState(learner=state, env=None, hparams=self.mesh.put(lanes.hparams))

    def state_shapes(self, lanes: Lanes) -> RunState:
        """The ``RunState`` of ``lanes`` as ``ShapeDtypeStruct`` s: the learners and
        hyperparameters (a gymnasium env cannot be saved)."""
        learner_shapes = self._init_fn.eval_shape(lanes.hparams, lanes.keys)
        hp = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), lanes.hparams)
        return RunState(learner=learner_shapes, env=None, hparams=hp)

    def restore(self, lanes: Lanes, state: RunState) -> RunState:
        """A saved ``RunState``'s learners back on the devices, with fresh training envs.

        The envs cannot be saved, so they are reset, seeded from the lane key
        and the iteration reached (``env_seeds(key, n, TRAIN_STREAM, iteration)``):
        the learners continue exactly, the episodes in progress are lost.
        """
        ls = self.mesh.put(state.learner)
        mine = self._local(lanes)
        self._identity = collectors.lane_identity(*mine)
        iteration = int(np.asarray(state.learner.iteration).reshape(-1)[0])
        self.collector.reset(self._identity, mine.keys, iteration=iteration)
        return RunState(learner=ls, env=None, hparams=self.mesh.put(lanes.hparams))

    def rollout(self, state: RunState) -> tuple[RunState, Transition, EpisodeStats]:
        """One batch of every lane: ``(state with its keys advanced, Transition [L, T, N, ...], EpisodeStats [L])``."""
        ls, step_keys = self._begin(state.learner)
        traj, ep = self.collector.rollout(state.hparams, PolicyView(ls.policy_params, ls.obs_stats), step_keys)
        return state.replace(learner=ls), traj, ep

    def update(self, state: RunState, traj: Transition, ep: EpisodeStats) -> tuple[RunState, IterationMetrics]:
        """Critic then actor of every lane on its batch."""
        t0 = time.perf_counter()
        ls, metrics = self._update(state.hparams, state.learner, *self.mesh.from_local((traj, ep)))
        jax.block_until_ready(ls.policy_params)
        self.timing.update_s += time.perf_counter() - t0
        return state.replace(learner=ls), metrics

    def chunk(self, state: RunState) -> tuple[RunState, IterationMetrics]:
        """``iterations_per_chunk`` iterations; metrics ``[L, K]`` (numpy)."""
        rows = []
        for _ in range(self.config.iterations_per_chunk):
            state, traj, ep = self.rollout(state)
            state, metrics = self.update(state, traj, ep)
            rows.append(metrics)
        stacked = jax.tree.map(lambda *xs: np.stack(xs, axis=1), *processes.to_host(rows))
        return state, IterationMetrics(*stacked)

    def evaluate(self, state: RunState, num_episodes: int) -> EvalMetrics:
        ls = state.learner
        view = PolicyView(ls.policy_params, ls.obs_stats)
        mine = self.collector.evaluate(state.hparams, view, ls.eval_key, ls.iteration, self._identity, num_episodes)
        return processes.gather_lanes(mine)

    def episode_returns(self, state: RunState, num_episodes: int) -> np.ndarray:
        """``[L, 2E]``: each lane's fresh episodes' returns, sampled then greedy (what ``evaluate`` averages)."""
        ls = state.learner
        view = PolicyView(ls.policy_params, ls.obs_stats)
        return processes.gather_lanes(self.collector.episode_returns(state.hparams, view, ls.eval_key, ls.iteration,
                                                                     self._identity, num_episodes))

    def _local(self, lanes: Lanes) -> Lanes:
        """The lanes whose envs this process steps (all of them on one process)."""
        mine = self.mesh.local_lanes(lanes.keys.shape[0])
        return jax.tree.map(lambda x: np.asarray(x)[mine], lanes)

    def close(self):
        self.collector.close()

    def _batch_shapes(self, lanes: int):
        cfg, space = self.config, self.env.action_space
        horizon, n, obs_dim = cfg.rollout_steps, cfg.num_envs, self.env.obs_dim
        act_shape = () if space.discrete else (space.action_dim,)
        sds = jax.ShapeDtypeStruct
        traj = Transition(
            obs=sds((lanes, horizon, n, obs_dim), jnp.float32),
            action=sds((lanes, horizon, n) + act_shape, jnp.int32 if space.discrete else jnp.float32),
            reward=sds((lanes, horizon, n), jnp.float32),
            terminated=sds((lanes, horizon, n), jnp.bool_),
            truncated=sds((lanes, horizon, n), jnp.bool_),
            next_obs=sds((lanes, horizon, n, obs_dim), jnp.float32),
            time_index=sds((lanes, horizon, n), jnp.int32),
        )
        ep = EpisodeStats(sds((lanes,), jnp.float32), sds((lanes,), jnp.float32), sds((lanes,), jnp.int32))
        return traj, ep


def make_driver(config, mesh: LaneMesh | None = None, num_workers: int | None = None):
    """The driver for ``config.env``'s family."""
    spec = envs.get_spec(config.env)
    env = spec.make()
    if spec.host:
        return HostDriver(config, env, mesh, num_workers=num_workers)
    return JaxDriver(config, env, mesh)
