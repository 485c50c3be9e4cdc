"""Many simulations of one MjModel stepped in MuJoCo's C batch (``mjb_*``), threads with the GIL released.

``MjBatch(model, num_envs, nthread)`` is MuJoCo's own batch (``mjbatch.h``:
``mjb_makeBatch`` with one persistent ``mjData`` per simulation, stepped on
a thread pool that includes the calling thread), reached through ``ctypes``
so that one more function can run on every simulation's data in the same
threads: ``mj_rnePostConstraint``, which Gymnasium calls after every
``mj_step`` and which gives ``cfrc_ext`` (Ant, Humanoid, HumanoidStandup
read it; ``mujoco.batch.Batch``, the Python class over the same batch, has
no call for it). ``mjb_apply`` takes a ``void (*)(const mjModel*, mjData*,
int, void*)``; ``mj_rnePostConstraint(const mjModel*, mjData*)`` is passed
as one: on the x86-64 and AArch64 calling conventions of MuJoCo's wheels
the two extra arguments travel in registers the callee never reads, and
``tests/test_mujoco_tasks.py`` checks the ``cfrc_ext`` that comes out
against Gymnasium's bit for bit.

Every call is the same C code that ``mj_step`` runs in Gymnasium's env: a
persistent simulation keeps its whole ``mjData``, so the derived fields
(``xpos``, ``site_xpos``, ``cvel``, ``qfrc_constraint``, ..., and
``cfrc_ext`` after ``rne_post``) are those Gymnasium reads after its step —
the last substep's, or the RK4 integrator's last stage — not a recomputation
from the new state. The simulation's state is its ``mjSTATE_INTEGRATION``
row (time, qpos, qvel, act, the warm start, ctrl, ...), a live view here
(``state``): saving and restoring it continues a run bit for bit. A
simulation that diverges is reset by MuJoCo itself inside ``mj_step`` (its
bad-qpos/qvel/qacc warning counters rise), as Gymnasium's does; ``step``
returns which did.
"""

from __future__ import annotations

import ctypes
import functools
import pathlib

import mujoco
import numpy as np

_P, _I = ctypes.c_void_p, ctypes.c_int
_STAGE_NONE = int(mujoco.mjtStage.mjSTAGE_NONE)
_STAGE_ACC = int(mujoco.mjtStage.mjSTAGE_ACC)
_INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)
# Warnings MuJoCo raises when it resets a simulation whose state went bad (mj_checkPos/Vel/Acc).
DIVERGENCE_WARNINGS = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                             mujoco.mjtWarning.mjWARN_BADQACC))


class _Config(ctypes.Structure):
    _fields_ = [("nthread", ctypes.c_int), ("persistent", ctypes.c_ubyte)]  # mjBatchConfig


class _WarningStat(ctypes.Structure):
    _fields_ = [("lastinfo", ctypes.c_int), ("number", ctypes.c_int)]  # mjWarningStat


@functools.lru_cache(maxsize=None)
def _lib() -> ctypes.CDLL:
    """The ``libmujoco`` that the ``mujoco`` package loaded (the same file, so the same library state)."""
    found = sorted(pathlib.Path(mujoco.__file__).parent.glob("libmujoco.so*"))
    if not found:
        raise ImportError(f"no libmujoco.so* beside {mujoco.__file__}: the native MuJoCo tasks need MuJoCo's wheel")
    lib = ctypes.CDLL(str(found[-1]))
    sigs = {
        "mjb_makeBatch": (_P, [_P, _I, ctypes.POINTER(_Config), ctypes.c_char_p, _I]),
        "mjb_deleteBatch": (None, [_P]),
        "mjb_nstate": (_I, [_P]),
        "mjb_state": (_P, [_P]),
        "mjb_stateComponent": (_P, [_P, _I, ctypes.POINTER(_I)]),
        "mjb_warning": (_P, [_P]),
        "mjb_step": (_I, [_P, _P, _I, _I, _I]),
        "mjb_forward": (_I, [_P, _P, _I, _I]),
        "mjb_reset": (_I, [_P, _P, _I, _P, _I]),
        "mjb_apply": (_I, [_P, _P, _I, _P, _P, _I]),
        "mjb_output": (_P, [_P, ctypes.c_char_p, ctypes.POINTER(_I), ctypes.POINTER(_I)]),
        "mjb_status": (_P, [_P]),
        "mjb_error": (ctypes.c_char_p, [_P, _I]),
    }
    for name, (res, args) in sigs.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


class SimulationError(RuntimeError):
    """MuJoCo raised an error (``mju_error``) in some simulations of a call."""


class MjBatch:
    """``num_envs`` simulations of ``model`` (copied), persistent, on ``nthread`` threads (the caller's included).

    ``state`` is the live ``[num_envs, nstate]`` view of the
    ``mjSTATE_INTEGRATION`` rows; ``field(name)`` the live read-only
    ``[num_envs, ...]`` view of a derived ``mjData`` field, refreshed by
    every call. Call ``close`` (or use it as a context manager) to free it.
    """

    def __init__(self, model: mujoco.MjModel, num_envs: int, nthread: int = 1):
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not (isinstance(nthread, int) and nthread >= 1):
            raise ValueError(f"nthread must be a positive integer (1: the calling thread only), got {nthread!r}")
        lib = _lib()
        error = ctypes.create_string_buffer(1000)
        self._b = lib.mjb_makeBatch(model._address, num_envs, ctypes.byref(_Config(nthread, 1)), error, 1000)
        if not self._b:
            raise SimulationError(f"mjb_makeBatch failed: {error.value.decode()}")
        self._lib = lib
        self.model = model
        self.num_envs = num_envs
        self.nthread = nthread
        self.nstate = lib.mjb_nstate(self._b)
        base = lib.mjb_state(self._b)
        self.state = np.ctypeslib.as_array(ctypes.cast(base, ctypes.POINTER(ctypes.c_double)),
                                           shape=(num_envs, self.nstate))
        self._components = {}
        for name in ("time", "qpos", "qvel", "qacc_warmstart", "ctrl"):
            size = _I()
            at = lib.mjb_stateComponent(self._b, int(getattr(mujoco.mjtState, f"mjSTATE_{_COMPONENT[name]}")),
                                        ctypes.byref(size))
            offset = (at - base) // 8
            self._components[name] = slice(offset, offset + size.value)
        warn = ctypes.cast(lib.mjb_warning(self._b), ctypes.POINTER(_WarningStat))
        self._warnings = np.ctypeslib.as_array(warn, shape=(num_envs, int(mujoco.mjtWarning.mjNWARNING)))
        self._status = np.ctypeslib.as_array(ctypes.cast(lib.mjb_status(self._b), ctypes.POINTER(ctypes.c_int)),
                                             shape=(num_envs,))
        self._template = mujoco.MjData(model)
        self._fields: dict[str, np.ndarray] = {}
        self._rne = ctypes.cast(lib.mj_rnePostConstraint, _P)

    def close(self) -> None:
        if getattr(self, "_b", None):
            self._lib.mjb_deleteBatch(self._b)
            self._b = None

    def __del__(self):
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def component(self, name: str) -> np.ndarray:
        """The live ``[num_envs, k]`` view of a state component: time, qpos, qvel, qacc_warmstart or ctrl."""
        return self.state[:, self._components[name]]

    def field(self, name: str) -> np.ndarray:
        """The live, read-only ``[num_envs, *shape]`` view of ``mjData.name`` (registered on first use: it is
        copied out after every call from then on, so register every field before stepping)."""
        if name not in self._fields:
            template = np.asarray(getattr(self._template, name))
            size, elem = _I(), _I()
            at = self._lib.mjb_output(self._b, name.encode(), ctypes.byref(size), ctypes.byref(elem))
            if not at or elem.value != 8:
                raise ValueError(f"mjData.{name} is not a float64 field MuJoCo's batch can copy out")
            view = np.ctypeslib.as_array(ctypes.cast(at, ctypes.POINTER(ctypes.c_double)),
                                         shape=(self.num_envs,) + template.shape)
            view.flags.writeable = False
            self._fields[name] = view
        return self._fields[name]

    def _ids(self, ids):
        if ids is None:
            return None, 0, None
        ids = np.ascontiguousarray(ids, np.int32)
        return ids.ctypes.data_as(_P), int(ids.size), ids

    def _check(self, failed: int, ids) -> None:
        if failed:
            sel = np.arange(self.num_envs) if ids is None else np.asarray(ids)
            bad = sel[self._status[sel] != 0]
            raise SimulationError(f"MuJoCo raised in {len(bad)} simulations ({bad[:5].tolist()}); simulation "
                                  f"{bad[0]}: {self._lib.mjb_error(self._b, int(bad[0])).decode()}")

    def reset(self, ids, qpos, qvel) -> None:
        """Gymnasium's reset of the simulations ``ids [k]``: ``mj_resetData``, then ``qpos [k, nq]``,
        ``qvel [k, nv]`` written and ``mj_forward`` (its ``set_state``)."""
        ptr, n, keep = self._ids(ids)
        if n == 0:
            return
        # mj_resetData itself, not only its state: it also zeroes the derived fields mj_forward does not
        # compute (cfrc_ext, which Gymnasium's reset observation of Ant and Humanoid reads as zero)
        self._check(self._lib.mjb_reset(self._b, ptr, n, None, _STAGE_NONE), keep)
        self.state[keep, self._components["qpos"]] = qpos
        self.state[keep, self._components["qvel"]] = qvel
        self._check(self._lib.mjb_forward(self._b, ptr, n, _STAGE_ACC), keep)

    def step(self, ctrl, frame_skip: int, rne_post: bool) -> np.ndarray:
        """Gymnasium's ``do_simulation`` in every simulation: ``ctrl [B, nu]`` set, ``frame_skip``
        ``mj_step`` s, then (``rne_post``) ``mj_rnePostConstraint``. Returns ``[B]`` bool: the
        simulations MuJoCo reset during the step because their state went bad."""
        self.state[:, self._components["ctrl"]] = ctrl
        # Zeroed first: MuJoCo's reset of a diverged simulation (mj_resetData) zeroes them and then
        # counts that one, so a rise over the count before would miss a second divergence.
        counts = self._warnings["number"]
        counts[:, DIVERGENCE_WARNINGS] = 0
        self._check(self._lib.mjb_step(self._b, None, 0, frame_skip, _STAGE_NONE), None)
        if rne_post:
            self._check(self._lib.mjb_apply(self._b, None, 0, self._rne, None, 0), None)
            # mjb_apply leaves the copied-out fields as they were: a call that computes nothing copies them again
            self._check(self._lib.mjb_forward(self._b, None, 0, _STAGE_NONE), None)
        return self._warnings["number"][:, DIVERGENCE_WARNINGS].sum(axis=1) > 0


_COMPONENT = {"time": "TIME", "qpos": "QPOS", "qvel": "QVEL", "qacc_warmstart": "WARMSTART", "ctrl": "CTRL"}

__all__ = ["DIVERGENCE_WARNINGS", "MjBatch", "SimulationError"]
