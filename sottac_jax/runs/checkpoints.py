"""Checkpoints of a run: every lane's state and the host loop's, saved with orbax.

A checkpoint is one orbax step folder under ``<run>/checkpoints/<step>``
with two items: ``state``, the leaves of the driver's ``RunState`` (every
real lane's learner, env states, keys, hyperparameters; not the padding
lanes, so that a run resumes on any number of devices) as numpy arrays
named by their position in the flattened tree, and ``loop``, the host loop's own
state as JSON (chunks done, metrics rows so far, finals, lanes alive; see
``sottac_jax.runs.run``). The step is the number of chunks the run has finished,
counted over all its programs.

Orbax writes a step into a temporary folder and renames it into place once
complete, so a process killed mid-save leaves the previous steps intact; a
step that cannot be read back (torn or corrupted files, leaves that do not
match the run's shapes) is skipped with a warning, never loaded.
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

FOLDER = "checkpoints"


class CheckpointError(RuntimeError):
    """No checkpoint of a run could be loaded."""


def _quiet_orbax():
    # orbax logs every save and restore at INFO through absl; a run reports its own.
    logging.getLogger("absl").setLevel(logging.WARNING)


def _leaf_names(n: int) -> list[str]:
    return [f"{i:05d}" for i in range(n)]


class Checkpointer:
    """Synchronous orbax checkpoints of one run folder, the last ``keep`` kept."""

    def __init__(self, run_dir: str | os.PathLike, keep: int = 2):
        import orbax.checkpoint as ocp

        _quiet_orbax()
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = Path(run_dir).absolute() / FOLDER
        self._ocp = ocp
        # Under several processes each writes its own folder (sottac_jax.training.processes), alone.
        me = jax.process_index()
        multi = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False, create=True,
                                               multiprocessing_options=multi)
        handlers = {"state": ocp.StandardCheckpointHandler(), "loop": ocp.JsonCheckpointHandler()}
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

    def steps(self) -> list[int]:
        """The complete steps on disk, oldest first."""
        return sorted(self._manager.all_steps())

    def save(self, step: int, state: Any, loop: dict) -> None:
        """Save ``state`` (a pytree of arrays, fetched to the host) and ``loop`` (JSON) as ``step``."""
        ocp = self._ocp
        leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state))]
        # orbax cannot store empty arrays (MJX's contact buffers can be); their shape is the run's to know.
        arrays = {n: x for n, x in zip(_leaf_names(len(leaves)), leaves) if x.size}
        args = ocp.args.Composite(state=ocp.args.StandardSave(arrays), loop=ocp.args.JsonSave(loop))
        if step in self._manager.all_steps():
            # The final state replaces the last chunk's checkpoint of the same step.
            self._manager.delete(step)
        self._manager.save(step, args=args, force=True)
        self._manager.wait_until_finished()

    def restore(self, step: int, like: Any) -> tuple[Any, dict]:
        """Step ``step`` as ``(state shaped as the pytree like, loop)``; raises if unreadable or mismatched.

        ``like`` is a pytree of arrays or ``ShapeDtypeStruct`` s: the tree the
        run's driver builds, whose leaves the saved ones must match in number,
        shape and dtype. The state comes back as numpy arrays.
        """
        ocp = self._ocp
        expected, treedef = jax.tree.flatten(like)
        all_names = _leaf_names(len(expected))
        names = [n for n, x in zip(all_names, expected) if int(np.prod(x.shape))]
        meta = self._manager.item_metadata(step)["state"]
        saved = sorted(meta.keys()) if meta is not None else []
        if saved != names:
            raise CheckpointError(f"step {step} holds {len(saved)} arrays, this run's state has {len(names)}")
        for n, x in zip(all_names, expected):
            if n in meta and (tuple(meta[n].shape) != tuple(x.shape) or np.dtype(meta[n].dtype) != np.dtype(x.dtype)):
                raise CheckpointError(f"step {step}: array {n} is {meta[n].dtype}{list(meta[n].shape)}, "
                                      f"this run's is {np.dtype(x.dtype)}{list(x.shape)}")
        target = {n: np.zeros(x.shape, x.dtype) for n, x in zip(all_names, expected) if n in meta}
        args = ocp.args.Composite(state=ocp.args.StandardRestore(target), loop=ocp.args.JsonRestore())
        out = self._manager.restore(step, args=args)
        leaves = [np.asarray(out.state[n]) if n in meta else np.zeros(x.shape, x.dtype)
                  for n, x in zip(all_names, expected)]
        return jax.tree.unflatten(treedef, leaves), dict(out.loop)

    def latest(self, like_for) -> tuple[int, Any, dict]:
        """The newest step that reads back whole: ``(step, state, loop)``.

        ``like_for(loop)`` gives the state tree that step must match (which of
        the run's programs the loop was in decides it). Unreadable steps are
        skipped with a warning; ``CheckpointError`` when none is left.
        """
        ocp = self._ocp
        for step in reversed(self.steps()):
            try:
                loop = self._manager.restore(step, args=ocp.args.Composite(loop=ocp.args.JsonRestore())).loop
                state, loop = self.restore(step, like_for(dict(loop)))
                return step, state, loop
            except Exception as err:  # noqa: BLE001 - a torn step is skipped, whatever orbax raised
                warnings.warn(f"checkpoint step {step} in {self.directory} cannot be loaded ({_short(err)}); "
                              "skipping it", stacklevel=2)
        raise CheckpointError(f"no checkpoint in {self.directory} can be loaded")

    def close(self):
        self._manager.close()


def _short(err: BaseException) -> str:
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    return text[:160]

