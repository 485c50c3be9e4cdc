"""Drivers: a learner and a collector composed over lanes (``sottac_jax.training.lanes``).

A driver runs every lane of one static configuration in one
``jit(vmap(...))`` program per phase (init, a chunk of iterations,
evaluation), its lane axis sharded over a one-dimensional device mesh
(``LaneMesh``). ``make_driver`` picks the driver for the env family:

- ``JaxDriver``: the scan collector, so a chunk of ``iterations_per_chunk``
  iterations (rollout, critic, actor) is one ``lax.scan``;
- ``HostDriver``: the host collector (gymnasium, native MuJoCo) and one
  jitted update per iteration.

Both are a ``Driver``: they take and return the same ``RunState`` and
metrics, and an iteration is the same ``rollout`` then ``update`` in both,
so the host loop in ``sottac_jax.runs.run`` and the phase timing in
``sottac_jax.analysis.phases`` do not know which one they drive.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple, Protocol, runtime_checkable

import flax.struct
import jax
import numpy as np

from sottac_jax import envs
from sottac_jax.config import TrainConfig
from sottac_jax.training import collectors, learner, processes
from sottac_jax.training.episodes import EpisodeStats, EvalMetrics, Transition, eval_result
from sottac_jax.training.lanes import LaneMesh, LaneProgram, Lanes, LoweredLanes, compile_all
from sottac_jax.training.learner import HParams, IterationMetrics, LearnerSpec, LearnerState, PolicyView


@flax.struct.dataclass
class RunState:
    """Everything one lane carries: its learner, its envs and its hyperparameters.

    Where the host steps the envs, ``env`` is their packed state as of the
    last chunk (``HostCollector.env_state``) when they can be saved (native
    MuJoCo), ``None`` when not (gymnasium)."""

    learner: LearnerState
    env: Any
    hparams: HParams


@runtime_checkable
class Driver(Protocol):
    """What the host loop, the evaluation of a saved run and the phase timing ask of a driver.

    Every state and output is over the lanes (leading axis ``L``, padded to
    ``mesh.width``). Before ``compile`` the programs trace on their first
    call; after it, ``init``, ``chunk`` and both evaluations (periodic and
    final episode counts) run the programs compiled for those lanes.
    """

    config: TrainConfig
    env: Any
    mesh: LaneMesh
    spec: LearnerSpec

    def compile(self, lanes: Lanes) -> float:
        """Compile the programs of a run of ``lanes``; the seconds it took."""

    def init(self, lanes: Lanes) -> RunState:
        """Fresh learners and freshly reset training envs for ``lanes``."""

    def state_shapes(self, lanes: Lanes) -> RunState:
        """The ``RunState`` of ``lanes`` as ``ShapeDtypeStruct`` s (what a checkpoint holds)."""

    def restore(self, lanes: Lanes, state: RunState) -> RunState:
        """A saved ``RunState`` (host arrays) back on the lanes' devices."""

    def rollout(self, state: RunState) -> tuple[RunState, Transition, EpisodeStats]:
        """One batch of every lane: ``(state with its keys and envs advanced, Transition [L, T, N, ...],
        EpisodeStats [L])``."""

    def update(self, state: RunState, traj: Transition, ep: EpisodeStats) -> tuple[RunState, IterationMetrics]:
        """Critic then actor of every lane on its batch (``learner.update``)."""

    def chunk(self, state: RunState) -> tuple[RunState, IterationMetrics]:
        """``iterations_per_chunk`` iterations of ``rollout`` then ``update``; metrics ``[L, K]``."""

    def env_metrics(self) -> dict[str, np.ndarray]:
        """``{name: [L, K]}``: the env's own numbers over the last chunk's iterations
        (``sottac_jax.envs.env_metric_names``; empty for an env that reports none)."""

    def evaluate(self, state: RunState, num_episodes: int) -> EvalMetrics:
        """Every lane's mean return over ``num_episodes`` fresh episodes, sampled and greedy."""

    def episode_returns(self, state: RunState, num_episodes: int) -> jax.Array | np.ndarray:
        """``[L, 2E]``: each lane's fresh episodes' returns, sampled then greedy (what ``evaluate`` averages)."""

    def close(self) -> None:
        """Stop whatever the driver started (env workers)."""


def _hparam_shapes(lanes: Lanes) -> HParams:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), lanes.hparams)


def _eval_counts(config) -> list[int]:
    """The episode counts a run evaluates with: periodic and final."""
    return sorted({config.eval_episodes, config.final_eval_episodes})


class JaxPrograms(NamedTuple):
    """A ``JaxDriver``'s programs of a run: traced on their first call, or compiled for one set of lanes."""

    init: LaneProgram  # (hparams, keys) -> RunState; no physics (``collectors.scan_start``)
    chunk: LaneProgram  # RunState -> (RunState, metrics [L, K])
    returns: dict[int, LaneProgram]  # (RunState, rounds) -> returns [L, R, 2, E], by R


class JaxDriver:
    """Environments stepped inside the jitted scan (gymnax, brax/MJX).

    A run compiles three programs and the physics twice: init has none (the
    first rollout step resets the envs), the chunk one reset and one step
    (``collectors.scan_rollout``), and one evaluation program serves every
    episode count (``collectors.scan_round_returns``: rounds of
    ``eval_episodes`` episodes, the number of rounds an argument).
    """

    def __init__(self, config: TrainConfig, env, mesh: LaneMesh | None = None):
        self.config = config
        self.env = env
        self.mesh = mesh or LaneMesh.for_config(config)
        self.spec = LearnerSpec.from_config(config, env)
        spec, k = self.spec, config.iterations_per_chunk

        def init_lane(args):
            hp, key = args
            return RunState(
                learner=learner.init(spec, hp, key),
                env=collectors.scan_start(spec, env),
                hparams=hp,
            )

        def rollout_lane(state: RunState):
            key, k_roll = jax.random.split(state.learner.key)
            carry, traj, ep = collectors.scan_rollout(spec, state.hparams, env, state.learner, state.env, k_roll)
            return state.replace(learner=state.learner.replace(key=key), env=carry), traj, ep

        def update_lane(state: RunState, traj: Transition, ep: EpisodeStats):
            new, metrics = learner.update(spec, state.hparams, state.learner, traj, ep)
            return state.replace(learner=new), metrics

        def chunk(state: RunState):
            return jax.lax.scan(lambda s, _: update_lane(*rollout_lane(s)), state, None, length=k)

        # Lanes initialise one after another (lax.map, not vmap): on jaxlib 0.10 the
        # orthogonal initialisers' batched QRs run side by side and can deadlock
        # XLA:CPU's intra-op thread pool (every worker waits in ParallelBatchMap).
        self._jitted = JaxPrograms(
            init=self.mesh.jit(lambda hp, keys: jax.lax.map(init_lane, (hp, keys)), (True, True)),
            chunk=self.mesh.jit(jax.vmap(chunk), (True,), donate_argnums=0),
            returns={},
        )
        self._compiled: JaxPrograms | None = None
        self._rollout = self.mesh.jit(jax.vmap(rollout_lane), (True,))
        self._update = self.mesh.jit(jax.vmap(update_lane), (True, True, True))

    def _jitted_returns(self, max_rounds: int) -> LaneProgram:
        if max_rounds not in self._jitted.returns:
            spec, env, per_round = self.spec, self.env, self.config.eval_episodes

            def lane(s: RunState, rounds):
                return collectors.scan_round_returns(spec, s.hparams, env, s.learner, per_round, max_rounds, rounds)

            if self.mesh.devices[0].platform == "cpu":
                # Lane after lane (lax.map): under vmap, XLA:CPU gave a lane's evaluation differently at
                # some lane counts (CartPole: 4 lanes against 2, 3, 6 and 8, one greedy episode a step
                # longer), so a sweep's lane was not its run alone. Measured on CartPole's defaults
                # (6 lanes): 16.8 against 7.6 ms per periodic evaluation.
                def fn(states: RunState, rounds):
                    return jax.lax.map(lambda s: lane(s, rounds), states)
            else:  # an accelerator runs the lanes side by side
                fn = jax.vmap(lane, in_axes=(0, None))
            self._jitted.returns[max_rounds] = self.mesh.jit(fn, (True, False))
        return self._jitted.returns[max_rounds]

    def _programs(self) -> JaxPrograms:
        return self._jitted if self._compiled is None else self._compiled

    def lower(self, lanes: Lanes) -> dict[str, LoweredLanes]:
        """``{"init", "chunk", "evaluate": LoweredLanes}``: the programs a run compiles for ``lanes``,
        one evaluation for every episode count it evaluates (periodic and final)."""
        shapes = self.state_shapes(lanes)
        rounds = jax.ShapeDtypeStruct((), np.int32)
        return {"init": self._jitted.init.lower(lanes.hparams, lanes.keys),
                "chunk": self._jitted.chunk.lower(shapes),
                "evaluate": self._jitted_returns(collectors.eval_rounds(self.config)).lower(shapes, rounds)}

    def compile(self, lanes: Lanes) -> float:
        """Compile init, the chunk and the evaluation for ``lanes`` (side by side); the seconds it took."""
        start = time.perf_counter()
        programs = compile_all(self.lower(lanes))
        max_rounds = collectors.eval_rounds(self.config)
        self._compiled = JaxPrograms(init=programs["init"], chunk=programs["chunk"],
                                     returns={max_rounds: programs["evaluate"]})
        return time.perf_counter() - start

    def init(self, lanes: Lanes) -> RunState:
        return self._programs().init(lanes.hparams, lanes.keys)

    def state_shapes(self, lanes: Lanes) -> RunState:
        """The ``RunState`` of ``lanes`` as ``ShapeDtypeStruct`` s (what a checkpoint holds)."""
        return self._jitted.init.eval_shape(lanes.hparams, lanes.keys)

    def restore(self, lanes: Lanes, state: RunState) -> RunState:
        """A saved ``RunState`` (host arrays) back on the lanes' devices, to continue exactly."""
        return self.mesh.put(state)

    def rollout(self, state: RunState) -> tuple[RunState, Transition, EpisodeStats]:
        """One batch of every lane, as an iteration of ``chunk`` collects it (not donated)."""
        return self._rollout(state)

    def update(self, state: RunState, traj: Transition, ep: EpisodeStats) -> tuple[RunState, IterationMetrics]:
        """Critic then actor of every lane on its batch, as an iteration of ``chunk`` (not donated)."""
        return self._update(state, traj, ep)

    def chunk(self, state: RunState) -> tuple[RunState, IterationMetrics]:
        """``iterations_per_chunk`` iterations in one ``lax.scan``; ``state`` is donated."""
        return self._programs().chunk(state)

    def env_metrics(self) -> dict[str, np.ndarray]:
        """None: the envs stepped in the scan report nothing but their rewards."""
        return {}

    def evaluate(self, state: RunState, num_episodes: int) -> EvalMetrics:
        """Every lane's mean return over ``num_episodes`` fresh episodes, sampled and greedy (numpy)."""
        return eval_result(self.episode_returns(state, num_episodes), num_episodes, np)

    def episode_returns(self, state: RunState, num_episodes: int) -> np.ndarray:
        """``[L, 2E]``: each lane's fresh episodes' returns, sampled then greedy (what ``evaluate`` averages),
        from rounds of ``eval_episodes`` episodes (``collectors.scan_round_returns``): the run's compiled
        evaluation wherever it holds that many rounds, a program with more rounds otherwise."""
        rounds = collectors.eval_rounds(self.config, num_episodes)
        compiled = self._compiled.returns if self._compiled is not None else {}
        fitting = [r for r in compiled if r >= rounds]
        program = compiled[min(fitting)] if fitting else self._jitted_returns(
            max(rounds, collectors.eval_rounds(self.config)))
        returns = processes.to_host(program(state, np.asarray(rounds, np.int32)))
        return collectors.round_returns(returns, num_episodes, np)

    def close(self):
        pass


class HostPrograms(NamedTuple):
    """A ``HostDriver``'s programs: traced on their first call, or compiled for one set of lanes."""

    init: LaneProgram  # (hparams, keys) -> LearnerState
    begin: LaneProgram  # LearnerState -> (LearnerState with its key advanced, step keys [L, T, 2])
    update: LaneProgram  # (hparams, LearnerState, Transition, EpisodeStats) -> (LearnerState, metrics)


class HostDriver:
    """Host-stepped environments (gymnasium, native MuJoCo): the host collector, one jitted update.

    Per iteration, for all lanes at once: the host steps every lane's envs
    for ``rollout_steps`` steps (one call of a jitted, lane-vmapped ``act``
    per step), then one jitted ``vmap(learner.update)`` runs critic then
    actor on the batch. What a batch holds is what the scan collector gives.
    Under several processes each steps the envs of its own devices' lanes
    (``LaneMesh.local_lanes``), and the evaluations are all-gathered.
    """

    def __init__(self, config: TrainConfig, env, mesh: LaneMesh | None = None, num_workers: int | None = None):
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

        self._jitted = HostPrograms(
            init=self.mesh.jit(lambda hp, keys: jax.lax.map(init_lane, (hp, keys)), (True, True)),
            begin=self.mesh.jit(jax.vmap(begin_rollout), (True,)),
            update=self.mesh.jit(jax.vmap(functools.partial(learner.update, spec)), (True, True, True, True),
                                 donate_argnums=1),
        )
        self._compiled: HostPrograms | None = None
        self._env_metrics: dict[str, np.ndarray] = {}

    def _programs(self) -> HostPrograms:
        return self._jitted if self._compiled is None else self._compiled

    def compile(self, lanes: Lanes) -> float:
        """Start the env workers; compile init, act, update and evaluation's act for ``lanes``
        (side by side, ``compile_all``); the seconds it took."""
        start = time.perf_counter()
        jitted = self._jitted
        shapes = jitted.init.eval_shape(lanes.hparams, lanes.keys)
        hp = _hparam_shapes(lanes)
        self._identity = collectors.lane_identity(*self._local(lanes))
        self.collector.set_lanes(self._identity)
        traj, ep = self.collector.batch_shapes(lanes.keys.shape[0])
        step_keys = jitted.begin.eval_shape(shapes)[1]
        view = PolicyView(shapes.policy_params, shapes.obs_stats)
        lowered = {("collector", name): low for name, low in
                   self.collector.lower(hp, view, step_keys, _eval_counts(self.config)).items()}
        lowered.update(init=jitted.init.lower(lanes.hparams, lanes.keys), begin=jitted.begin.lower(shapes),
                       update=jitted.update.lower(hp, shapes, traj, ep))
        programs = compile_all(lowered)
        self.collector.set_compiled({k[1]: programs.pop(k) for k in list(programs) if k[0] == "collector"})
        self._compiled = HostPrograms(**programs)
        return time.perf_counter() - start

    def _env_state(self):
        """Every lane's envs as ``RunState.env`` (all processes' lanes), or ``None`` where they cannot be saved."""
        return processes.gather_lanes(self.collector.env_state()) if self.collector.saves_state else None

    def init(self, lanes: Lanes) -> RunState:
        """Fresh learners for the lanes and freshly seeded, reset training envs."""
        state = self._programs().init(lanes.hparams, lanes.keys)
        mine = self._local(lanes)
        self._identity = collectors.lane_identity(*mine)
        # The envs are seeded from the lane's own key (its numpy SeedSequence), not a split of it.
        self.collector.reset(self._identity, mine.keys)
        return RunState(learner=state, env=self._env_state(), hparams=self.mesh.put(lanes.hparams))

    def state_shapes(self, lanes: Lanes) -> RunState:
        """The ``RunState`` of ``lanes`` as ``ShapeDtypeStruct`` s: the learners, the envs
        where they can be saved, the hyperparameters."""
        learner_shapes = self._jitted.init.eval_shape(lanes.hparams, lanes.keys)
        env = self.collector.env_state_shape(lanes.keys.shape[0]) if self.collector.saves_state else None
        return RunState(learner=learner_shapes, env=env, hparams=_hparam_shapes(lanes))

    def restore(self, lanes: Lanes, state: RunState) -> RunState:
        """A saved ``RunState`` back: the learners on the devices, the envs where they were saved.

        Envs that cannot be saved (gymnasium's) are reset instead, seeded from
        the lane key and the iteration reached (``env_seeds(key, n,
        TRAIN_STREAM, iteration)``): the learners continue exactly, the
        episodes in progress are lost. Saved envs (native MuJoCo) continue
        exactly, so the run is bit for bit the uninterrupted one.
        """
        ls = self.mesh.put(state.learner)
        mine = self._local(lanes)
        self._identity = collectors.lane_identity(*mine)
        if self.collector.saves_state:
            self.collector.set_env_state(self._identity, np.asarray(state.env)[self.mesh.local_lanes(
                lanes.keys.shape[0])])
        else:
            iteration = int(np.asarray(state.learner.iteration).reshape(-1)[0])
            self.collector.reset(self._identity, mine.keys, iteration=iteration)
        return RunState(learner=ls, env=state.env, hparams=self.mesh.put(lanes.hparams))

    def rollout(self, state: RunState) -> tuple[RunState, Transition, EpisodeStats]:
        """One batch of every lane: ``(state with its keys advanced, Transition [L, T, N, ...], EpisodeStats [L])``."""
        ls, step_keys = self._programs().begin(state.learner)
        traj, ep = self.collector.rollout(state.hparams, PolicyView(ls.policy_params, ls.obs_stats), step_keys)
        return state.replace(learner=ls), traj, ep

    def update(self, state: RunState, traj: Transition, ep: EpisodeStats) -> tuple[RunState, IterationMetrics]:
        """Critic then actor of every lane on its batch; ``state.learner`` is donated."""
        t0 = time.perf_counter()
        ls, metrics = self._programs().update(state.hparams, state.learner, *self.mesh.from_local((traj, ep)))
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
        self._env_metrics = processes.gather_lanes(self.collector.take_env_metrics())
        return state.replace(env=self._env_state()), IterationMetrics(*stacked)

    def env_metrics(self) -> dict[str, np.ndarray]:
        """``{name: [L, K]}`` of the last chunk: the env's own numbers (Gymnasium's ``info`` means and
        MuJoCo's resets of diverged simulations, for the native MuJoCo tasks)."""
        return self._env_metrics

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


def make_driver(config: TrainConfig, mesh: LaneMesh | None = None, num_workers: int | None = None) -> Driver:
    """The driver for ``config.env``'s family."""
    spec = envs.get_spec(config.env, config.physics, config.env_options)
    env = spec.make()
    if spec.host:
        return HostDriver(config, env, mesh, num_workers=num_workers)
    return JaxDriver(config, env, mesh)
