"""brax's MuJoCo tasks (observation, reward terms, termination, reset noise) written once, for any physics:
the paper's ``reacher`` and ``humanoid``, on brax's own models (``model``: brax's assets).

The physics (MJX through brax, or MuJoCo's C library) and the task are apart:
a task is a frozen spec resolved once from the ``mujoco.MjModel`` by name, and
pure functions of physics-data fields, array-library-generic (``xp`` is
``numpy`` or ``jax.numpy``) as ``sottac_jax.training.episodes`` is. Every
input is a field that both ``mujoco.MjData`` and ``mjx.Data`` carry, under the
same name (``task.fields`` lists them; ``model.fields(task, data)`` takes them from
any object that has them as attributes), with any leading batch shape
``[...]``: ``qpos [..., nq]``, ``xpos [..., nbody, 3]``, ``ximat
[..., nbody, 9]`` (``MjData``) or ``[..., nbody, 3, 3]`` (``mjx.Data``), ...

They reproduce brax 0.14's ``envs/reacher.py`` and ``envs/humanoid.py`` on the
``mjx`` backend as this project makes them (``sottac_jax.envs``), quirks
included; ``tests/test_tasks.py`` checks them against brax's own ``step`` and
``reset``. What a physics backend must give them, as brax does:

- brax's model (``model.load_model``): the MJCF with every joint-less body fused
  into its parent, and the humanoid's solver options;
- the data as ``mj_step`` (``mjx.step``) leaves it after the last of the
  ``n_frames`` substeps, with ``ctrl = task.ctrl(action)`` held through them:
  ``qpos``/``qvel`` integrated, but ``xpos``, ``xquat``, ``xipos``,
  ``ximat``, ``subtree_com``, ``cvel`` and ``qfrc_actuator`` from the forward
  pass at the start of that substep (no ``mj_forward`` after the step: it
  moves reacher's observation by ~0.4 and humanoid's by ~1); at a reset,
  ``mj_forward`` of ``reset_noise``'s ``qpos, qvel`` with ``ctrl = 0``;
- no contact forces: neither task reads ``cfrc_ext`` (brax's humanoid leaves
  the external contact forces out of its observation), so
  ``mj_rnePostConstraint`` is not needed; its "com inertia" and "com
  velocity" are brax's own (from ``xipos``, ``ximat``, the body masses and
  inertias, ``cvel``), not MuJoCo's ``cinert``.

``TASKS`` maps brax's env name to the task's class, one module per task; ``physics``
steps brax's models in MuJoCo's C library and ``env`` makes them the trainer's
host-stepped envs (``--physics native``).
"""

from __future__ import annotations

from sottac_jax.envs.mujoco.brax_tasks.humanoid import Humanoid
from sottac_jax.envs.mujoco.brax_tasks.reacher import Reacher

TASKS = {"reacher": Reacher, "humanoid": Humanoid}
# The brax envs native MuJoCo physics steps (``physics``, ``env``): the ``native`` family's ids.
NATIVE_ENVS = tuple(TASKS)


def native_ids() -> list[str]:
    """The brax envs native physics steps (the ``native`` family's ids)."""
    return list(NATIVE_ENVS)


__all__ = ["NATIVE_ENVS", "TASKS", "Humanoid", "Reacher", "native_ids"]
