"""Gymnasium's MuJoCo tasks (v5) on MuJoCo's C engine: the registry of ported tasks.

``TASKS`` maps Gymnasium's id to the task's class, one module per task
(``hopper``, ``ant``, ...; ``sottac_jax.envs.mujoco.task`` says what a task
is); everything else — the ids ``--env`` accepts, the tests parametrised over
the tasks — is derived from it. ``MujocoEnv`` (``env``) steps them.

The paper's two brax tasks (``reacher``, ``humanoid``), on brax's own models, are the
``brax_tasks`` subpackage, with their native physics and envs.
"""

from __future__ import annotations

from sottac_jax.envs.mujoco.ant import Ant
from sottac_jax.envs.mujoco.half_cheetah import HalfCheetah
from sottac_jax.envs.mujoco.hopper import Hopper
from sottac_jax.envs.mujoco.humanoid import Humanoid
from sottac_jax.envs.mujoco.humanoid_standup import HumanoidStandup
from sottac_jax.envs.mujoco.inverted_double_pendulum import InvertedDoublePendulum
from sottac_jax.envs.mujoco.inverted_pendulum import InvertedPendulum
from sottac_jax.envs.mujoco.pusher import Pusher
from sottac_jax.envs.mujoco.reacher import Reacher
from sottac_jax.envs.mujoco.swimmer import Swimmer
from sottac_jax.envs.mujoco.walker2d import Walker2d

TASKS = {cls.env_id: cls for cls in (Hopper, HalfCheetah, Walker2d, Ant, Swimmer, InvertedPendulum,
                                     InvertedDoublePendulum, Reacher, Pusher, Humanoid, HumanoidStandup)}



# The tasks MJX cannot load (mjx.put_model: the PGS solver is not implemented); mjx_env.loadable_ids finds
# the same by trying, and tests/test_mujoco_mjx.py holds the two equal.
MJX_UNSUPPORTED = ("Humanoid-v5", "HumanoidStandup-v5")


def mjx_ids() -> list[str]:
    """The ported tasks ``--physics mjx`` runs."""
    return [env_id for env_id in TASKS if env_id not in MJX_UNSUPPORTED]


def task_ids() -> list[str]:
    """Gymnasium's ids of the ported tasks."""
    return list(TASKS)


__all__ = ["MJX_UNSUPPORTED", "TASKS", "mjx_ids", "task_ids"]
