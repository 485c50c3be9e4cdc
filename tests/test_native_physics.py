"""Native MuJoCo physics (``sottac_jax.envs.mujoco.brax_tasks.physics``) against brax's MJX pipeline, and its own exactness.

From the same state and controls, the native (C, float64) and MJX (XLA,
float32) trajectories of brax's ``reacher`` and ``humanoid`` agree for the
first 10 env steps; they part later (float32 against float64, then chaos once
the humanoid falls). The MJX trajectory is brax's own rollout of
``brax_rollouts`` (3 envs from brax's resets, random actions in [-1, 1] over
the whole control range), shared with ``test_tasks``: its recording in the
default suite, the live MJX program too in the ``slow`` one.
Measured here over its first 10 env steps (max |native − MJX| over the steps;
humanoid, then reacher): qpos 3.5e-6, 1.0e-7; qvel 1.1e-4, 7.1e-7; xpos
5.3e-7, 9.3e-9; xquat 1.2e-6, 9.1e-8; xipos 5.8e-7, 1.8e-8; ximat 2.3e-6,
1.8e-7; subtree_com 5.6e-7, 1.8e-8; cvel 5.9e-5, 9.5e-7; qfrc_actuator
1.3e-5, 7.6e-6. The tolerances are those with a margin of about 10×
(``_TOL``).

The native trajectory is also ``mj_step``'s, env by env, to 1e-10 (not bit
for bit: ``rollout`` does not return the solver's warmstart, which native
physics recovers from the last substep); saving and restoring the state
continues bit for bit; envs stepped together are each stepped alone, bit for
bit.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import brax_rollouts
from brax_rollouts import N_ENVS, XDIST_GROUP
from sottac_jax.envs.mujoco.brax_tasks import model as brax_model, physics as native_physics

N_STEPS = 10
pytestmark = [pytest.mark.run, pytest.mark.xdist_group(XDIST_GROUP)]  # with test_tasks: one worker compiles the live rollouts (slow)
# Max |native - MJX| allowed after each of the first 10 env steps (module docstring: measured x ~10).
_TOL = {
    "humanoid": {"qpos": 4e-5, "qvel": 1.2e-3, "xpos": 5e-6, "xquat": 1.2e-5, "xipos": 6e-6, "ximat": 2.5e-5,
                 "subtree_com": 6e-6, "cvel": 6e-4, "qfrc_actuator": 1.3e-4},
    "reacher": {"qpos": 1e-6, "qvel": 7e-6, "xpos": 1e-7, "xquat": 1e-6, "xipos": 2e-7, "ximat": 2e-6,
                "subtree_com": 2e-7, "cvel": 1e-5, "qfrc_actuator": 8e-5},
}


NAMES = ("qpos", "qvel") + native_physics.FIELDS


def _brax_fields(ps):
    """brax's MJX pipeline state [B, ...] (an ``mjx.Data``: the same names), float64, ``ximat`` flat as MjData's."""
    out = {k: np.asarray(getattr(ps, k), np.float64) for k in NAMES}
    out["ximat"] = out["ximat"].reshape(out["ximat"].shape[:-2] + (9,))
    return out


def _mujoco_fields(d):
    """An ``MjData``'s fields."""
    return {k: getattr(d, k) for k in NAMES}


def _trajectories(env_id, source):
    """One env's native and MJX trajectories from the same starts and controls: brax's rollout
    (``brax_rollouts``, shared with ``test_tasks``), its reset states and controls stepped again natively."""
    run = brax_rollouts.brax_run(env_id, source)
    env = native_physics.brax_env(env_id)
    model = native_physics.model_with_sensors(env_id)
    assert native_physics.frame_skip(env_id) == int(env._n_frames)
    mjx = _brax_fields(run["states"].pipeline_state)  # [N, T + 1, ...], the reset first
    # The float32 start MJX stepped from, and the controls brax set (the task's map of the actions, in float32).
    qpos, qvel = mjx["qpos"][:, 0], mjx["qvel"][:, 0]
    actions = np.asarray(run["actions"][:, :N_STEPS]).swapaxes(0, 1)  # [T, N, nu]
    ctrl = np.asarray(run["task"].ctrl(np, actions), np.float32).astype(np.float64)
    with native_physics.NativePhysics(model, int(env._n_frames), N_ENVS, nthread=2) as phys:
        phys.reset(qpos, qvel)
        native = [phys.step(ctrl[t]) for t in range(N_STEPS)]
    return dict(env_id=env_id, env=env, model=model, qpos=qpos, qvel=qvel, ctrl=ctrl, native=native,
                mjx=[{k: v[:, t + 1] for k, v in mjx.items()} for t in range(N_STEPS)])


@pytest.fixture(scope="module", params=brax_rollouts.fixture_params())
def case(request):
    return _trajectories(*request.param)


@pytest.mark.parametrize("env_id", sorted(native_physics.NATIVE_ENVS))
def test_model_is_braxs_fused_model(env_id):
    """MuJoCo's ``fusestatic`` (native physics' model, sensors aside) gives brax's
    ``mjcf.load_mjmodel`` fusion exactly: every body, geom, joint, dof, actuator and site array."""
    from brax.io import mjcf

    ours, ref = native_physics.model_with_sensors(env_id), mjcf.load_mjmodel(brax_model.model_path(env_id))
    prefixes = ("body_", "geom_", "jnt_", "dof_", "actuator_", "site_", "qpos0", "qpos_spring")
    names = [n for n in dir(ref) if n.startswith(prefixes) and isinstance(getattr(ref, n), np.ndarray)]
    assert "body_mass" in names and "geom_pos" in names
    for name in names:
        np.testing.assert_array_equal(getattr(ours, name), getattr(ref, name), err_msg=f"{env_id} {name}")
    assert [ours.body(i).name for i in range(ours.nbody)] == [ref.body(i).name for i in range(ref.nbody)]


def test_model_has_the_mjx_models_options(case):
    assert native_physics.option_mismatches(case["model"], case["env"].sys) == []
    if case["env_id"] == "humanoid":  # brax sets these on sys, not on sys.mj_model: copying them is the point
        assert native_physics.option_mismatches(case["env"].sys.mj_model, case["env"].sys) != []


def test_native_agrees_with_mjx_for_ten_env_steps(case):
    tol = _TOL[case["env_id"]]
    for t, (nat, mjx) in enumerate(zip(case["native"], case["mjx"])):
        for name, bound in tol.items():
            err = np.max(np.abs(nat[name] - mjx[name]))
            assert err <= bound, f"{case['env_id']} step {t + 1}: |native - MJX| of {name} is {err:.3g} > {bound}"


def test_native_is_mujocos_own_stepping(case):
    """``mj_step`` with control held for the frame skip, env by env: the same trajectory and fields."""
    model, fs = case["model"], int(case["env"]._n_frames)
    for i in range(N_ENVS):
        d = mujoco.MjData(model)
        d.qpos[:], d.qvel[:] = case["qpos"][i], case["qvel"][i]
        mujoco.mj_forward(model, d)
        for t in range(N_STEPS):
            d.ctrl[:] = case["ctrl"][t, i]
            mujoco.mj_step(model, d, fs)
            for name, value in _mujoco_fields(d).items():
                np.testing.assert_allclose(case["native"][t][name][i], value, rtol=0, atol=1e-10,
                                           err_msg=f"{name} at step {t + 1}, env {i}")


def test_sensors_change_nothing_in_the_dynamics(case):
    """The model with the fields' sensors steps bit for bit as brax's model without them."""
    plain = brax_model.load_model(case["env_id"])[0]  # brax's model and options, no sensors
    assert plain.nsensordata == 0 and case["model"].nsensordata > 0
    with native_physics.NativePhysics(plain, int(case["env"]._n_frames), N_ENVS, nthread=2) as phys:
        phys.reset(case["qpos"], case["qvel"])
        for t in range(N_STEPS):
            out = phys.step(case["ctrl"][t])
            assert set(out) == {"qpos", "qvel"}
            for name in out:
                np.testing.assert_array_equal(out[name], case["native"][t][name], err_msg=name)


def test_state_restored_continues_bit_for_bit(case):
    model, fs = case["model"], int(case["env"]._n_frames)
    ctrl = case["ctrl"]
    with native_physics.NativePhysics(model, fs, N_ENVS, nthread=2) as phys:
        phys.reset(case["qpos"], case["qvel"])
        for t in range(4):
            phys.step(ctrl[t])
        saved = phys.get_state()
        straight = [phys.step(ctrl[t]) for t in range(4, N_STEPS)]
    with native_physics.NativePhysics(model, fs, N_ENVS, nthread=1) as other:  # a fresh object, one thread
        other.set_state(saved)
        resumed = [other.step(ctrl[t]) for t in range(4, N_STEPS)]
    for a, b in zip(straight, resumed):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_envs_stepped_together_equal_each_alone(case):
    model, fs = case["model"], int(case["env"]._n_frames)
    for i in range(N_ENVS):
        with native_physics.NativePhysics(model, fs, 1) as alone:
            alone.reset(case["qpos"][i:i + 1], case["qvel"][i:i + 1])
            for t in range(N_STEPS):
                out = alone.step(case["ctrl"][t, i:i + 1])
                for name in out:
                    np.testing.assert_array_equal(out[name][0], case["native"][t][name][i], err_msg=f"{name} env {i}")


def test_partial_reset_and_bad_inputs():
    with native_physics.NativePhysics.make("reacher", 2) as phys:
        model = phys.model
        with pytest.raises(RuntimeError, match="step before reset"):
            phys.step(np.zeros((2, model.nu)))
        with pytest.raises(ValueError, match="first reset must reset every env"):
            phys.reset(np.zeros((2, model.nq)), np.zeros((2, model.nv)), env_mask=[True, False])
        phys.reset(np.tile(model.qpos0, (2, 1)), np.zeros((2, model.nv)))
        phys.step(np.ones((2, model.nu)))
        moved = phys.get_state()
        phys.reset(np.tile(model.qpos0, (2, 1)), np.zeros((2, model.nv)), env_mask=[False, True])
        now = phys.get_state()
        np.testing.assert_array_equal(now[0], moved[0])
        assert now[1, 0] == 0.0 and not np.array_equal(now[1], moved[1])  # time 0 again, state reset
        with pytest.raises(ValueError, match=r"ctrl must have shape \[num_envs, 2\]"):
            phys.step(np.zeros((3, model.nu)))
    with pytest.raises(ValueError, match="no port of brax env 'ant'"):
        native_physics.brax_env("ant")
