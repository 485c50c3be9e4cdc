"""Gymnasium's MuJoCo v5 tasks: raw batched stepping, this project's native port against the other executors.

    python -m experiments.bench_envs                             # five tasks at 16, 64 and 256 envs
    python -m experiments.bench_envs --envs Hopper-v5 --num-envs 64 --repeats 7
    python -m experiments.bench_envs --envs Hopper-v5 Ant-v5 --mjx  # with MJX on the CPU (slow compile)

For each task and env count: env-steps/s of uniformly random actions in the
action box (the same pre-drawn array for every repeat), every env's episode
ending by termination or the time limit and starting again (auto-reset), for

- ``native MujocoEnvs``: ``MujocoEnv.make(id).envs(B, --threads)``, float64,
  reset in the same step (``sottac_jax.envs.mujoco.env``);
- ``native MujocoEnvs x1``: the same on one thread (the core SyncVectorEnv
  has; ``--no-native1`` leaves it out);
- ``native MujocoVectorEnv``: ``vector_env(B, --threads)``, the trainer's
  interface (float32, actions clipped);
- ``gymnasium SyncVectorEnv``: ``gymnasium.make_vec(id, B, "sync")``, one
  Python loop over ``B`` envs on one core, reset in the same step
  (``AutoresetMode.SAME_STEP``, the native's semantics);
- ``gymnasium AsyncVectorEnv``: ``make_vec(..., "async")``, a process per env
  as Gymnasium runs it, same-step reset (only at ``--async-envs``, 16);
- ``envpool``: ``envpool.make_gym(id, num_envs=B, num_threads=--threads)``
  (the v5 id where EnvPool has it), where it is importable (or in
  ``--envpool-python``'s environment). EnvPool resets in the *next* step:
  an env whose episode ended spends one counted step on its reset alone,
  so its env-steps/s counts those cheap steps as well (the share is printed);
- ``physics floor, native's states``: ``mujoco.batch.Batch`` (persistent,
  ``--threads``) of the same model, ``step(nstep=frame_skip)`` from the very
  states the native path started each of its steps from (recorded, resets
  included) with its actions: the same physics without the task, the resets,
  ``mj_rnePostConstraint`` or the field copies (``native / physics floor``
  is against this one);
- ``physics floor, free-running``: the same batch from the reset
  distribution, random ctrl, never reset: the bodies fall and lie there, so
  its contacts are not the task's (with ``--free-floor``);
- ``mjx`` (``--mjx``): ``jit(vmap)`` of ``frame_skip`` ``mjx.step`` s with
  random ctrl on JAX's CPU, physics only like the floor, its compile apart
  (MJX cannot load Humanoid's PGS solver: a note instead).

Every executor lives in its own worker process (this module run with
``--worker``), built and warmed up before timing, so that its peak RSS is
its own (the process's and its children's ``VmHWM`` summed, shared pages
counted in each); the repeats interleave the executors, one after another,
so that load from other processes hits all alike, and the median of
``--repeats`` is reported, beside env-steps per CPU-second (the user and
system time of the executor's processes over the same repeats: the figure
that load from other processes on a shared machine changes least; on a quiet
machine ``threads x`` it bounds the wall-clock rate). The workers import a
copy of the checkout's sources taken at the start (``sources`` in the record:
its hash), so that edits made meanwhile reach no executor. ``--steps`` is env
steps per timed repeat (rounded up to whole vector steps). Setup seconds (imports, then construction and the
first reset; an untimed warm-up of 20 vector steps after) are recorded
apart from the steady state.

Then (unless ``--no-profile``) where ``MujocoEnvs.step``'s time goes, at
``--profile-envs`` envs on one thread by its CPU time (load from other
processes changes it little) and on ``--threads`` by wall time (what the
batch calls' hand-offs to the thread pool cost): MuJoCo's batch calls (``mjb_step``: the
``frame_skip`` ``mj_step`` s; ``mjb_apply``: ``mj_rnePostConstraint``;
``mjb_forward``: the call that copies the fields out again after it), the
field copies, the task's numpy math and the resets, each its own time
(exclusive of what it calls), timed around each call.

The figures go to ``--out`` (JSON, with the machine: ``sottac_jax.runs.provenance``).
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import math
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time

from experiments import bench_pages

DEFAULT_TASKS = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5")
ROOT = pathlib.Path(__file__).resolve().parents[1]
WARMUP_CALLS = 20  # untimed vector steps after the first reset (every executor)
# Executors in table order: (key, label)
EXECUTORS = (
    ("native", "native MujocoEnvs"),
    ("native1", "native MujocoEnvs x1"),
    ("vector", "native MujocoVectorEnv"),
    ("sync", "gymnasium SyncVectorEnv"),
    ("async", "gymnasium AsyncVectorEnv"),
    ("envpool", "envpool"),
    ("floor", "physics floor, native's states"),
    ("floor_free", "physics floor, free-running"),
    ("mjx", "mjx (jit vmap, cpu)"),
)


# -- memory --------------------------------------------------------------------------------------------


def _status_kib(pid: int, key: str) -> int:
    try:
        for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = list(pathlib.Path(f"/proc/{p}/task").iterdir())
        except OSError:
            continue
        for t in tasks:
            try:
                kids = [int(c) for c in (t / "children").read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def tree_rss_mib(key: str = "VmHWM") -> tuple[float, int]:
    """``key`` (peak: ``VmHWM``; now: ``VmRSS``) of this process and its descendants summed (MiB),
    and how many processes that is; without ``/proc`` this process's ``ru_maxrss``."""
    pid = os.getpid()
    own = _status_kib(pid, key)
    if not own:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1
    kids = _descendants(pid)
    return (own + sum(_status_kib(k, key) for k in kids)) / 1024, 1 + len(kids)


def tree_cpu_s() -> float:
    """CPU seconds (user + system, every thread) of this process and its descendants alive now;
    without ``/proc`` this process's ``time.process_time``."""
    pids = [os.getpid()] + _descendants(os.getpid())
    total, tick = 0.0, os.sysconf("SC_CLK_TCK")
    for pid in pids:
        try:
            fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            if pid == pids[0]:
                return time.process_time()
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime (fields 14 and 15 of stat)
    return total


# -- the executors (in the worker process) ---------------------------------------------------------


def _actions(low, high, calls: int, num_envs: int, dtype, seed: int):
    import numpy as np

    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    rng = np.random.default_rng(seed)
    return rng.uniform(low, high, (calls, num_envs, low.shape[0])).astype(dtype)


class Executor:
    """One way of stepping ``num_envs`` envs of a task: ``build`` (untimed), then ``run(calls)`` timed."""

    next_step_reset = False  # True: an env whose episode ended spends its next step on the reset alone

    def __init__(self, spec: dict):
        self.spec = spec
        self.env_id, self.num_envs, self.threads = spec["env_id"], spec["num_envs"], spec["threads"]
        self.info: dict = {}

    def imports(self) -> None:
        """Import what the executor needs (before the base RSS is read)."""
        import sottac_jax.envs.mujoco.env  # noqa: F401

    def build(self, calls: int) -> None: ...

    def run(self) -> dict:
        """Step through the pre-drawn actions once; ``seconds``, ``steps`` and ``ended`` (episodes ended)."""
        raise NotImplementedError

    def close(self) -> None: ...


class NativeEnvs(Executor):
    def build(self, calls):
        import numpy as np

        from sottac_jax.envs.mujoco.env import MujocoEnv

        env = MujocoEnv.make(self.env_id)
        self.envs = env.envs(self.num_envs, self.threads)
        self.envs.reset(range(self.num_envs))
        space = env.action_space
        self.actions = _actions(space.low, space.high, calls, self.num_envs, np.float64, seed=1)
        self.info = {"frame_skip": env.task.frame_skip, "obs_dim": env.obs_dim}

    def run(self):
        step, ended = self.envs.step, 0
        start = time.perf_counter()
        for a in self.actions:
            out = step(a)
            ended += int((out[2] | out[3]).sum())
        return {"seconds": time.perf_counter() - start, "steps": self.actions.size // self.actions.shape[-1],
                "ended": ended}

    def close(self):
        self.envs.close()


class NativeEnvs1(NativeEnvs):
    """``MujocoEnvs`` on one thread (the caller's): the native path on the core SyncVectorEnv has."""

    def __init__(self, spec):
        super().__init__(dict(spec, threads=1))


class NativeVector(Executor):
    def build(self, calls):
        import numpy as np

        from sottac_jax.envs.mujoco.env import MujocoEnv

        env = MujocoEnv.make(self.env_id)
        self.vec = env.vector_env(self.num_envs, self.threads)
        self.vec.reset(list(range(self.num_envs)))
        space = env.action_space
        self.actions = _actions(space.low, space.high, calls, self.num_envs, np.float32, seed=1)

    def run(self):
        step, ended = self.vec.step, 0
        start = time.perf_counter()
        for a in self.actions:
            r = step(a)
            ended += int((r.terminated | r.truncated).sum())
        return {"seconds": time.perf_counter() - start, "steps": self.actions.size // self.actions.shape[-1],
                "ended": ended}

    def close(self):
        self.vec.close()


class GymnasiumVector(Executor):
    mode = "sync"

    def imports(self):
        import gymnasium.envs.mujoco.hopper_v5  # noqa: F401

    def build(self, calls):
        import gymnasium
        from gymnasium.vector import AutoresetMode

        self.vec = gymnasium.make_vec(self.env_id, num_envs=self.num_envs, vectorization_mode=self.mode,
                                      vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
        self.vec.reset(seed=list(range(self.num_envs)))
        space = self.vec.single_action_space
        self.actions = _actions(space.low, space.high, calls, self.num_envs, space.dtype, seed=1)
        self.info = {"gymnasium": gymnasium.__version__, "autoreset": "same step"}

    def run(self):
        step, ended = self.vec.step, 0
        start = time.perf_counter()
        for a in self.actions:
            _, _, terminated, truncated, _ = step(a)
            ended += int((terminated | truncated).sum())
        return {"seconds": time.perf_counter() - start, "steps": self.actions.size // self.actions.shape[-1],
                "ended": ended}

    def close(self):
        self.vec.close()


class GymnasiumAsync(GymnasiumVector):
    mode = "async"


def envpool_versions() -> dict:
    """EnvPool's version and the MuJoCo its MuJoCo envs are linked with (``mj_versionString`` of its library)."""
    import ctypes

    import envpool

    out = {"envpool": getattr(envpool, "__version__", None), "envpool_mujoco": None}
    try:
        import envpool.mujoco

        lib = ctypes.CDLL(str(pathlib.Path(envpool.mujoco.__file__).parent / "mujoco_gym_envpool.so"))
        lib.mj_versionString.restype = ctypes.c_char_p
        out["envpool_mujoco"] = lib.mj_versionString().decode()
    except (OSError, AttributeError, ImportError):
        pass
    return out


class EnvPool(Executor):
    next_step_reset = True

    def imports(self):
        import envpool  # noqa: F401

    def build(self, calls):
        import envpool

        family = self.env_id.rsplit("-v", 1)[0]
        ids = set(envpool.list_all_envs())
        envpool_id = next((f"{family}-v{v}" for v in (5, 4) if f"{family}-v{v}" in ids), None)
        if envpool_id is None:
            raise RuntimeError(f"envpool has no {family}-v5 nor -v4")
        self.vec = envpool.make_gym(envpool_id, num_envs=self.num_envs, num_threads=self.threads, seed=0)
        self.vec.reset()
        space = self.vec.action_space
        self.actions = _actions(space.low, space.high, calls, self.num_envs, space.dtype, seed=1)
        self.info = {"envpool_id": envpool_id, "autoreset": "next step", **envpool_versions()}

    def run(self):
        step, ended = self.vec.step, 0
        start = time.perf_counter()
        for a in self.actions:
            _, _, terminated, truncated, _ = step(a)
            ended += int((terminated | truncated).sum())
        return {"seconds": time.perf_counter() - start, "steps": self.actions.size // self.actions.shape[-1],
                "ended": ended}

    def close(self):
        self.vec.close()


def _task_model(env_id: str):
    from sottac_jax.envs.mujoco import TASKS
    from sottac_jax.envs.mujoco.task import load_model, make_task

    task = make_task(TASKS[env_id])
    return task, load_model(task.xml_file)


def _start_states(model, num_envs: int, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    qpos = model.qpos0 + rng.uniform(-0.005, 0.005, (num_envs, model.nq))
    qvel = rng.uniform(-0.005, 0.005, (num_envs, model.nv))
    return qpos, qvel


class PhysicsFloor(Executor):
    """``mujoco.batch.Batch`` stepping the native's own trajectory: before each call the state rows
    (time, qpos, qvel, warm start) are set to what ``MujocoEnvs.step`` started that step from (recorded
    in ``build``, resets included) and ctrl to its action, then ``frame_skip`` substeps: the same
    physics, without the task, the resets, ``mj_rnePostConstraint`` or the copies."""

    COMPONENTS = ("time", "qpos", "qvel", "qacc_warmstart")

    def build(self, calls):
        import mujoco
        import mujoco.batch
        import numpy as np

        from sottac_jax.envs.mujoco.env import MujocoEnv

        env = MujocoEnv.make(self.env_id)
        envs = env.envs(self.num_envs, self.threads)
        envs.reset(range(self.num_envs))
        space = env.action_space
        actions = _actions(space.low, space.high, WARMUP_CALLS + calls, self.num_envs, np.float64, seed=1)
        for a in actions[:WARMUP_CALLS]:  # the native worker's warm-up, then its timed steps, recorded
            envs.step(a)
        self.batch = mujoco.batch.Batch(envs.model, self.num_envs, nthread=self.threads, persistent=True)
        self.views = {c: self.batch.bind(c) for c in self.COMPONENTS + ("ctrl",)}
        self.rows = {c: np.empty((calls,) + self.views[c].shape) for c in self.COMPONENTS}
        for t, a in enumerate(actions[WARMUP_CALLS:]):
            for c in self.COMPONENTS:
                self.rows[c][t] = envs.physics.component(c).reshape(self.views[c].shape)
            envs.step(a)
        envs.close()
        self.frame_skip = env.task.frame_skip
        self.rows["ctrl"] = actions[WARMUP_CALLS:]
        self.actions = np.arange(calls)  # what the warm-up slices: call indices
        self.info = {"mujoco": mujoco.__version__, "frame_skip": self.frame_skip}

    def run(self):
        views, rows, step, nstep = self.views, self.rows, self.batch.step, self.frame_skip
        names = tuple(views)
        start = time.perf_counter()
        for t in self.actions:
            for c in names:
                views[c][...] = rows[c][t]
            step(nstep=nstep)
        return {"seconds": time.perf_counter() - start, "steps": len(self.actions) * self.num_envs, "ended": 0}


class FreeFloor(Executor):
    """``mujoco.batch.Batch`` from ``qpos0 + U(±0.005)``, random ctrl, ``frame_skip`` substeps a call, never reset
    (the bodies fall and lie there: contacts the task's episodes have less of)."""

    def build(self, calls):
        import mujoco
        import mujoco.batch

        task, model = _task_model(self.env_id)
        self.frame_skip = task.frame_skip
        self.batch = mujoco.batch.Batch(model, self.num_envs, nthread=self.threads, persistent=True)
        qpos, qvel = _start_states(model, self.num_envs)
        self.batch.reset()
        self.batch.bind("qpos")[:] = qpos
        self.batch.bind("qvel")[:] = qvel
        self.batch.forward()
        self.ctrl = self.batch.bind("ctrl")
        self.actions = _actions(model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1], calls,
                                self.num_envs, "float64", seed=1)
        self.info = {"mujoco": mujoco.__version__, "frame_skip": task.frame_skip}

    def run(self):
        ctrl, step, nstep = self.ctrl, self.batch.step, self.frame_skip
        start = time.perf_counter()
        for a in self.actions:
            ctrl[:] = a
            step(nstep=nstep)
        return {"seconds": time.perf_counter() - start, "steps": self.actions.size // self.actions.shape[-1],
                "ended": 0}


class Mjx(Executor):
    def imports(self):
        import jax  # noqa: F401
        from mujoco import mjx  # noqa: F401

        import sottac_jax.envs.mujoco.task  # noqa: F401

    def build(self, calls):
        import jax
        import jax.numpy as jnp
        from mujoco import mjx

        task, model = _task_model(self.env_id)
        m = mjx.put_model(model)  # raises where MJX cannot simulate the model (Humanoid's PGS solver)
        frame_skip = task.frame_skip

        def env_step(d, u):
            d = d.replace(ctrl=u)
            return jax.lax.fori_loop(0, frame_skip, lambda _, d: mjx.step(m, d), d)

        def init(qpos, qvel):
            d = mjx.make_data(m)
            return mjx.forward(m, d.replace(qpos=qpos, qvel=qvel))

        self.step = jax.jit(jax.vmap(env_step))
        init = jax.jit(jax.vmap(init))
        qpos, qvel = _start_states(model, self.num_envs)
        actions = _actions(model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1], calls, self.num_envs,
                           "float32", seed=1)
        self.actions = [jnp.asarray(a) for a in actions]
        t0 = time.perf_counter()
        self.state = jax.block_until_ready(init(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)))
        t1 = time.perf_counter()
        self.state = jax.block_until_ready(self.step(self.state, self.actions[0]))
        t2 = time.perf_counter()
        self.info = {"compile_init_s": t1 - t0, "compile_step_s": t2 - t1, "jax": jax.__version__,
                     "device": str(jax.devices()[0])}

    def run(self):
        import jax

        state, step = self.state, self.step
        start = time.perf_counter()
        for a in self.actions:
            state = jax.block_until_ready(step(state, a))
        seconds = time.perf_counter() - start
        self.state = state
        return {"seconds": seconds, "steps": len(self.actions) * self.num_envs, "ended": 0}


KINDS = {"native": NativeEnvs, "native1": NativeEnvs1, "vector": NativeVector, "sync": GymnasiumVector,
         "async": GymnasiumAsync, "envpool": EnvPool, "floor": PhysicsFloor, "floor_free": FreeFloor, "mjx": Mjx}


# -- the profile of MujocoEnvs.step (in a worker) --------------------------------------------------


class Timers:
    """Exclusive seconds of ``clock`` per call path: a timed call's time is taken off the call that encloses it."""

    def __init__(self, clock=time.perf_counter):
        self.clock = clock
        self.stack: list[str] = []
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            path = "/".join(self.stack + [name])
            self.stack.append(name)
            start = self.clock()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = self.clock() - start
                self.stack.pop()
                self.seconds[path] = self.seconds.get(path, 0.0) + elapsed
                self.calls[path] = self.calls.get(path, 0) + 1
                if self.stack:
                    parent = "/".join(self.stack)
                    self.seconds[parent] = self.seconds.get(parent, 0.0) - elapsed

        return timed


class _Proxy:
    """Delegates to ``target``, with the methods named in ``timed`` wrapped by ``timers``."""

    def __init__(self, target, timers: Timers, timed: dict[str, str]):
        object.__setattr__(self, "_target", target)
        object.__setattr__(self, "_timed", {attr: timers.wrap(label, getattr(target, attr))
                                            for attr, label in timed.items()})

    def __getattr__(self, name):
        timed = object.__getattribute__(self, "_timed")
        return timed[name] if name in timed else getattr(object.__getattribute__(self, "_target"), name)


class Profile(NativeEnvs):
    """``MujocoEnvs.step`` with its parts timed (instance attributes shadow the methods; nothing is edited):
    on one thread by the thread's CPU time (all the work runs on it, so load from other processes changes
    little), on more by wall time."""

    def build(self, calls):
        super().build(calls)
        self.clock = time.thread_time if self.threads == 1 else time.perf_counter
        envs, t = self.envs, Timers(self.clock)
        self.timers = t
        physics = envs.physics
        physics._lib = _Proxy(physics._lib, t, {"mjb_step": "mjb_step (frame_skip x mj_step)",
                                                "mjb_apply": "mjb_apply (mj_rnePostConstraint)",
                                                "mjb_forward": "mjb_forward", "mjb_reset": "mjb_reset"})
        physics.step = t.wrap("MjBatch.step", physics.step)
        physics.reset = t.wrap("MjBatch.reset", physics.reset)
        envs._read = t.wrap("_read (copy fields out)", envs._read)
        envs._reset = t.wrap("_reset", envs._reset)
        envs.task = _Proxy(envs.task, t, {"observation": "task.observation", "reward": "task.reward",
                                          "terminated": "task.terminated", "reset_state": "task.reset_state"})
        self._step = t.wrap("MujocoEnvs.step", envs.step)

    def run(self):
        t = self.timers
        t.seconds.clear()
        t.calls.clear()
        step, ended, clock = self._step, 0, self.clock
        start = clock()
        for a in self.actions:
            out = step(a)
            ended += int((out[2] | out[3]).sum())
        seconds = clock() - start
        return {"seconds": seconds, "steps": self.actions.size // self.actions.shape[-1], "ended": ended,
                "parts": dict(t.seconds), "calls": dict(t.calls)}


KINDS["profile"] = Profile


def worker(spec: dict) -> int:
    """The worker's loop: build, then answer ``run`` / ``quit`` lines on stdin with JSON lines."""
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything a library prints goes to stderr, not into the answers

    def answer(obj):
        out.write(json.dumps(obj) + "\n")
        out.flush()

    try:
        import numpy  # noqa: F401

        ex = KINDS[spec["kind"]](spec)
        t0 = time.perf_counter()
        ex.imports()
        base, _ = tree_rss_mib("VmRSS")
        t0i = time.perf_counter()
        ex.build(spec["calls"])
        t1 = time.perf_counter()
        ex.actions_all = ex.actions
        ex.actions = ex.actions[:WARMUP_CALLS]
        ex.run()
        ex.actions = ex.actions_all
        t2 = time.perf_counter()
    except Exception as e:  # reported, the parent goes on without this executor
        answer({"error": f"{type(e).__name__}: {e}"})
        return 1
    answer({"ok": True, "imports_s": t0i - t0, "build_s": t1 - t0i, "warmup_s": t2 - t1, "info": ex.info,
            "next_step_reset": ex.next_step_reset, "rss_base_mib": base})
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "run":
            cpu = tree_cpu_s()
            r = ex.run()
            answer(dict(r, cpu_seconds=tree_cpu_s() - cpu))
        elif cmd == "quit":
            peak, nproc = tree_rss_mib("VmHWM")
            answer({"rss_peak_mib": peak, "processes": nproc})
            break
    ex.close()
    return 0


# -- the parent -----------------------------------------------------------------------------------


def snapshot(into: pathlib.Path) -> str:
    """Copy this checkout's ``sottac_jax`` and ``experiments`` sources into ``into`` (the workers import them
    from there: edits made while the benchmark runs reach none of its executors); their ``sha256``."""
    import hashlib
    import shutil

    digest = hashlib.sha256()
    for package in ("sottac_jax", "experiments"):
        shutil.copytree(ROOT / package, into / package, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        for path in sorted((into / package).rglob("*")):
            if path.is_file():
                digest.update(str(path.relative_to(into)).encode() + b"\0" + path.read_bytes())
    return "sha256:" + digest.hexdigest()


class Worker:
    """A worker process running one executor (``python -m experiments.bench_envs --worker SPEC``), importing
    the sources of ``cwd`` (a ``snapshot``)."""

    cwd: pathlib.Path = ROOT

    def __init__(self, spec: dict, python: str):
        self.spec = spec
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen([python, "-m", "experiments.bench_envs", "--worker", json.dumps(spec)],
                                     cwd=self.cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log,
                                     text=True, bufsize=1)
        self.ready = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            self.log.seek(0)
            tail = self.log.read()[-2000:]
            return {"error": f"worker exited with {self.proc.returncode}: {tail.strip()}"}
        return json.loads(line)

    def ask(self, cmd: str) -> dict:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> dict:
        out = {}
        if self.proc.poll() is None:
            out = self.ask("quit")
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return out


def envpool_python(arg: str | None) -> tuple[str | None, str]:
    """The interpreter that runs EnvPool (this one where it imports it), and a note."""
    if arg:
        return arg, f"envpool from {arg}"
    if importlib.util.find_spec("envpool") is not None:
        return sys.executable, "envpool in this environment"
    fallback = pathlib.Path("/tmp/envpool-venv/bin/python")
    if fallback.exists():
        return str(fallback), f"envpool from {fallback}"
    return None, "envpool not importable: skipped (pip install envpool, or --envpool-python PY)"


def bench_point(env_id: str, num_envs: int, args, kinds: list[str], pythons: dict[str, str]) -> dict:
    """Every executor of ``kinds`` at ``num_envs`` envs of ``env_id``: built one after another, then the
    repeats interleaved."""
    calls = math.ceil(args.steps / num_envs)
    workers: dict[str, Worker] = {}
    result: dict = {"calls_per_repeat": calls, "env_steps_per_repeat": calls * num_envs,
                    "load_average": os.getloadavg(), "executors": {}}
    for kind in kinds:
        spec = {"kind": kind, "env_id": env_id, "num_envs": num_envs, "threads": args.threads, "calls": calls}
        w = Worker(spec, pythons.get(kind, sys.executable))
        if "error" in w.ready:
            result["executors"][kind] = {"error": w.ready["error"]}
            print(f"    {kind}: {w.ready['error'].splitlines()[-1][:300]}", flush=True)
            w.close()
            continue
        workers[kind] = w
    runs: dict[str, list[dict]] = {k: [] for k in workers}
    for _ in range(args.repeats):
        for kind, w in list(workers.items()):
            r = w.ask("run")
            if "error" in r:  # the worker died: its executor is left out of this point
                result["executors"][kind] = {"error": r["error"]}
                print(f"    {kind}: {r['error'].splitlines()[-1][:300]}", flush=True)
                del workers[kind]
                w.close()
                continue
            runs[kind].append(r)
    for kind, w in workers.items():
        end = w.close()
        rates = [r["steps"] / r["seconds"] for r in runs[kind]]
        steps = sum(r["steps"] for r in runs[kind])
        ended = sum(r["ended"] for r in runs[kind])
        ready = w.ready
        cpu_rates = [r["steps"] / r["cpu_seconds"] for r in runs[kind] if r["cpu_seconds"] > 0]
        entry = {"rates": rates, "median": statistics.median(rates),
                 "cpu_rates": cpu_rates, "median_per_cpu_s": statistics.median(cpu_rates) if cpu_rates else None,
                 "imports_s": ready["imports_s"],
                 "build_s": ready["build_s"], "warmup_s": ready["warmup_s"], "info": ready["info"],
                 "episodes_ended": ended, "steps_timed": steps, "rss_base_mib": ready["rss_base_mib"], **end}
        if w.ready["next_step_reset"]:
            # steps spent on resets alone: about one per episode ended (the last ones' come in the next repeat)
            entry["reset_only_share"] = ended / steps
            entry["median_physics_steps"] = entry["median"] * (1 - ended / steps)
        if kind == "profile":
            entry["parts"] = {p: statistics.median(r["parts"].get(p, 0.0) / r["seconds"] for r in runs[kind])
                              for p in runs[kind][0]["parts"]}
            entry["calls_per_step"] = {p: c / runs[kind][0]["steps"] * num_envs
                                       for p, c in runs[kind][0]["calls"].items()}
            entry["us_per_step"] = statistics.median(r["seconds"] / (r["steps"] / num_envs) * 1e6
                                                     for r in runs[kind])
        result["executors"][kind] = entry
    return result


def _fmt_rate(x: float | None) -> str:
    return "-" if x is None else f"{x:,.0f}"


RATIOS = (("native / envpool", "native", "envpool"), ("native / SyncVectorEnv", "native", "sync"),
          ("native x1 / SyncVectorEnv", "native1", "sync"), ("native / physics floor", "native", "floor"),
          ("MujocoVectorEnv / MujocoEnvs", "vector", "native"))


def print_task(env_id: str, record: dict, num_envs: list[int], threads: int) -> None:
    points = record["points"]

    def entry(n, kind) -> dict:
        return points.get(str(n), {}).get("executors", {}).get(kind, {})

    def label_of(kind, label):
        if kind in ("native", "vector", "envpool", "floor", "floor_free"):
            label += f" x{threads}"
        if kind == "envpool":
            info = next((entry(n, kind)["info"] for n in num_envs if "info" in entry(n, kind)), None)
            if info:
                label += f" {info['envpool_id']}"
        return label

    kinds = [(k, label_of(k, lab)) for k, lab in EXECUTORS if any(k in points[str(n)]["executors"] for n in num_envs)]
    cols = "".join(f"{f'{n} envs':>11}" for n in num_envs)
    for key, title in (("median", "env-steps/s"),
                       ("median_per_cpu_s", "env-steps per CPU-second (user + system of the executor's processes: "
                                            "what load from other processes changes least)")):
        print(f"\n{env_id} (frame skip {record.get('frame_skip')}): {title}, median of {record['repeats']} repeats "
              f"of ~{record['steps']:,} env steps", flush=True)
        extra = "   " + "".join(f"{f'RSS@{n}':>9}" for n in num_envs) if key == "median" else ""
        print(f"  {'executor':<42}{cols}{extra}")
        for kind, label in kinds:
            row = f"  {label:<42}" + "".join(f"{_fmt_rate(entry(n, kind).get(key)):>11}" for n in num_envs)
            if key == "median":
                rss = [entry(n, kind).get("rss_peak_mib") for n in num_envs]
                row += "   " + "".join(f"{'-' if r is None else f'{r:,.0f}':>9}" for r in rss)
            print(row)
        for name, a, b in RATIOS:
            vals = []
            for n in num_envs:
                x, y = entry(n, a).get(key), entry(n, b).get(key)
                vals.append(f"{x / y:.2f}x" if x and y else "-")
            if any(v != "-" for v in vals):
                print(f"  {name:<42}" + "".join(f"{v:>11}" for v in vals))
    print("  (RSS: peak MiB of the executor's processes, VmHWM summed; the native rows include the ~200 MiB "
          "of importing sottac_jax, i.e. JAX)")
    notes = []
    for n in num_envs:
        ex = points[str(n)]["executors"]
        if "envpool" in ex and "reset_only_share" in ex["envpool"]:
            e = ex["envpool"]
            notes.append(f"envpool@{n}: {e['reset_only_share']:.1%} of its steps are next-step resets "
                         f"({_fmt_rate(e['median_physics_steps'])} physics env-steps/s)")
        if "native" in ex and "episodes_ended" in ex["native"]:
            e = ex["native"]
            if n == num_envs[0]:
                notes.append(f"native@{n}: {e['episodes_ended'] / e['steps_timed'] * 1000:.1f} episodes end per "
                             f"1000 env steps")
        if "mjx" in ex and "info" in ex["mjx"]:
            i = ex["mjx"]["info"]
            notes.append(f"mjx@{n}: compile init {i['compile_init_s']:.1f} s, step {i['compile_step_s']:.1f} s")
        for kind, e in ex.items():
            if "error" in e:
                notes.append(f"{kind}@{n}: {e['error'].splitlines()[-1][:200]}")
    for what, key in (("imports s", "imports_s"), ("setup s (construction + first reset)", "build_s"),
                      ("RSS after imports MiB", "rss_base_mib")):
        cells = []
        for kind, _ in EXECUTORS:
            b = [points[str(n)]["executors"].get(kind, {}).get(key) for n in num_envs]
            if any(x is not None for x in b):
                fmt = "{:.0f}" if key == "rss_base_mib" else "{:.1f}"
                cells.append(f"{kind} " + "/".join("-" if x is None else fmt.format(x) for x in b))
        if cells:
            notes.append(f"{what} at " + "/".join(map(str, num_envs)) + " envs: " + ", ".join(cells))
    for note in notes:
        print(f"  note: {note}")


def page_markdown(record: dict, record_path: str) -> str:
    """The speed page's tables of a record: per task, env-steps/s of each executor at each env count
    (median of the repeats, wall clock), then the ratios the targets are stated in."""
    lines = [bench_pages.headline(record, record_path, f"{record['threads']} threads for the native path, EnvPool "
                                  f"and the floor; median of {record['repeats']} repeats of {record['steps']:,} env "
                                  "steps with uniformly random actions and auto-reset")]
    if record.get("note"):
        lines.append(f"Note: {record['note']}.")
    for env_id, task in record["tasks"].items():
        points, sizes = task["points"], [int(n) for n in task["points"]]
        present = [(k, label) for k, label in EXECUTORS if any(k in points[str(n)]["executors"] for n in sizes)]
        lines += ["", f"**{env_id}** (frame skip {task.get('frame_skip')}), env-steps/s:", "",
                  "| executor | " + " | ".join(f"{n} envs" for n in sizes) + " |",
                  "|---" * (len(sizes) + 1) + "|"]
        for kind, label in present:
            cells = [_fmt_rate(points[str(n)]["executors"].get(kind, {}).get("median")) for n in sizes]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        for name, a, b in RATIOS:
            cells = []
            for n in sizes:
                ex = points[str(n)]["executors"]
                x, y = ex.get(a, {}).get("median"), ex.get(b, {}).get("median")
                cells.append(f"{x / y:.2f}×" if x and y else "–")
            if any(c != "–" for c in cells):
                lines.append(f"| *{name}* | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def print_profile(env_id: str, entry: dict, num_envs: int, threads: int) -> None:
    if "parts" not in entry:
        print(f"\n{env_id} profile: {entry.get('error', 'no result')}")
        return
    clock = "the thread's CPU time" if threads == 1 else "wall time"
    rate = "per CPU-second" if threads == 1 else "/s"
    print(f"\n{env_id}: where MujocoEnvs.step's time goes, {num_envs} envs on {threads} thread(s), by {clock} "
          f"({entry['us_per_step']:,.0f} us per step call, {entry['median']:,.0f} env-steps {rate} with the "
          f"timers; exclusive shares, median of repeats)")
    parts = sorted(entry["parts"].items(), key=lambda kv: -kv[1])
    for path, share in parts:
        if abs(share) < 0.0005:
            continue
        calls = entry["calls_per_step"].get(path, 0)
        print(f"  {share:>6.1%}  {entry['us_per_step'] * share:>8.0f} us  {path}  ({calls:.2f} calls/step)")
    timed = sum(entry["parts"].values())
    print(f"  {1 - timed:>6.1%}  {entry['us_per_step'] * (1 - timed):>8.0f} us  (the loop around the step)")


def machine(pythons: dict[str, str]) -> dict:
    from sottac_jax.runs.provenance import provenance

    out = provenance([])  # no JAX devices: nothing here runs on them but --mjx (its worker records its device)
    for drop in ("device_kind", "device_count"):
        out.pop(drop, None)
    try:
        import importlib.metadata as md

        out["packages"]["envpool"] = md.version("envpool")
    except Exception:  # noqa: BLE001
        out["packages"]["envpool"] = None
    out["envpool_python"] = pythons.get("envpool")
    out["load_average"] = os.getloadavg()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_envs", description=__doc__.split("\n\n")[0])
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--envs", nargs="+", default=list(DEFAULT_TASKS), help="Gymnasium MuJoCo v5 ids")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[16, 64, 256], help="envs stepped together")
    parser.add_argument("--threads", type=int, default=2, help="threads of the native path, EnvPool and the floor")
    parser.add_argument("--steps", type=int, default=4096, help="env steps per timed repeat (whole vector steps)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per executor (median reported)")
    parser.add_argument("--async-envs", type=int, nargs="*", default=[16],
                        help="env counts at which AsyncVectorEnv runs (a process per env)")
    parser.add_argument("--no-sync", action="store_true", help="leave out Gymnasium's vector envs")
    parser.add_argument("--no-native1", action="store_true", help="leave out the native path on one thread")
    parser.add_argument("--free-floor", action="store_true", help="also the free-running physics floor")
    parser.add_argument("--no-envpool", action="store_true", help="leave out EnvPool")
    parser.add_argument("--envpool-python", help="the interpreter of an environment with EnvPool")
    parser.add_argument("--mjx", action="store_true", help="also MJX on JAX's CPU (compiles for tens of seconds)")
    parser.add_argument("--no-profile", action="store_true", help="leave out the profile of MujocoEnvs.step")
    parser.add_argument("--profile-only", action="store_true", help="only the profile of MujocoEnvs.step")
    parser.add_argument("--profile-envs", type=int, default=64, help="envs of the profile")
    parser.add_argument("--profile-threads", type=int, nargs="+",
                        help="threads of the profile (default: 1, by CPU time, and --threads, by wall time)")
    parser.add_argument("--out", default="docs/results/speed/bench_envs.json", help="the JSON record")
    parser.add_argument("--page", metavar="PAGE", help="write PAGE's generated tables from --record (runs nothing)")
    parser.add_argument("--record", default="docs/results/speed/bench_envs.json", help="with --page: the record")
    args = parser.parse_args(argv)
    if args.worker:
        return worker(json.loads(args.worker))
    if args.page:
        bench_pages.write_page("bench_envs", args.page, args.record, page_markdown)
        return 0

    from sottac_jax.envs.mujoco import TASKS

    unknown = [e for e in args.envs if e not in TASKS]
    if unknown:
        parser.error(f"no native port of {', '.join(unknown)}; ported: {', '.join(TASKS)}")
    for name, value in (("--steps", args.steps), ("--repeats", args.repeats), ("--threads", args.threads),
                        ("--profile-envs", args.profile_envs)):
        if value < 1:
            parser.error(f"{name} must be a positive integer, got {value}")
    if min(args.num_envs) < 1:
        parser.error(f"--num-envs must be positive integers, got {args.num_envs}")

    pythons: dict[str, str] = {}
    kinds = ["native"] + ([] if args.no_native1 else ["native1"]) + ["vector"]
    kinds += [] if args.no_sync else ["sync", "async"]
    if not args.no_envpool:
        python, note = envpool_python(args.envpool_python)
        print(note)
        if python:
            pythons["envpool"] = python
            kinds.append("envpool")
    kinds += ["floor"] + (["floor_free"] if args.free_floor else []) + (["mjx"] if args.mjx else [])

    import mujoco

    started = time.perf_counter()
    scratch = tempfile.TemporaryDirectory(prefix="bench_envs-")
    Worker.cwd = pathlib.Path(scratch.name)
    sources = snapshot(Worker.cwd)
    record = {"command": ["python", "-m", "experiments.bench_envs"] + list(sys.argv[1:] if argv is None else argv),
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": machine(pythons), "threads": args.threads, "steps": args.steps, "repeats": args.repeats,
              "num_envs": args.num_envs, "warmup_calls": WARMUP_CALLS, "sources": sources, "tasks": {}}
    print(f"mujoco {mujoco.__version__}; {os.cpu_count()} CPUs ({record['machine'].get('cpu')}); "
          f"load average {', '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    for env_id in [] if args.profile_only else args.envs:
        task_record = {"steps": args.steps, "repeats": args.repeats, "points": {}}
        for n in args.num_envs:
            point_kinds = [k for k in kinds if k != "async" or n in args.async_envs]
            print(f"{env_id} at {n} envs: {', '.join(point_kinds)} ...", flush=True)
            task_record["points"][str(n)] = bench_point(env_id, n, args, point_kinds, pythons)
            native = task_record["points"][str(n)]["executors"].get("native", {})
            task_record.setdefault("frame_skip", native.get("info", {}).get("frame_skip"))
        versions = next((p["executors"]["envpool"]["info"] for p in task_record["points"].values()
                         if "info" in p["executors"].get("envpool", {})), None)
        if versions:
            task_record["envpool"] = versions
        record["tasks"][env_id] = task_record
        print_task(env_id, task_record, args.num_envs, args.threads)
        if versions:
            print(f"  envpool {versions['envpool']} (its MuJoCo {versions['envpool_mujoco']}, id "
                  f"{versions['envpool_id']}, next-step reset) beside mujoco {mujoco.__version__}")
    if not args.no_profile:
        threads = args.profile_threads or sorted({1, args.threads})
        record["profile"] = {"num_envs": args.profile_envs, "threads": threads, "tasks": {}}
        for env_id in args.envs:
            for n_threads in threads:
                point = bench_point(env_id, args.profile_envs, argparse.Namespace(**dict(vars(args),
                                    threads=n_threads)), ["profile"], pythons)
                entry = point["executors"]["profile"]
                record["profile"]["tasks"].setdefault(env_id, {})[str(n_threads)] = entry
                print_profile(env_id, entry, args.profile_envs, n_threads)
    scratch.cleanup()
    record["seconds"] = time.perf_counter() - started
    record["parent_peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = bench_pages.write_record(record, args.out)
    print(f"\n{record['seconds']:.0f} s in all; record written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
