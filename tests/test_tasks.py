"""brax's tasks written once (``sottac_jax.envs.mujoco.brax_tasks``) against brax's own env, on the same physics state.

brax's ``reacher`` and ``humanoid`` (mjx backend, under the ``EpisodeWrapper``
this project uses) are reset from a few keys and stepped with random actions
in one compiled program (``brax_rollouts``: its recording in the default suite,
the live program too in the ``slow`` one, which also checks the recording
against it); from the pipeline states it went through, the task
functions, run with ``numpy`` on the states converted to numpy and with
``jax.numpy`` under ``jit``, give brax's observation, reward, reward terms,
done and truncation, and ``reset_noise`` its reset ``qpos``/``qvel``, to
float32 tolerance. The same check of a task with a term left out must fail.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")
pytest.importorskip("mujoco.mjx")

import brax_rollouts  # noqa: E402
from brax_rollouts import CASES, N_ENVS, XDIST_GROUP  # noqa: E402
from sottac_jax.envs.mujoco import brax_tasks  # noqa: E402
from sottac_jax.envs.mujoco.brax_tasks import model as brax_model  # noqa: E402

RTOL, ATOL = 2e-5, 2e-5
pytestmark = pytest.mark.xdist_group(XDIST_GROUP)  # with test_native_physics: one worker compiles the live rollouts (slow)


@pytest.fixture(scope="module", params=brax_rollouts.fixture_params())
def brax_run(request):
    return brax_rollouts.brax_run(*request.param)


@pytest.mark.slow  # compiles MJX's rollouts (about 80 s)
@pytest.mark.parametrize("name", list(CASES))
def test_the_recording_is_braxs_rollout_today(name):
    """The default suite's recording (``python tests/brax_rollouts.py`` writes it) is what brax's rollout
    gives today: the same arrays, close over the reset and the first 10 steps (float32; the same to the bit
    on the machine that recorded it) and the same episode ends over the whole rollout (after the humanoid
    falls, the trajectory is chaotic: another CPU's roundings part it)."""
    recorded, live = brax_rollouts.recorded_run(name)["arrays"], brax_rollouts.live_run(name)["arrays"]
    assert recorded.keys() == live.keys()
    for key, want in live.items():
        got = recorded[key]
        assert (got.shape, got.dtype) == (want.shape, want.dtype), key
        np.testing.assert_allclose(got[:, :11], want[:, :11], rtol=1e-5, atol=1e-5, err_msg=key)
    for key in ("done", "info/truncation"):
        np.testing.assert_array_equal(recorded[key], live[key], err_msg=key)


def _recompute(xp, task, d, actions, steps, episode_length):
    """The task's view of a trajectory: ``d`` holds fields ``[N, T + 1, ...]``."""
    before = {k: v[:, :-1] for k, v in d.items()}
    after = {k: v[:, 1:] for k, v in d.items()}
    reward, metrics = task.reward(xp, before, after, actions)
    terminated = task.terminated(xp, after)
    return dict(obs=task.observation(xp, d), reward=reward, metrics=metrics, terminated=terminated,
                truncated=brax_model.truncated(xp, steps, terminated, episode_length))


def _both(task, run):
    """``{"numpy": ..., "jax": ...}`` recomputations of ``run``'s trajectory by ``task``."""
    d = brax_model.fields(task, run["states"].pipeline_state)
    steps = jnp.asarray(run["steps"])
    length = run["episode_length"]
    as_np = jax.tree.map(np.asarray, (d, run["actions"], steps))
    jitted = jax.jit(lambda d, a, s: _recompute(jnp, task, d, a, s, length))
    return {"numpy": _recompute(np, task, *as_np, length), "jax": jitted(d, run["actions"], steps)}


def _mismatches(task, run) -> list[str]:
    """What of brax's step and reset ``task``'s functions do not reproduce (empty: all of it)."""
    states = run["states"]
    info = states.info
    # past its time limit an episode is reset by the adapter; brax's wrapper would go on (and flag
    # reacher's truncation every other step): done and truncation are compared up to the limit
    within = run["steps"] <= run["episode_length"]
    brax_done = (np.asarray(states.done[:, 1:]) > 0)[within]
    brax_truncated = (np.asarray(info["truncation"][:, 1:]) > 0)[within]
    found = []

    def check(what, got, want):
        got, want = np.asarray(got), np.asarray(want)
        if got.shape != want.shape:
            found.append(f"{what}: shape {got.shape}, brax {want.shape}")
        elif not np.allclose(got, want, rtol=RTOL, atol=ATOL):
            err = np.max(np.abs(got.astype(np.float64) - want))
            found.append(f"{what}: max |error| {err:.3g}")

    for lib, out in _both(task, run).items():
        check(f"{lib} obs", out["obs"], states.obs)
        check(f"{lib} reward", out["reward"], states.reward[:, 1:])
        for metric in task.metric_names:
            check(f"{lib} metric {metric}", out["metrics"][metric], states.metrics[metric][:, 1:])
        check(f"{lib} truncated", np.asarray(out["truncated"])[within], brax_truncated)
        check(f"{lib} done", np.asarray(out["terminated"] | out["truncated"])[within], brax_done)
    for lib, xp in (("numpy", np), ("jax", jnp)):
        u = jax.vmap(task.jax_reset_uniforms)(run["keys"])
        if xp is np:
            u = jax.tree.map(np.asarray, u)
        qpos, qvel = task.reset_noise(xp, u)
        check(f"{lib} reset qpos", qpos, states.pipeline_state.qpos[:, 0])
        check(f"{lib} reset qvel", qvel, states.pipeline_state.qvel[:, 0])
    return found


def test_tasks_reproduce_brax(brax_run):
    task, run = brax_run["task"], brax_run
    assert task.fields and set(task.metric_names) == set(run["states"].metrics)
    assert run["states"].obs.shape[-1] == run["adapter"].obs_dim
    assert _mismatches(task, run) == []
    drawn = jax.vmap(task.jax_reset_uniforms)(run["keys"])
    assert {k: v.shape[1:] for k, v in drawn.items()} == task.reset_uniform_shapes()
    within = run["steps"] <= run["episode_length"]
    truncated = (np.asarray(run["states"].info["truncation"][:, 1:]) > 0) & within
    done = (np.asarray(run["states"].done[:, 1:]) > 0) & within
    assert truncated.any(), "the trajectory must reach the time limit to check truncation"
    if run["name"] == "humanoid":
        assert (done & ~truncated).any(), "the trajectory must fall to check termination"


@pytest.mark.parametrize("mistake", ["drop ctrl cost", "reset noise x2"])
def test_tasks_check_can_fail(brax_run, mistake):
    """A task with one term wrong is caught by the same comparison."""
    task = brax_run["task"]
    if mistake == "drop ctrl cost":
        wrong = dataclasses.replace(task, ctrl_cost_weight=0.0)
        expect = "reward"
    else:
        noise = "reset_noise_scale" if isinstance(task, brax_tasks.Humanoid) else "qpos_noise"
        wrong = dataclasses.replace(task, **{noise: 2 * getattr(task, noise)})
        expect = "reset qpos"
    found = _mismatches(wrong, brax_run)
    assert any(expect in f for f in found), found


def test_model_has_brax_options(brax_run):
    """``load_model`` gives the MuJoCo model brax's mjx env steps (solver options, timestep)."""
    model, task = brax_model.load_model(brax_run["name"])
    sys = brax_run["adapter"].env.unwrapped.sys
    compared = []
    for option in dataclasses.fields(sys.opt):
        if hasattr(model.opt, option.name):
            want = np.asarray(getattr(sys.opt, option.name), dtype=np.float64)
            got = np.asarray(getattr(model.opt, option.name), dtype=np.float64)
            np.testing.assert_allclose(got, want, rtol=1e-6, err_msg=option.name)
            compared.append(option.name)
    assert {"timestep", "solver", "iterations", "ls_iterations", "disableflags"} <= set(compared), compared
    assert model.nbody == sys.nbody and model.nq == sys.nq  # brax's fused bodies
    np.testing.assert_allclose(model.body_mass, sys.body_mass, rtol=1e-6)
    assert task.dt == pytest.approx(float(brax_run["adapter"].env.unwrapped.dt))
    assert task.n_frames == brax_run["adapter"].env.unwrapped._n_frames
    np.testing.assert_allclose(task.init_qpos, np.asarray(sys.init_q), rtol=1e-6)


def _mujoco_fields(task, datas) -> dict:
    """The task's fields of ``B`` ``mujoco.MjData``, stacked ``[B, ...]`` (MjData's own layouts: ``ximat [nbody, 9]``)."""
    return {k: np.stack([np.asarray(getattr(d, k)) for d in datas]) for k in task.fields}


def test_tasks_on_mujoco_c_data(brax_run):
    """The numpy functions on batched ``mujoco.MjData`` fields: brax's reset state put through ``mj_forward``
    gives brax's reset observation; one env step by MuJoCo's C library (float64) from it, with brax's action,
    gives brax's (MJX, float32) observation and reward closely, from the data as ``mj_step`` leaves it; an
    ``mj_forward`` after the step (kinematics and ``cvel`` of the new ``qpos``/``qvel``) would not."""
    import mujoco

    run, (model, task) = brax_run, brax_model.load_model(brax_run["name"])
    states, pipeline = brax_run["states"], brax_run["states"].pipeline_state
    datas = [mujoco.MjData(model) for _ in range(N_ENVS)]
    for b, d in enumerate(datas):
        d.qpos[:], d.qvel[:] = np.asarray(pipeline.qpos[b, 0]), np.asarray(pipeline.qvel[b, 0])
        mujoco.mj_forward(model, d)
    before = _mujoco_fields(task, datas)
    np.testing.assert_allclose(task.observation(np, before), states.obs[:, 0], rtol=RTOL, atol=ATOL)
    action = np.asarray(run["actions"][:, 0])
    for b, d in enumerate(datas):
        d.ctrl[:] = task.ctrl(np, action[b])
        for _ in range(task.n_frames):
            mujoco.mj_step(model, d)
    after = _mujoco_fields(task, datas)
    np.testing.assert_allclose(task.observation(np, after), states.obs[:, 1], rtol=1e-4, atol=1e-4)
    reward, _ = task.reward(np, before, after, action)
    np.testing.assert_allclose(reward, states.reward[:, 1], rtol=1e-4, atol=1e-4)
    for d in datas:
        mujoco.mj_forward(model, d)
    assert np.abs(task.observation(np, _mujoco_fields(task, datas)) - states.obs[:, 1]).max() > 0.1
