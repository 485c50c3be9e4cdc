"""brax's MuJoCo models stepped by MuJoCo's C engine, every env in one threaded call.

``NativePhysics.make("humanoid", num_envs=B)`` loads the MjModel brax's MJX
env steps (its MJCF with brax's bodies fused, as ``sys.mj_model``) with the
solver options brax's env sets on its ``sys`` (``sys.mj_model`` is the model
*before* them: humanoid's ``solver``, ``iterations``, ``ls_iterations``,
``disableflags`` differ; ``option_mismatches`` checks every option against
brax's system, whose float options are float32), and brax's frame skip
(``n_frames``). One ``step``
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
the trajectory is ``mj_step``'s to ~1e-12 over 10 env steps, not bit for bit
(tested to 1e-10). ``get_state``/``set_state`` save and restore it exactly.

The fields ``step`` returns follow brax's MJX pipeline state, under the
names ``mujoco.MjData`` and ``mjx.Data`` both give them (what
``sottac_jax.envs.mujoco.brax_tasks`` reads): ``qpos``, ``qvel`` after the env step, and
the fields of the forward pass at the start of its last substep (``mjx.step``
is forward-then-integrate, and brax reads ``data.xpos`` after it): per body,
the world included, ``xpos``, ``xquat``, ``xipos``, ``ximat [.., 9]``,
``subtree_com``, ``cvel`` (``[angular, linear]`` at the subtree com of the
body's root) and ``qfrc_actuator [B, nv]``. They come out of the same C call
as MuJoCo sensors added to the model (``framepos``, ``framequat``, the frame
axes, ``framelinvel``, ``frameangvel``, ``subtreecom``, ``jointactuatorfrc``),
which MuJoCo evaluates in each substep's forward pass before integrating:
the sensors of the last substep are those fields (``cvel`` is recomposed from
the body's linear and angular velocity, equal to MuJoCo's up to rounding),
for about a fifth of the step's time (humanoid, 64 envs, 2 threads: 19.3 k
against 24.1 k env-steps/s without them; ``experiments.bench_physics``'s ``no
sensors`` rows). Sensors change nothing in the dynamics (tested bit for bit
against the model without them). ``reset`` gives the fields of the reset
state itself, after ``mj_forward``, as brax's ``pipeline_init`` does.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np

from sottac_jax.envs.mujoco.brax_tasks import NATIVE_ENVS, model as brax_model
from sottac_jax.envs.brax_env import import_brax

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_CTRL = mujoco.mjtState.mjSTATE_CTRL.value
_S = mujoco.mjtSensor
# The sensors that give each per-body field [B, nbody, width] (see the module docstring): (sensor, frame of
# the body it reads: its origin's xbody or its inertial body), their widths concatenated.
_BODY_SENSORS = {
    "xpos": ((_S.mjSENS_FRAMEPOS, "xbody"),),
    "xquat": ((_S.mjSENS_FRAMEQUAT, "xbody"),),
    "xipos": ((_S.mjSENS_FRAMEPOS, "body"),),
    "ximat": ((_S.mjSENS_FRAMEXAXIS, "body"), (_S.mjSENS_FRAMEYAXIS, "body"), (_S.mjSENS_FRAMEZAXIS, "body")),
    "subtree_com": ((_S.mjSENS_SUBTREECOM, "body"),),
    "body_velocity": ((_S.mjSENS_FRAMEANGVEL, "xbody"), (_S.mjSENS_FRAMELINVEL, "xbody")),
}
_WIDTH = {_S.mjSENS_FRAMEQUAT: 4}
# What ``step`` gives besides qpos and qvel, under MjData's names: every field a task may read.
FIELDS = ("xpos", "xquat", "xipos", "ximat", "subtree_com", "cvel", "qfrc_actuator")


def _options(brax_sys) -> dict:
    """brax ``sys.opt``'s values under MuJoCo's ``MjOption`` names (``_impl`` holds MJX's own)."""
    opt = brax_sys.opt
    out = {f.name: getattr(opt, f.name) for f in dataclasses.fields(opt) if not f.name.startswith("_")}
    impl = opt._impl
    out.update({f.name: getattr(impl, f.name) for f in dataclasses.fields(impl) if f.name != "has_fluid_params"})
    return out


def model_with_sensors(env_id: str) -> mujoco.MjModel:
    """brax's model of ``env_id`` with the sensors that give ``FIELDS`` appended: the MJCF of brax's env,
    its jointless bodies fused into their parents by MuJoCo's own compiler (``fusestatic``, which gives
    ``brax.io.mjcf.load_mjmodel``'s model array for array: ``test_native_physics``), with the solver
    options brax's mjx env sets (``brax_model.set_mjx_options``; ``option_mismatches`` checks them against
    brax's own system). Built without JAX: under several processes brax's MJX system lives on the
    first process's device, which the others cannot read."""
    spec = mujoco.MjSpec.from_file(str(brax_model.model_path(env_id)))
    spec.compiler.fusestatic = True
    fused = spec.compile()
    # A sensor on a body keeps MuJoCo from fusing it, so the sensors go only on the bodies that survive.
    bodies = [fused.body(i).name for i in range(fused.nbody)]
    for field, sensors in _BODY_SENSORS.items():
        for body in bodies:
            for k, (kind, frame) in enumerate(sensors):
                obj = mujoco.mjtObj.mjOBJ_XBODY if frame == "xbody" else mujoco.mjtObj.mjOBJ_BODY
                spec.add_sensor(name=f"native_{field}_{k}_{body}", type=kind, objtype=obj, objname=body)
    for k, joint in enumerate(spec.joints):
        if joint.type in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            joint.name = joint.name or f"native_joint_{k}"  # a sensor names its joint
            spec.add_sensor(name=f"native_qfrc_actuator_{joint.name}", type=_S.mjSENS_JOINTACTFRC,
                            objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=joint.name)
    mj = spec.compile()
    base, task = brax_model.load_model(env_id)
    if (mj.nbody, mj.nq, mj.nv, mj.nu, mj.ngeom) != (base.nbody, base.nq, base.nv, base.nu, base.ngeom):
        raise RuntimeError(f"MuJoCo's fusestatic gave another model of {env_id} than brax.io.mjcf.load_mjmodel "
                           "(bodies, dofs, actuators or geoms differ): brax's MJCF loading changed")
    return brax_model.set_mjx_options(mj, task)


def frame_skip(env_id: str) -> int:
    """The physics steps of one env step of brax's ``env_id`` (its ``n_frames``)."""
    _, task = brax_model.load_model(env_id)
    return int(task.n_frames)


def option_mismatches(mj: mujoco.MjModel, brax_sys) -> list[str]:
    """Names of the options where ``mj`` differs from what brax's MJX model steps with (empty when equal)."""
    bad = []
    for name, value in _options(brax_sys).items():
        if not np.allclose(np.asarray(getattr(mj.opt, name), np.float64), np.asarray(value, np.float64),
                           rtol=1e-6, atol=0.0):
            bad.append(f"{name}: native {getattr(mj.opt, name)} vs MJX {value}")
    return bad


def brax_env(env_id: str):
    """brax's MJX env ``env_id`` (unwrapped), the definition native physics follows.

    MJX puts its model on ``jax.devices()[0]``, whatever the default device: under several
    processes only the first can read it (``model_with_sensors`` does not need it).
    """
    if env_id not in NATIVE_ENVS:
        raise ValueError(f"native physics has no port of brax env {env_id!r}; ported: {', '.join(NATIVE_ENVS)}")
    return import_brax().get_environment(env_id, backend="mjx")


class NativePhysics:
    """``B`` envs of one MjModel stepped together by ``mujoco.rollout`` (see the module docstring).

    ``model`` must carry the sensors of ``FIELDS`` (``model_with_sensors``)
    for ``step`` to return them; without, ``step`` returns qpos and qvel
    only. ``nthread`` C threads step the envs (0 or 1: the calling thread).
    Call ``close`` (or use it as a context manager) to stop the thread pool.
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
        self.model = model
        self.frame_skip = frame_skip
        self.num_envs = num_envs
        self.nthread = max(nthread, 1)
        self.nstate = mujoco.mj_stateSize(model, _FULL)
        self._rollout = mujoco.rollout.Rollout(nthread=nthread if nthread > 1 else 0)
        self._scratch = [mujoco.MjData(model) for _ in range(self.nthread)]  # the rollout's per-thread data
        self._models = [model] * num_envs
        self._data = mujoco.MjData(model)  # for resets
        self._state = np.zeros((num_envs, self.nstate))
        self._warm = np.zeros((num_envs, model.nv))
        self._ctrl = np.zeros((num_envs, frame_skip, model.nu))
        self._out = np.zeros((num_envs, frame_skip, self.nstate))
        self._sensors = np.zeros((num_envs, frame_skip, model.nsensordata))
        self._last_sensors = np.zeros((num_envs, model.nsensordata))
        self._qvel = slice(1 + model.nq, 1 + model.nq + model.nv)  # FULLPHYSICS order: time, qpos, qvel, ...
        self._layout = self._sensor_layout(model)
        self._reset_done = False

    @staticmethod
    def _sensor_layout(model) -> dict[str, Any]:
        """Where each field's sensors lie in ``sensordata``: per body field a slice of ``[nbody, width]``
        values, and for ``qfrc_actuator`` the sensors' addresses and their joints' dofs (empty when the
        model lacks the native sensors)."""
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i) or "" for i in range(model.nsensor)]
        layout: dict[str, Any] = {}
        for field, sensors in _BODY_SENSORS.items():
            ids = [i for i, n in enumerate(names) if n.startswith(f"native_{field}_")]
            if not ids:
                return {}
            width = sum(_WIDTH.get(kind, 3) for kind, _ in sensors)
            start = int(model.sensor_adr[ids[0]])
            layout[field] = (slice(start, start + model.nbody * width), (model.nbody, width))
        ids = [i for i, n in enumerate(names) if n.startswith("native_qfrc_actuator_")]
        layout["qfrc_actuator"] = (model.sensor_adr[ids].astype(int),
                                   model.jnt_dofadr[model.sensor_objid[ids]].astype(int))
        return layout

    @classmethod
    def make(cls, env_id: str, num_envs: int, nthread: int = 1) -> "NativePhysics":
        """The physics of brax's MJX env ``env_id`` (model, solver options, frame skip), with ``FIELDS``."""
        return cls(model_with_sensors(env_id), frame_skip(env_id), num_envs, nthread)

    def close(self) -> None:
        self._rollout.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _fields(self) -> dict[str, np.ndarray]:
        out = {"qpos": self._state[:, 1:1 + self.model.nq].copy(), "qvel": self._state[:, self._qvel].copy()}
        if not self._layout:
            return out
        sensors, b = self._last_sensors, self.num_envs
        body = {field: sensors[:, where].reshape(b, *shape).copy() for field, (where, shape) in
                ((f, self._layout[f]) for f in _BODY_SENSORS)}
        out.update(xpos=body["xpos"], xquat=body["xquat"], xipos=body["xipos"], subtree_com=body["subtree_com"])
        # the frame axes are ximat's columns
        out["ximat"] = np.swapaxes(body["ximat"].reshape(b, -1, 3, 3), -1, -2).reshape(b, -1, 9)
        # MuJoCo's cvel: [angular, linear], the linear velocity at the subtree com of the body's root
        ang, lin = body["body_velocity"][..., :3], body["body_velocity"][..., 3:]
        lever = body["subtree_com"][:, self.model.body_rootid] - body["xpos"]
        out["cvel"] = np.concatenate([ang, lin + np.cross(ang, lever)], axis=-1)
        adr, dof = self._layout["qfrc_actuator"]
        out["qfrc_actuator"] = np.zeros((b, self.model.nv))
        out["qfrc_actuator"][:, dof] = sensors[:, adr]
        return out

    def field_shapes(self) -> dict[str, tuple[int, ...]]:
        """Each field's shape per env, as ``step`` and ``reset`` give it (read off ``_fields``, which the
        zero-filled buffers give before any reset)."""
        return {name: value.shape[1:] for name, value in self._fields().items()}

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
        m, d = self.model, self._data
        for i in np.flatnonzero(mask):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            mujoco.mj_forward(m, d)
            mujoco.mj_getState(m, d, self._state[i], _FULL)
            self._last_sensors[i] = d.sensordata
            self._warm[i] = 0.0
        self._reset_done = True
        return self._fields()

    def step(self, ctrl) -> dict[str, np.ndarray]:
        """One env step of every env: ``ctrl [B, nu]`` held for ``frame_skip`` physics steps.

        Returns ``qpos [B, nq]``, ``qvel [B, nv]`` after the step and the
        kinematic fields of the state before its last substep (brax's MJX
        pipeline state; where the model has the sensors of ``FIELDS``), all float64.
        """
        if not self._reset_done:
            raise RuntimeError("step before reset: call reset(qpos, qvel) first")
        ctrl = self._check("ctrl", ctrl, self.model.nu)
        self._ctrl[:] = ctrl[:, None, :]
        self._rollout.rollout(self._models, self._scratch, self._state, self._ctrl, control_spec=_CTRL,
                              skip_checks=True, nstep=self.frame_skip, initial_warmstart=self._warm,
                              state=self._out, sensordata=self._sensors)
        # Euler: qvel_K = qvel_{K-1} + h qacc_{K-1}, and qacc is the next step's warmstart (see the docstring).
        before = self._out[:, -2, self._qvel] if self.frame_skip > 1 else self._state[:, self._qvel]
        self._warm[:] = (self._out[:, -1, self._qvel] - before) / self.model.opt.timestep
        self._state[:] = self._out[:, -1]
        self._last_sensors[:] = self._sensors[:, -1]
        return self._fields()

    def get_state(self) -> np.ndarray:
        """``[B, nstate + nv]`` float64: each env's full physics state and its solver warmstart (a copy)."""
        if not self._reset_done:
            raise RuntimeError("get_state before reset: call reset(qpos, qvel) first")
        return np.concatenate([self._state, self._warm], axis=1)

    def set_state(self, state) -> None:
        """Restore what ``get_state`` returned: the next ``step`` is bit for bit the saved run's.

        The kinematic fields are not part of the state: ``step`` returns them again.
        """
        state = self._check("state", state, self.nstate + self.model.nv)
        self._state[:] = state[:, :self.nstate]
        self._warm[:] = state[:, self.nstate:]
        self._reset_done = True


__all__ = ["FIELDS", "NATIVE_ENVS", "NativePhysics", "brax_env", "frame_skip",
           "model_with_sensors", "option_mismatches"]
