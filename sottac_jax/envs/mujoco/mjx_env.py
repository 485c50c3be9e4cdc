"""Gymnasium's MuJoCo tasks (v5) on MuJoCo's MJX, as a ``JaxEnv`` stepped inside the jitted scan.

``MjxEnv.make("Hopper-v5", **options)`` is the task of ``MujocoEnv.make``
(the same options, observation width, action box and time limit) with its
physics in ``mujoco.mjx``: the task module's functions run with
``xp = jax.numpy`` on the fields of an MJX ``Data``, as the native path runs
them with numpy on MuJoCo's C batch (``sottac_jax.envs.mujoco.env``). A step
is what the native step is: ``ctrl = clip(action)`` held for ``frame_skip``
``mjx.step`` s, then ``mjx.rne_postconstraint`` where the task reads
``cfrc_ext``, then the task's observation, reward and termination, and the
time limit (``max_episode_steps``, by default Gymnasium's registered one)
truncating. A reset is ``mj_resetData`` (``mjx.make_data``), the task's
``reset_state`` of draws from ``jax.random`` (``U[0, 1)`` or standard normal,
as its ``reset_draws`` says), then ``mjx.forward``.

MJX is float32 and its constraint solver is not the C engine's, so the two
agree to float32 tolerance for the first steps from the same state and part
later (``tests/test_mujoco_mjx.py`` holds the tolerance). Ant parts at its
first ground contact: MJX turns a contact's tangent frame otherwise than the
C engine does, and Ant's friction cone is pyramidal, so its friction forces
differ at once. MJX cannot load a model on the PGS solver (Humanoid-v5,
HumanoidStandup-v5: ``UNSUPPORTED``): ``make`` raises ``ValueError`` naming
the tasks that load. As MuJoCo's ``mj_step`` does, a simulation whose
``qpos`` or ``qvel`` went bad (not finite, or beyond ``mjMAXVAL``) is reset
to ``mj_resetData``'s state before its next substep, and goes on from there.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from sottac_jax.envs.base import ActionSpace, EnvStep, auto_reset
from sottac_jax.envs.mujoco import MJX_UNSUPPORTED, TASKS
from sottac_jax.envs.mujoco.env import MujocoEnv, _task_and_model

# The ported tasks MJX (mujoco-mjx 4.1) cannot load: their models use the PGS solver, which
# ``mjx.put_model`` refuses (NotImplementedError). A constant for the registry, which must not load
# models to list what ``--physics mjx`` accepts; ``loadable_ids`` finds the same by trying every
# task, and the tests hold the two equal.
UNSUPPORTED = MJX_UNSUPPORTED
MJ_MAXVAL = 1e10  # mjMAXVAL: MuJoCo resets a simulation with a qpos, qvel or qacc beyond it (mj_checkPos/Vel/Acc)


def _mjx():
    """``mujoco.mjx``, imported without its notice that the optional Warp backend is not installed."""
    from sottac_jax.envs.brax_env import quiet_import

    return quiet_import("mujoco.mjx")


def _default_model(env_id: str):
    return _task_and_model(env_id, ())[1]


@functools.lru_cache(maxsize=None)
def _mjx_model(env_id: str, options: tuple):
    """``(mjx.Model, its mj_resetData Data)`` of the task; ``NotImplementedError`` where MJX cannot load it."""
    mjx = _mjx()
    model = mjx.put_model(_task_and_model(env_id, options)[1])
    return model, mjx.make_data(model)


@functools.lru_cache(maxsize=None)
def loadable_ids() -> tuple[str, ...]:
    """The task ids whose (default) model ``mjx.put_model`` loads: found by trying every task of ``TASKS``."""
    mjx = _mjx()
    out = []
    for env_id in TASKS:
        try:
            mjx.put_model(_default_model(env_id))
        except NotImplementedError:
            continue
        out.append(env_id)
    return tuple(out)


def read_fields(task, data) -> dict[str, jax.Array]:
    """The mjData fields ``task`` reads, under MuJoCo's names, from an MJX ``Data`` (MJX keeps some,
    ``cinert`` and ``cfrc_ext`` among them, in its backend's ``data._impl``)."""
    own = {f.name for f in dataclasses.fields(data)}  # not hasattr: MJX forwards (deprecated) to data._impl
    return {name: getattr(data, name) if name in own else getattr(data._impl, name) for name in task.fields}


def _bad(x):
    return jnp.any(~jnp.isfinite(x) | (jnp.abs(x) > MJ_MAXVAL))


class MjxState(NamedTuple):
    """One env's state in the scan: the MJX ``Data`` (after a step it holds that step's fields,
    ``cfrc_ext`` included: the next reward's "before") and the steps taken in the episode."""

    data: Any
    steps: chex.Array


@dataclasses.dataclass(frozen=True, eq=False)
class MjxEnv:
    """Gymnasium's ``env_id`` (v5) with keyword arguments ``options`` on MJX (see the module docstring).

    Actions are clipped to the action box (the actuators' control range), as
    ``MujocoVectorEnv`` clips them; observations and rewards are float32;
    ``truncated`` excludes ``terminated``; ``final_obs`` is the step's own
    observation. An MJX reset is a forward pass of the physics, too heavy to
    draw ``T × N`` of in bulk: ``bulk_reset`` is false and ``step`` resets per step.
    """

    bulk_reset = False

    env_id: str
    name: str
    obs_dim: int
    action_space: ActionSpace
    max_episode_steps: int
    options: tuple = ()

    @classmethod
    def make(cls, env_id: str, name: str | None = None, max_episode_steps: int | None = None,
             **options) -> "MjxEnv":
        """Describe ``env_id`` as ``MujocoEnv.make`` does (the same options and checks), ``ValueError``
        where MJX cannot load its model, naming the tasks it loads."""
        native = MujocoEnv.make(env_id, name=name, max_episode_steps=max_episode_steps, **options)
        try:
            _mjx_model(env_id, native.options)
        except NotImplementedError as err:
            raise ValueError(f"MJX cannot load {env_id}'s model (mjx.put_model: {type(err).__name__}: {err}); "
                             f"the tasks MJX loads: {', '.join(loadable_ids())}") from err
        return cls(env_id=env_id, name=native.name, obs_dim=native.obs_dim, action_space=native.action_space,
                   max_episode_steps=native.max_episode_steps, options=native.options)

    @property
    def task(self):
        return _task_and_model(self.env_id, self.options)[0]

    @property
    def model(self):
        """The ``mjx.Model``."""
        return _mjx_model(self.env_id, self.options)[0]

    def observe(self, data) -> jax.Array:
        """The task's observation of ``data``, float32."""
        return self.task.observation(jnp, read_fields(self.task, data)).astype(jnp.float32)

    def reset_data(self, qpos, qvel, forward: bool = True):
        """``mj_resetData``, ``qpos``/``qvel`` set, ``mj_forward``: a reset's MJX ``Data``.

        ``mj_forward`` leaves ``qpos`` as it was set, where MJX's kinematics
        writes the free joints' quaternions back normalised (the reset noise
        leaves Ant's off the unit sphere, and its observation shows them): the
        set ``qpos`` is put back. Without ``forward`` the derived fields stay
        ``mj_resetData``'s zeros: enough to step from (a step's first
        ``mjx.forward`` computes them), not to observe or reward."""
        model, template = _mjx_model(self.env_id, self.options)
        qpos = jnp.asarray(qpos, template.qpos.dtype)
        data = template.replace(qpos=qpos, qvel=jnp.asarray(qvel, template.qvel.dtype))
        return _mjx().forward(model, data).replace(qpos=qpos) if forward else data

    def reset(self, key: chex.PRNGKey):
        """``key -> (state, obs [obs_dim])``: the task's reset noise drawn from ``key``."""
        task = self.task
        specs = task.reset_draws()
        keys = jax.random.split(key, len(specs))
        draws = {}
        for k, (name, (kind, shape)) in zip(keys, specs.items()):
            draws[name] = jax.random.uniform(k, shape) if kind == "uniform" else jax.random.normal(k, shape)
        data = self.reset_data(*task.reset_state(jnp, draws))
        return MjxState(data=data, steps=jnp.zeros((), jnp.int32)), self.observe(data)

    def physics_step(self, data, action):
        """``ctrl = action`` held for ``frame_skip`` ``mjx.step`` s (a bad state reset first, as
        ``mj_step`` resets it), then ``rne_postconstraint`` where the task reads ``cfrc_ext``."""
        mjx = _mjx()
        model, template = _mjx_model(self.env_id, self.options)
        task = self.task

        def substep(_, d):
            bad = _bad(d.qpos) | _bad(d.qvel)
            d = jax.tree.map(lambda r, x: jnp.where(bad, r, x), template, d)
            return mjx.step(model, d)

        data = data.replace(ctrl=jnp.asarray(action, data.ctrl.dtype))
        data = jax.lax.fori_loop(0, task.frame_skip, substep, data)
        if task.rne_post:
            data = mjx.rne_postconstraint(model, data)
        return data

    def transition(self, key: chex.PRNGKey, state: MjxState, action) -> EnvStep:
        """One step, no reset (MJX dynamics are deterministic: ``key`` is unused)."""
        del key
        task = self.task
        low = jnp.asarray(self.action_space.low, jnp.float32)
        high = jnp.asarray(self.action_space.high, jnp.float32)
        action = jnp.clip(jnp.asarray(action, jnp.float32), low, high)
        before = read_fields(task, state.data)
        data = self.physics_step(state.data, action)
        after = read_fields(task, data)
        obs = task.observation(jnp, after).astype(jnp.float32)
        reward, _ = task.reward(jnp, before, after, action)
        terminated = jnp.asarray(task.terminated(jnp, after), bool)
        steps = state.steps + 1
        truncated = (steps >= self.max_episode_steps) & ~terminated
        return EnvStep(state=MjxState(data=data, steps=steps), obs=obs, reward=jnp.asarray(reward, jnp.float32),
                       terminated=terminated, truncated=truncated, final_obs=obs)

    def step(self, key: chex.PRNGKey, state: MjxState, action) -> EnvStep:
        """One step; a finished episode restarts from ``reset(key)`` (computed on every step and
        selected where the episode ended, after the step: see ``BraxEnv.step``)."""
        stepped = self.transition(key, state, action)
        key, stepped = jax.lax.optimization_barrier((key, stepped))
        return auto_reset(stepped, *self.reset(key))


def unsupported_ids() -> tuple[str, ...]:
    """The ported tasks MJX cannot load, found by trying (``loadable_ids``' complement; ``UNSUPPORTED``)."""
    return tuple(e for e in TASKS if e not in loadable_ids())


__all__ = ["MJ_MAXVAL", "UNSUPPORTED", "MjxEnv", "MjxState", "loadable_ids", "read_fields", "unsupported_ids"]
