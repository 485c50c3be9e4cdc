"""brax's MuJoCo models stepped by MuJoCo's C engine, every env in one threaded call.

``NativePhysics.make("humanoid", num_envs=B)`` loads the MjModel brax's MJX
env steps (``sys.mj_model``: the MJCF with brax's bodies fused) with the
solver options brax's env sets on its ``sys`` (``sys.mj_model`` is the model
*before* them: humanoid's ``solver``, ``iterations``, ``ls_iterations``,
``disableflags`` differ), and brax's frame skip (``n_frames``). One ``step``
is one env step of all ``B`` envs: ``mujoco.rollout`` on a persistent thread
pool runs ``frame_skip`` physics steps per env with the control held, in C
with the GIL released. Only physics lives here; a task's observation, reward
and termination are computed from the fields ``step`` returns.

The state of env ``i`` is MuJoCo's full physics state
(``mj_getState(..., mjSTATE_FULLPHYSICS)``: time, qpos, qvel, act, ...) and
``qacc_warmstart``, the solver's starting point carried from step to step as
``mj_step`` and MJX's step carry it (both models use the Euler integrator,
``qvel' = qvel + h·qacc``). ``rollout`` takes the warmstart in but does not
hand it back, so it is recovered from the last substep as
``(qvel_K - qvel_{K-1}) / h``: equal to MuJoCo's ``qacc`` up to rounding, so
the trajectory is ``mj_step``'s to ~1e-13, not bit for bit (measured in the
tests). ``get_state``/``set_state`` save and restore it exactly.

The fields ``step`` returns follow brax's MJX pipeline state: ``qpos``,
``qvel`` after the env step, and the kinematic fields (``xpos``, ``xquat``,
``cvel``, ``cinert``, ``subtree_com``, ``qfrc_actuator``) of the state before
its last substep (``mjx.step`` is forward-then-integrate, and brax reads
``data.xpos`` after it). They are recomputed per env from that state by
MuJoCo's position/velocity stages without collision or solver
(``mj_kinematics``, ``mj_comPos``, ``mj_comVel``, ``mj_transmission``,
``mj_fwdActuation``), in Python threads over the envs (each call releases the
GIL); ``reset`` gives them for the reset state itself, after ``mj_forward``,
as brax's ``pipeline_init`` does.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses

import mujoco
import mujoco.rollout
import numpy as np

from sottac_jax.envs.brax_env import _import_brax

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_CTRL = mujoco.mjtState.mjSTATE_CTRL.value
# Kinematic fields a task may read, each [B, ...] float64 (see the module docstring).
FIELDS = ("xpos", "xquat", "cvel", "cinert", "subtree_com", "qfrc_actuator")
# brax envs ported to native physics: the MJX model's options are copied exactly.
NATIVE_ENVS = ("reacher", "humanoid")


def _options(brax_sys) -> dict:
    """brax ``sys.opt``'s values under MuJoCo's ``MjOption`` names (``_impl`` holds MJX's own)."""
    opt = brax_sys.opt
    out = {f.name: getattr(opt, f.name) for f in dataclasses.fields(opt) if not f.name.startswith("_")}
    impl = opt._impl
    out.update({f.name: getattr(impl, f.name) for f in dataclasses.fields(impl) if f.name != "has_fluid_params"})
    return out


def model_from_brax(brax_sys) -> mujoco.MjModel:
    """A copy of ``brax_sys.mj_model`` with every solver option of ``brax_sys.opt`` set on it."""
    mj = brax_sys.mj_model.__copy__()
    for name, value in _options(brax_sys).items():
        current = getattr(mj.opt, name)
        if isinstance(current, np.ndarray):
            current[...] = np.asarray(value, dtype=current.dtype)
        else:
            setattr(mj.opt, name, type(current)(int(value) if isinstance(current, int) else float(value)))
    return mj


def option_mismatches(mj: mujoco.MjModel, brax_sys) -> list[str]:
    """Names of the options where ``mj`` differs from what brax's MJX model steps with (empty when equal)."""
    bad = []
    for name, value in _options(brax_sys).items():
        if not np.allclose(np.asarray(getattr(mj.opt, name), np.float64), np.asarray(value, np.float64),
                           rtol=1e-6, atol=0.0):
            bad.append(f"{name}: native {getattr(mj.opt, name)} vs MJX {value}")
    return bad


def brax_env(env_id: str):
    """brax's MJX env ``env_id`` (unwrapped), the definition native physics follows."""
    if env_id not in NATIVE_ENVS:
        raise ValueError(f"native physics has no port of brax env {env_id!r}; ported: {', '.join(NATIVE_ENVS)}")
    return _import_brax().get_environment(env_id, backend="mjx")


class NativePhysics:
    """``B`` envs of one MjModel stepped together by ``mujoco.rollout`` (see the module docstring).

    ``nthread`` C threads step the physics (0 or 1: the calling thread) and
    as many Python threads recompute the kinematic fields. Call ``close``
    (or use it as a context manager) to stop the thread pools.
    """

    def __init__(self, model: mujoco.MjModel, frame_skip: int, num_envs: int, nthread: int = 1):
        if not (isinstance(frame_skip, int) and frame_skip >= 1):
            raise ValueError(f"frame_skip must be a positive integer, got {frame_skip!r}")
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not (isinstance(nthread, int) and nthread >= 0):
            raise ValueError(f"nthread must be a non-negative integer (0 or 1: no extra threads), got {nthread!r}")
        if model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
            raise ValueError("native physics recovers the solver warmstart from an Euler step; the model's integrator "
                             f"is {mujoco.mjtIntegrator(model.opt.integrator).name}, only mjINT_EULER is supported")
        if np.any(model.actuator_gaintype != mujoco.mjtGain.mjGAIN_FIXED) or np.any(
                model.actuator_biastype != mujoco.mjtBias.mjBIAS_NONE):
            raise ValueError("native physics computes qfrc_actuator without the velocity stage: only actuators with "
                             "fixed gain and no bias (motors) are supported")
        self.model = model
        self.frame_skip = frame_skip
        self.num_envs = num_envs
        self.nthread = max(nthread, 1)
        self.nstate = mujoco.mj_stateSize(model, _FULL)
        self._rollout = mujoco.rollout.Rollout(nthread=nthread if nthread > 1 else 0)
        self._scratch = [mujoco.MjData(model) for _ in range(self.nthread)]  # the rollout's per-thread data
        self._models = [model] * num_envs
        self._data = [mujoco.MjData(model) for _ in range(num_envs)]  # one per env, for the kinematic fields
        self._pool = concurrent.futures.ThreadPoolExecutor(self.nthread) if self.nthread > 1 else None
        self._state = np.zeros((num_envs, self.nstate))
        self._warm = np.zeros((num_envs, model.nv))
        self._ctrl = np.zeros((num_envs, frame_skip, model.nu))
        self._out = np.zeros((num_envs, frame_skip, self.nstate))
        self._sensors = np.zeros((num_envs, frame_skip, model.nsensordata))
        self._qvel = slice(1 + model.nq, 1 + model.nq + model.nv)  # FULLPHYSICS order: time, qpos, qvel, ...
        self._reset_done = False

    @classmethod
    def make(cls, env_id: str, num_envs: int, nthread: int = 1) -> "NativePhysics":
        """The physics of brax's MJX env ``env_id`` (model, solver options, frame skip)."""
        env = brax_env(env_id)
        return cls(model_from_brax(env.sys), int(env._n_frames), num_envs, nthread)

    def close(self) -> None:
        self._rollout.close()
        if self._pool is not None:
            self._pool.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _each_env(self, fn) -> None:
        """``fn(i)`` for every env, split over the Python threads (MuJoCo's calls release the GIL)."""
        if self._pool is None:
            for i in range(self.num_envs):
                fn(i)
            return
        chunks = np.array_split(np.arange(self.num_envs), self.nthread)
        list(self._pool.map(lambda idx: [fn(int(i)) for i in idx], chunks))

    def _fields(self) -> dict[str, np.ndarray]:
        out = {name: np.stack([getattr(d, name) for d in self._data]) for name in FIELDS}
        out["qpos"] = self._state[:, 1:1 + self.model.nq].copy()
        out["qvel"] = self._state[:, self._qvel].copy()
        return out

    def _check(self, name: str, x, width: int) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.num_envs, width):
            raise ValueError(f"{name} must have shape [num_envs, {width}] = {(self.num_envs, width)}, got {x.shape}")
        return x

    def reset(self, qpos, qvel, env_mask=None) -> dict[str, np.ndarray]:
        """Start envs at ``qpos [B, nq]``, ``qvel [B, nv]`` (time 0, ctrl 0, cold warmstart), as brax's
        ``pipeline_init``; ``env_mask [B]`` (bool) resets only those envs. Returns the fields [B, ...]."""
        qpos = self._check("qpos", qpos, self.model.nq)
        qvel = self._check("qvel", qvel, self.model.nv)
        mask = np.ones(self.num_envs, bool) if env_mask is None else np.asarray(env_mask, bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape [num_envs] = ({self.num_envs},), got {mask.shape}")
        if not (self._reset_done or mask.all()):
            raise ValueError("the first reset must reset every env (env_mask all true or None)")
        m = self.model

        def one(i):
            if not mask[i]:
                return
            d = self._data[i]
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            mujoco.mj_forward(m, d)
            mujoco.mj_getState(m, d, self._state[i], _FULL)
            self._warm[i] = 0.0

        self._each_env(one)
        self._reset_done = True
        return self._fields()

    def step(self, ctrl) -> dict[str, np.ndarray]:
        """One env step of every env: ``ctrl [B, nu]`` held for ``frame_skip`` physics steps.

        Returns ``qpos [B, nq]``, ``qvel [B, nv]`` after the step and the
        kinematic fields of the state before its last substep (brax's MJX
        pipeline state), all float64.
        """
        if not self._reset_done:
            raise RuntimeError("step before reset: call reset(qpos, qvel) first")
        ctrl = self._check("ctrl", ctrl, self.model.nu)
        self._ctrl[:] = ctrl[:, None, :]
        self._rollout.rollout(self._models, self._scratch, self._state, self._ctrl, control_spec=_CTRL,
                              skip_checks=True, nstep=self.frame_skip, initial_warmstart=self._warm,
                              state=self._out, sensordata=self._sensors)
        m, h = self.model, self.model.opt.timestep
        # State before the last substep: the initial state when frame_skip is 1.
        before = self._out[:, -2] if self.frame_skip > 1 else self._state.copy()
        self._warm[:] = (self._out[:, -1, self._qvel] - before[:, self._qvel]) / h
        self._state[:] = self._out[:, -1]

        def one(i):
            d = self._data[i]
            mujoco.mj_setState(m, d, before[i], _FULL)
            d.ctrl[:] = ctrl[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_transmission(m, d)
            mujoco.mj_comVel(m, d)
            mujoco.mj_fwdActuation(m, d)

        self._each_env(one)
        return self._fields()

    def get_state(self) -> np.ndarray:
        """``[B, nstate + nv]`` float64: each env's full physics state and its solver warmstart (a copy)."""
        if not self._reset_done:
            raise RuntimeError("get_state before reset: call reset(qpos, qvel) first")
        return np.concatenate([self._state, self._warm], axis=1)

    def set_state(self, state) -> None:
        """Restore what ``get_state`` returned: the next ``step`` is bit for bit the saved run's.

        The kinematic fields are not part of the state: ``step`` recomputes them.
        """
        state = self._check("state", state, self.nstate + self.model.nv)
        self._state[:] = state[:, :self.nstate]
        self._warm[:] = state[:, self.nstate:]
        self._reset_done = True


__all__ = ["FIELDS", "NATIVE_ENVS", "NativePhysics", "brax_env", "model_from_brax", "option_mismatches"]
