"""Gymnasium's MuJoCo v5 tasks on MuJoCo's C batch (``sottac_jax.envs.mujoco``) against ``gymnasium.make``.

Every test is parametrised over the registry (``TASKS``), but for a few
written for one option set or one task. On the float64 path the native envs
are Gymnasium's env up to float64 round-off (``RTOL``/``ATOL``; the values
agree exactly today):

- the spaces, the registered time limit, ``dt`` and the options (names and
  defaults) are Gymnasium's;
- the task's functions on Gymnasium's own data against Gymnasium's ``step``
  evaluated there, at states far off those play visits and at the adjacent
  floats where its termination flips (every healthy bound, to the last bit);
- step for step: from the native env's state put into Gymnasium's
  (``mj_setState`` of the ``mjSTATE_INTEGRATION`` row, then ``mj_forward``:
  at an episode's start only, where Gymnasium's env has just run
  ``mj_forward`` too) and the same actions, random and a little beyond the
  action box (Gymnasium does not clip), for 300 steps through terminations,
  truncations and the native env's same-step resets: observation, reward,
  ``terminated``, ``truncated`` and every ``info`` number;
- the reset's distribution: 2000 native resets (``reset`` and same-step
  resets) against 2000 of Gymnasium's seeded resets, per ``qpos``/``qvel``
  coordinate (Kolmogorov–Smirnov, means, spreads and hard bounds);
- a saved state continues bit for bit in fresh envs, through resets; the same
  restore without the solver's warm start does not (where the solver is PGS);
- a diverged simulation is reset by MuJoCo, flagged and counted, as
  Gymnasium's env is reset, and leaves the other envs as they were;
- non-default options behave as Gymnasium's do; bad options raise
  ``ValueError`` saying what is allowed.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect

import gymnasium
import mujoco
import numpy as np
import pytest
from scipy import stats

from sottac_jax.envs.mujoco import TASKS
from sottac_jax.envs.mujoco.env import MujocoEnv
from sottac_jax.envs.mujoco.task import GymTask

RTOL = ATOL = 1e-9  # float64 round-off (the native envs and Gymnasium's agree exactly today)
INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
STEPS = 300  # steps of a step-for-step run
SHORT = 100  # its episode limit: the registered one where shorter (Reacher 50, Pusher 100)
BEYOND = 0.1  # actions reach this far beyond the action box (a fraction of its half-width)
RESETS = 2000  # resets of each side in the distribution test
ALPHA = 1e-3  # family-wise level of a task's distribution test (Bonferroni over its coordinates and tests)
IDS = list(TASKS)
# Gymnasium's keyword arguments that are no part of the task (rendering)
NOT_TASK_OPTIONS = {"default_camera_config"}
# Gymnasium's keyword arguments that it never reads
UNUSED_GYMNASIUM_OPTIONS = {"HumanoidStandup-v5": {"uph_cost_weight"}}


# -- helpers ---------------------------------------------------------------------------------------


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    """MuJoCo appends its warnings (half_cheetah.xml's deprecated ``settotalmass``, the divergences forced here)
    to ``MUJOCO_LOG.TXT`` in the working directory: the test's temporary one, not the checkout."""
    monkeypatch.chdir(tmp_path)


def gym_env(env_id: str, limit: int, **options):
    """``gymnasium.make(env_id, **options)`` under ``TimeLimit(limit)``, without the passive env checker."""
    return gymnasium.make(env_id, max_episode_steps=limit, disable_env_checker=True, **options)


def gym_class(env_id: str):
    module, name = gymnasium.spec(env_id).entry_point.split(":")
    return getattr(importlib.import_module(module), name)


def put_state(env, row) -> np.ndarray:
    """Gymnasium's ``env`` at a native env's ``mjSTATE_INTEGRATION`` row, ``mj_forward`` after (as its reset
    leaves it); its observation there."""
    u = env.unwrapped
    mujoco.mj_setState(u.model, u.data, np.asarray(row, np.float64), INTEGRATION)
    mujoco.mj_forward(u.model, u.data)
    return u._get_obs()


def random_actions(space, rng, shape, beyond: float = BEYOND) -> np.ndarray:
    """Uniform actions over the action box widened by ``beyond`` of its half-width each side, float64."""
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    return (low + high) / 2 + (1 + beyond) * (high - low) / 2 * rng.uniform(-1, 1, tuple(shape) + low.shape)


def can_terminate(task) -> bool:
    """Whether the task has a termination of its own (Hopper, Walker2d, Ant, the pendulums, Humanoid)."""
    return type(task).terminated is not GymTask.terminated


class Pairs:
    """Native and Gymnasium values collected under a label, compared at the end (one message per label)."""

    def __init__(self):
        self.native: dict[str, list] = {}
        self.gym: dict[str, list] = {}

    def add(self, label: str, native, gym) -> None:
        self.native.setdefault(label, []).append(np.asarray(native, np.float64))
        self.gym.setdefault(label, []).append(np.asarray(gym, np.float64))

    def check(self, env_id: str) -> None:
        assert self.native, "nothing compared"
        for label in self.native:
            np.testing.assert_allclose(np.stack(self.native[label]), np.stack(self.gym[label]), rtol=RTOL, atol=ATOL,
                                       err_msg=f"{env_id}: {label} (native, Gymnasium)")


def lockstep(env_id: str, steps: int = STEPS, limit: int | None = None, num_envs: int = 2, seed: int = 0,
             **options) -> dict[str, int]:
    """Step ``num_envs`` native envs and as many of Gymnasium's in lockstep (see the module docstring) and
    compare everything; returns how many episodes ended by termination and by truncation alone."""
    if limit is None:
        limit = min(gymnasium.spec(env_id).max_episode_steps, SHORT)
    desc = MujocoEnv.make(env_id, max_episode_steps=limit, **options)
    envs = desc.envs(num_envs, min(num_envs, 2))
    gyms = [gym_env(env_id, limit, **options) for _ in range(num_envs)]
    rng = np.random.default_rng(seed)
    pairs = Pairs()
    counts = {"terminated": 0, "truncated": 0}
    try:
        obs = envs.reset([seed * 100 + i for i in range(num_envs)])
        for i, g in enumerate(gyms):
            g.reset(seed=seed * 100 + i)
            pairs.add("the reset's observation", obs[i], put_state(g, envs.physics.state[i]))
        for t in range(steps):
            action = random_actions(desc.action_space, rng, (num_envs,))
            obs, reward, terminated, truncated, final_obs, info, diverged = envs.step(action)
            assert not diverged.any(), (env_id, t)
            for i, g in enumerate(gyms):
                g_obs, g_reward, g_terminated, g_truncated, g_info = g.step(action[i])
                assert (bool(terminated[i]), bool(truncated[i])) == (g_terminated, g_truncated), (
                    f"{env_id} env {i} step {t}: (terminated, truncated) native {terminated[i], truncated[i]}, "
                    f"Gymnasium {g_terminated, g_truncated}")
                if t == 0:
                    assert set(info) == set(envs.task.metric_names) and set(info) <= set(g_info), (
                        env_id, sorted(info), sorted(g_info))
                ended = g_terminated or g_truncated
                pairs.add("observation", final_obs[i], g_obs)
                pairs.add("reward", reward[i], g_reward)
                for key in info:
                    where = " of a step that ended its episode" if ended else ""
                    pairs.add(f"info[{key!r}]{where}", info[key][i], g_info[key])
                if ended:
                    counts["terminated" if g_terminated else "truncated"] += 1
                    g.reset(seed=t)
                    pairs.add("the same-step reset's observation", obs[i], put_state(g, envs.physics.state[i]))
                else:
                    assert np.array_equal(obs[i], final_obs[i]), (env_id, t, i)
        pairs.check(env_id)
    finally:
        envs.close()
        for g in gyms:
            g.close()
    return counts


# -- spaces, limits, options' names and defaults ---------------------------------------------------


@pytest.mark.parametrize("env_id", IDS)
def test_spaces_limits_and_option_defaults_are_gymnasiums(env_id):
    """obs_dim, the action box (float32, as Gymnasium's), the registered time limit and ``dt`` are
    Gymnasium's; the options are Gymnasium's keyword arguments with its defaults."""
    desc = MujocoEnv.make(env_id)
    g = gymnasium.make(env_id, disable_env_checker=True)
    try:
        assert desc.env_id == env_id and TASKS[env_id].env_id == env_id
        assert (desc.obs_dim,) == g.observation_space.shape
        assert desc.action_space.action_dim == g.action_space.shape[0] and not desc.action_space.discrete
        np.testing.assert_array_equal(np.float32(desc.action_space.low), g.action_space.low)
        np.testing.assert_array_equal(np.float32(desc.action_space.high), g.action_space.high)
        assert desc.max_episode_steps == gymnasium.spec(env_id).max_episode_steps
        assert desc.task.dt == g.unwrapped.dt and desc.task.frame_skip == g.unwrapped.frame_skip
    finally:
        g.close()
    ours = {f.name: f.default for f in dataclasses.fields(TASKS[env_id]) if f.name != "model" and not f.kw_only}
    theirs = {name: p.default for name, p in inspect.signature(gym_class(env_id).__init__).parameters.items()
              if p.kind is p.POSITIONAL_OR_KEYWORD and name != "self"}
    left_out = NOT_TASK_OPTIONS | UNUSED_GYMNASIUM_OPTIONS.get(env_id, set())
    theirs = {k: v for k, v in theirs.items() if k not in left_out}
    assert ours == theirs


@pytest.mark.parametrize("env_id", IDS)
def test_the_options_are_gymnasiums_keyword_arguments_alone(env_id):
    """Only Gymnasium's keyword arguments are options: the ids and masses a task binds from its model
    (``kw_only`` fields) are no options (given one, ``make`` must say so rather than drop it)."""
    internal = [f.name for f in dataclasses.fields(TASKS[env_id]) if f.kw_only and f.name != "model"]
    for name in internal:
        with pytest.raises(ValueError, match=f"has no option.*{name}"):
            MujocoEnv.make(env_id, **{name: getattr(MujocoEnv.make(env_id).task, name)})


# -- step for step against Gymnasium ---------------------------------------------------------------


@pytest.mark.parametrize("env_id", IDS)
def test_step_for_step_as_gymnasium_through_episode_ends(env_id):
    """300 steps of two envs against ``gymnasium.make``'s, random actions a little beyond the box, every
    episode end (termination or the time limit) followed by both resets: observation, reward, termination,
    truncation and every ``info`` number agree to float64 round-off, the same-step reset's observation too.
    Tasks that can terminate do within the run; the others reach the time limit every ``limit`` steps."""
    task = MujocoEnv.make(env_id).task
    limit = min(gymnasium.spec(env_id).max_episode_steps, SHORT)
    counts = lockstep(env_id, limit=limit)
    if can_terminate(task):
        assert counts["terminated"] > 0, counts
    else:
        assert counts == {"terminated": 0, "truncated": 2 * (STEPS // limit)}, counts


# -- the task's functions at chosen states ---------------------------------------------------------


class GymAtState:
    """Gymnasium's env evaluated at a state without stepping: its own ``step`` with ``do_simulation`` made
    ``ctrl`` set, ``mj_forward`` and ``mj_rnePostConstraint`` (the fields a step leaves, at the state given;
    the velocity terms are 0, "before" being the same state)."""

    def __init__(self, env_id: str, **options):
        self.env = gymnasium.make(env_id, disable_env_checker=True, **options)
        self.env.reset(seed=0)
        u = self.u = self.env.unwrapped

        def do_simulation(ctrl, n_frames):
            u.data.ctrl[:] = ctrl
            mujoco.mj_forward(u.model, u.data)
            mujoco.mj_rnePostConstraint(u.model, u.data)

        u.do_simulation = do_simulation

    def step(self, state, action):
        nq = self.u.model.nq
        self.u.set_state(state[:nq], state[nq:])
        return self.u.step(action)

    def terminated(self, state, action) -> bool:
        return self.step(state, action)[2]


# offsets along one coordinate at which the task is evaluated, out to where a bound or clip may lie
OFFSETS = (1e-3, 1e-2, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 1e3, np.inf)


def chosen_states(gym: GymAtState, bases, action) -> tuple[list, list]:
    """``bases`` moved along every ``qpos``/``qvel`` coordinate, both ways, by ``OFFSETS``; where Gymnasium's
    termination flips, the two adjacent floats it flips between, found by bisection (so a bound, and whether it
    is open or closed, is pinned to the last bit). Returns the states and the bounds ``(coordinate, lo, hi)``."""
    states, bounds = [], []
    for base in bases:
        start = gym.terminated(base, action)
        for j in range(len(base)):
            for sign in (1.0, -1.0):
                same = base[j]
                for offset in OFFSETS:
                    state = base.copy()
                    state[j] = base[j] + sign * offset
                    states.append(state)
                    if gym.terminated(state, action) == start:
                        same = state[j]
                        continue
                    if np.isfinite(state[j]):
                        lo, hi = same, state[j]  # start's value at lo, the other at hi
                        while True:
                            mid = lo + (hi - lo) / 2
                            if mid in (lo, hi):
                                break
                            probe = base.copy()
                            probe[j] = mid
                            lo, hi = (mid, hi) if gym.terminated(probe, action) == start else (lo, mid)
                        for value in (lo, hi):
                            state = base.copy()
                            state[j] = value
                            states.append(state)
                        bounds.append((j, lo, hi))
                    break
    return states, bounds


@pytest.mark.parametrize("env_id", IDS)
def test_the_task_at_chosen_states_is_gymnasiums(env_id):
    """The task's functions on the fields of Gymnasium's own data, against Gymnasium's ``step`` evaluated there
    (``GymAtState``), at states far off the ones play visits: two reset states moved along every coordinate out
    to 1e3 and infinity (the observation's clips, the contact costs' ranges, the finite checks), and at the
    adjacent floats where Gymnasium's termination flips (every healthy bound along a coordinate, to the last bit:
    its value and whether it is open or closed). Observation, reward, ``info`` to float64 round-off (NaN where
    Gymnasium's is NaN), termination exactly; the bounds found are the task's own where it terminates."""
    task = MujocoEnv.make(env_id).task
    gym = GymAtState(env_id)
    try:
        rng = np.random.default_rng(5)
        space = MujocoEnv.make(env_id).action_space
        action = random_actions(space, rng, ())
        bases = []
        for seed in (1, 2):
            gym.env.reset(seed=seed)
            bases.append(np.concatenate([gym.u.data.qpos, gym.u.data.qvel]))
        with np.errstate(all="ignore"):
            states, bounds = chosen_states(gym, bases, action)
            pairs = Pairs()
            fields = {name: [] for name in task.fields}
            want = []
            for state in states:
                g_obs, g_reward, g_terminated, _, g_info = gym.step(state, action)
                for name in task.fields:
                    fields[name].append(np.array(getattr(gym.u.data, name), np.float64))
                want.append((g_obs, g_reward, g_terminated, g_info))
            fields = {name: np.stack(v) for name, v in fields.items()}
            actions = np.broadcast_to(action, (len(states),) + action.shape)
            obs = task.observation(np, fields)
            reward, info = task.reward(np, fields, fields, actions)
            terminated = np.asarray(task.terminated(np, fields), bool)
        for i, (g_obs, g_reward, g_terminated, g_info) in enumerate(want):
            assert bool(terminated[i]) == g_terminated, (
                f"{env_id} at qpos, qvel = {states[i].tolist()}: terminated {terminated[i]}, "
                f"Gymnasium's {g_terminated}")
            pairs.add("observation", obs[i], g_obs)
            pairs.add("reward", reward[i], g_reward)
            for key in info:
                pairs.add(f"info[{key!r}]", info[key][i], g_info[key])
        pairs.check(env_id)
        assert bool(bounds) == can_terminate(task), bounds
    finally:
        gym.env.close()


# -- the reset's distribution ----------------------------------------------------------------------


def native_resets(env_id: str, num: int = RESETS, batch: int = 250, **options) -> np.ndarray:
    """``[num, nq + nv]`` of native resets: ``reset`` of ``batch`` envs under fresh seeds, then one step (a limit of
    one step: every env truncates and resets in the step, its second draw), and again."""
    envs = MujocoEnv.make(env_id, max_episode_steps=1, **options).envs(batch, 2)
    zero = np.zeros((batch, envs.model.nu))

    def now():
        return np.concatenate([envs.physics.component("qpos"), envs.physics.component("qvel")], axis=1)

    try:
        rows = []
        for first in range(12345, 12345 + num, 2 * batch):
            envs.reset(np.arange(first, first + batch))
            rows.append(now())
            _, _, _, truncated, *_ = envs.step(zero)
            assert truncated.all()
            rows.append(now())
        return np.concatenate(rows)[:num]
    finally:
        envs.close()


def gym_resets(env_id: str, num: int = RESETS, **options) -> np.ndarray:
    """``[num, nq + nv]`` of Gymnasium's resets, seeded ``0 .. num - 1``."""
    g = gym_env(env_id, 1000, **options)
    try:
        rows = []
        for seed in range(num):
            g.reset(seed=seed)
            rows.append(np.concatenate([g.unwrapped.data.qpos, g.unwrapped.data.qvel]))
        return np.asarray(rows)
    finally:
        g.close()


def check_same_distribution(env_id: str, ours: np.ndarray, theirs: np.ndarray) -> None:
    """Each coordinate of ``ours`` drawn as ``theirs`` is: a constant the same constant; else two-sample KS and a
    z-test of the means at Bonferroni's level, the standard deviations within 12 % (a wrong noise scale), and
    where Gymnasium's sample has hard bounds (platykurtic: excess kurtosis below -0.8, as uniform noise and
    Reacher's and Pusher's regions are; 2000 draws come within 1 % of such bounds) the same min and max to
    2.5 % of the range."""
    n, k = theirs.shape
    assert ours.shape == theirs.shape
    nq = MujocoEnv.make(env_id).task.model.nq
    names = [f"{env_id} qpos[{j}]" if j < nq else f"{env_id} qvel[{j - nq}]" for j in range(k)]
    level = ALPHA / (2 * k)  # two tests (KS, means) per coordinate
    z_limit = stats.norm.isf(level / 2)
    varied = 0
    for j in range(k):
        a, b = ours[:, j], theirs[:, j]
        assert np.isfinite(a).all(), names[j]
        if np.ptp(b) == 0:
            np.testing.assert_array_equal(a, np.full_like(a, b[0]), err_msg=f"{names[j]}: Gymnasium's is constant")
            continue
        varied += 1
        p = stats.ks_2samp(a, b).pvalue
        assert p > level, f"{names[j]}: Kolmogorov-Smirnov p = {p:.2e} (level {level:.1e})"
        z = (a.mean() - b.mean()) / np.sqrt(a.var(ddof=1) / n + b.var(ddof=1) / n)
        assert abs(z) < z_limit, f"{names[j]}: means {a.mean():.6g} vs {b.mean():.6g} (z = {z:.2f})"
        ratio = a.std() / b.std()
        assert abs(np.log(ratio)) < 0.12, f"{names[j]}: standard deviations {a.std():.6g} vs {b.std():.6g}"
        if stats.kurtosis(b) < -0.8:
            span = np.ptp(b)
            assert abs(a.min() - b.min()) < 0.025 * span and abs(a.max() - b.max()) < 0.025 * span, (
                f"{names[j]}: bounds [{a.min():.6g}, {a.max():.6g}] vs Gymnasium's [{b.min():.6g}, {b.max():.6g}]")
    assert varied > 0


@pytest.mark.parametrize("env_id", IDS)
def test_the_reset_distribution_is_gymnasiums(env_id):
    """2000 native resets (the first ones of 1000 seeds, and their same-step second ones) against 2000 seeded
    resets of Gymnasium's env, ``qpos`` and ``qvel`` per coordinate: constants equal, otherwise Kolmogorov-Smirnov
    and the means at a Bonferroni-corrected level, the spreads and (uniform-like coordinates) the bounds
    (``check_same_distribution``)."""
    check_same_distribution(env_id, native_resets(env_id), gym_resets(env_id))


# -- the exact state -------------------------------------------------------------------------------


def rollout(envs, actions) -> list:
    out = []
    for action in actions:
        obs, reward, terminated, truncated, final_obs, info, diverged = envs.step(action)
        out.append({"obs": obs.copy(), "reward": reward.copy(), "terminated": terminated.copy(),
                    "truncated": truncated.copy(), "final_obs": final_obs.copy(), "diverged": diverged.copy(),
                    **{f"info[{k!r}]": np.array(v, copy=True) for k, v in info.items()}})
    return out


def same_rollouts(a: list, b: list) -> bool:
    return all(x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x) for x, y in zip(a, b))


@pytest.mark.parametrize("env_id", IDS)
def test_a_saved_state_continues_bit_for_bit(env_id):
    """``get_state`` after 10 steps, 60 more steps (25-step episodes: same-step resets in the window, so the reset
    draws' state counts), then ``set_state`` into fresh envs and the same actions: every output bit for bit,
    and the same state at the end. Restored without the solver's warm start (``qacc_warmstart`` zeroed) the run
    parts where the solver is PGS (Humanoid, HumanoidStandup): the test can fail."""
    desc = MujocoEnv.make(env_id, max_episode_steps=25)
    actions = random_actions(desc.action_space, np.random.default_rng(7), (70, 3))
    saved, fresh, cold = desc.envs(3, 2), desc.envs(3, 1), desc.envs(3, 1)
    try:
        saved.reset([21, 22, 23])
        rollout(saved, actions[:10])
        state = saved.get_state()
        assert state.dtype == np.uint32 and state.shape == (3, saved.state_width())
        want = rollout(saved, actions[10:])
        assert sum(int((s["terminated"] | s["truncated"]).sum()) for s in want) >= 6  # resets in the window
        fresh.set_state(state)
        got = rollout(fresh, actions[10:])
        for s, (x, y) in enumerate(zip(want, got)):
            for key in x:
                np.testing.assert_array_equal(y[key], x[key], err_msg=f"{env_id} step {10 + s}: {key}")
        np.testing.assert_array_equal(fresh.get_state(), saved.get_state())
        cold.set_state(state)
        cold.physics.component("qacc_warmstart")[:] = 0
        parted = not same_rollouts(want, rollout(cold, actions[10:]))
        if saved.model.opt.solver == mujoco.mjtSolver.mjSOL_PGS:
            assert parted, f"{env_id}: the warm start made no difference"
    finally:
        for envs in (saved, fresh, cold):
            envs.close()


# -- divergence ------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", IDS)
def test_a_diverged_simulation_is_reset_as_in_gymnasium(env_id):
    """Env 1 of 3 given a huge velocity (1e12, beyond MuJoCo's 1e10) after 3 steps: the step does not raise,
    its outputs are finite, ``diverged`` flags env 1 alone and ``envs.diverged`` counts it; envs 0 and 2 are bit
    for bit a run without the forcing; env 1 is Gymnasium's env forced the same way (MuJoCo resets its data
    inside ``mj_step`` there too), observation, reward, termination and ``info``, then and after."""
    desc = MujocoEnv.make(env_id)
    forced, free = desc.envs(3, 1), desc.envs(3, 1)
    g = gym_env(env_id, desc.max_episode_steps)
    actions = 0.2 * random_actions(desc.action_space, np.random.default_rng(3), (6, 3), beyond=0.0)
    pairs = Pairs()
    try:
        forced.reset([4, 5, 6])
        free.reset([4, 5, 6])
        g.reset(seed=0)
        put_state(g, forced.physics.state[1])
        for t, action in enumerate(actions):
            if t == 3:
                forced.physics.component("qvel")[1] = 1e12
                g.unwrapped.data.qvel[:] = 1e12
            out, ref = forced.step(action), free.step(action)
            obs, reward, terminated, truncated, final_obs, info, diverged = out
            g_obs, g_reward, g_terminated, g_truncated, g_info = g.step(action[1])
            for x in (obs, reward, final_obs, *info.values()):
                assert np.isfinite(x).all(), (env_id, t)
            np.testing.assert_array_equal(diverged, [False, t == 3, False], err_msg=f"{env_id} step {t}")
            assert not ref[-1].any()
            assert (bool(terminated[1]), bool(truncated[1])) == (g_terminated, g_truncated), (env_id, t)
            assert not (terminated | truncated).any(), (env_id, t)  # the run stays in its first episodes
            pairs.add("observation", final_obs[1], g_obs)
            pairs.add("reward", reward[1], g_reward)
            for key in info:
                pairs.add(f"info[{key!r}]", info[key][1], g_info[key])
            for name, x, y in zip(("obs", "reward", "terminated", "truncated", "final_obs"), out, ref):
                np.testing.assert_array_equal(x[[0, 2]], y[[0, 2]], err_msg=f"{env_id} step {t}: {name}")
            for key in info:
                np.testing.assert_array_equal(info[key][[0, 2]], ref[5][key][[0, 2]],
                                              err_msg=f"{env_id} step {t}: {key}")
            if t >= 3:
                assert not np.array_equal(final_obs[1], ref[4][1])
        assert (forced.diverged, free.diverged) == (1, 0)
        bad = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                mujoco.mjtWarning.mjWARN_BADQACC)]
        assert g.unwrapped.data.warning.number[bad].sum() == 1  # Gymnasium's simulation was reset once
        pairs.check(env_id)
    finally:
        forced.close()
        free.close()
        g.close()


@pytest.mark.parametrize("value", [1e12, np.inf, np.nan])
def test_a_second_divergence_in_one_episode_is_flagged_again(value):
    """An env that diverges twice in one episode (MuJoCo resets it both times, no episode reset between) is
    flagged both times and counted twice, whatever the bad value (huge, infinite, NaN)."""
    env_id = "Hopper-v5"
    envs = MujocoEnv.make(env_id).envs(2, 1)
    try:
        envs.reset([1, 2])
        zero = np.zeros((2, envs.model.nu))
        flags = []
        for t in range(6):
            if t in (1, 4):
                envs.physics.component("qvel")[0, 0] = value
            obs, *_, diverged = envs.step(zero)
            assert np.isfinite(obs).all()
            flags.append(diverged.tolist())
        assert flags == [[t in (1, 4), False] for t in range(6)] and envs.diverged == 2, (flags, envs.diverged)
    finally:
        envs.close()


# -- options ---------------------------------------------------------------------------------------

# Non-default options for every task (several at once; some of each kind: weights, ranges, what the
# observation includes, frame_skip, xml_file, reset noise).
OPTION_CASES = [
    ("Hopper-v5", dict(ctrl_cost_weight=0.1, forward_reward_weight=2.0, healthy_angle_range=(-0.3, 0.3),
                       exclude_current_positions_from_observation=False, frame_skip=3)),
    ("Hopper-v5", dict(healthy_z_range=(0.9, 2.0), healthy_state_range=(-5.0, 5.0), healthy_reward=0.5,
                       terminate_when_unhealthy=False, reset_noise_scale=0.05)),
    ("HalfCheetah-v5", dict(exclude_current_positions_from_observation=False, ctrl_cost_weight=0.5,
                            forward_reward_weight=0.5, reset_noise_scale=0.2)),
    ("Walker2d-v5", dict(xml_file="walker2d.xml", healthy_z_range=(0.9, 2.0), healthy_angle_range=(-0.5, 0.5),
                         reset_noise_scale=0.05)),
    ("Ant-v5", dict(healthy_z_range=(0.45, 0.9), include_cfrc_ext_in_observation=False, contact_cost_weight=1e-2,
                    contact_force_range=(-0.5, 0.5), main_body="torso")),
    ("Ant-v5", dict(exclude_current_positions_from_observation=False, terminate_when_unhealthy=False,
                    healthy_reward=2.0, ctrl_cost_weight=0.1)),
    ("Swimmer-v5", dict(ctrl_cost_weight=0.1, forward_reward_weight=0.5,
                        exclude_current_positions_from_observation=False, reset_noise_scale=0.3)),
    ("InvertedPendulum-v5", dict(reset_noise_scale=0.05, frame_skip=4)),
    ("InvertedDoublePendulum-v5", dict(healthy_reward=1.0, reset_noise_scale=0.2)),
    ("Reacher-v5", dict(reward_dist_weight=2.0, reward_control_weight=0.5, frame_skip=3)),
    ("Pusher-v5", dict(reward_near_weight=1.0, reward_dist_weight=0.5, reward_control_weight=1.0)),
    ("Humanoid-v5", dict(include_cinert_in_observation=False, include_cvel_in_observation=False,
                         forward_reward_weight=2.0, contact_cost_range=(-1.0, 1e-3), healthy_z_range=(1.1, 2.0))),
    ("HumanoidStandup-v5", dict(include_qfrc_actuator_in_observation=False, include_cfrc_ext_in_observation=False,
                                impact_cost_weight=1e-4, impact_cost_range=(-1.0, 0.5), ctrl_cost_weight=1.0)),
]


def test_the_option_cases_cover_every_task():
    assert {env_id for env_id, _ in OPTION_CASES} == set(TASKS)


@pytest.mark.parametrize("env_id, options", OPTION_CASES, ids=[f"{e}-{i}" for i, (e, _) in enumerate(OPTION_CASES)])
def test_options_behave_as_gymnasiums(env_id, options):
    """With non-default options the native env is ``gymnasium.make(env_id, **options)``: the task takes them
    (obs_dim Gymnasium's), 120 steps of two envs step for step as above, and with ``reset_noise_scale`` the
    reset's distribution (1000 resets each side)."""
    desc = MujocoEnv.make(env_id, **options)
    default = MujocoEnv.make(env_id).task
    for name, value in options.items():
        assert getattr(desc.task, name) != getattr(default, name) or name == "main_body", name
    g = gymnasium.make(env_id, disable_env_checker=True, **options)
    assert (desc.obs_dim,) == g.observation_space.shape
    g.close()
    counts = lockstep(env_id, steps=120, seed=1, **options)
    assert counts["terminated"] + counts["truncated"] > 0
    if "reset_noise_scale" in options:
        check_same_distribution(env_id, native_resets(env_id, 1000, **options), gym_resets(env_id, 1000, **options))


def test_narrowed_healthy_z_range_terminates_the_ant():
    """Ant-v5 rarely ends an episode by itself; with ``healthy_z_range`` (0.45, 0.9) it terminates within the
    run, step for step as Gymnasium's."""
    assert lockstep("Ant-v5", steps=120, seed=1, healthy_z_range=(0.45, 0.9))["terminated"] > 0


def test_a_range_option_may_be_a_list():
    """A ``(low, high)`` option given as a list (as ``env_options``' ``literal_eval`` of ``[0.8, 2.0]`` gives it,
    and as Gymnasium takes it) is the same range."""
    desc = MujocoEnv.make("Hopper-v5", healthy_z_range=[0.8, 2.0])
    assert desc.task.healthy_z_range == (0.8, 2.0)


BAD_OPTIONS = [
    ("Hopper-v5", dict(ctrl_weight=1.0), r"Hopper-v5 has no option\(s\) ctrl_weight; its options: xml_file, "
                                         r"frame_skip, forward_reward_weight, ctrl_cost_weight, .*healthy_angle_range"),
    ("Ant-v5", dict(use_contact_forces=True), r"Ant-v5 has no option\(s\) use_contact_forces; its options: .*"
                                              r"include_cfrc_ext_in_observation"),
    ("Hopper-v5", dict(ctrl_cost_weight="0.1"), "ctrl_cost_weight must be a finite number, got '0.1'"),
    ("Hopper-v5", dict(ctrl_cost_weight=float("nan")), "ctrl_cost_weight must be a finite number"),
    ("Hopper-v5", dict(terminate_when_unhealthy=1), "terminate_when_unhealthy must be true or false, got 1"),
    ("Hopper-v5", dict(frame_skip=0), "frame_skip must be a positive integer, got 0"),
    ("Hopper-v5", dict(frame_skip=2.0), "frame_skip must be a positive integer, got 2.0"),
    ("Hopper-v5", dict(healthy_z_range=(1.0, 0.5)), r"healthy_z_range must have low < high, got \(1.0, 0.5\)"),
    ("Humanoid-v5", dict(healthy_z_range=(1.0, 1.0)), "healthy_z_range must have low < high"),
    ("Walker2d-v5", dict(healthy_angle_range=0.5), r"healthy_angle_range must be a pair \(low, high\) of numbers"),
    ("Hopper-v5", dict(ctrl_cost_weight=-0.1), "ctrl_cost_weight must be >= 0, got -0.1"),
    ("Reacher-v5", dict(reward_dist_weight=-1.0), "reward_dist_weight must be >= 0"),
    ("HalfCheetah-v5", dict(reset_noise_scale=-0.1), "reset_noise_scale must be >= 0"),
    ("Hopper-v5", dict(xml_file="no_such_hopper.xml"), "xml_file 'no_such_hopper.xml': no such model file"),
    ("Hopper-v5", dict(xml_file="/nonexistent/hopper.xml"), "no such model file"),
    ("Ant-v5", dict(main_body="no_such_body"), "the model has no body 'no_such_body'; its bodies: world, torso"),
    ("Ant-v5", dict(main_body=1.5), "main_body must be a body id or name"),
]


@pytest.mark.parametrize("env_id, options, message", BAD_OPTIONS, ids=[str(i) for i in range(len(BAD_OPTIONS))])
def test_bad_options_raise_saying_what_is_allowed(env_id, options, message):
    """An unknown name, a wrong type, a range with low >= high, a negative weight or noise scale, a missing model
    file, an unknown body: ``ValueError`` naming what is allowed."""
    with pytest.raises(ValueError, match=message):
        MujocoEnv.make(env_id, **options)


def test_an_unknown_id_or_limit_raises():
    """An id that is not ported raises ``ValueError`` listing the ported ids; so does a bad time limit."""
    with pytest.raises(ValueError, match="no native port of 'Hopper-v4'; ported: ") as caught:
        MujocoEnv.make("Hopper-v4")
    assert str(caught.value).endswith(", ".join(TASKS))
    for bad in (0, -5, 2.5, True):
        with pytest.raises(ValueError, match="max_episode_steps must be a positive integer"):
            MujocoEnv.make("Hopper-v5", max_episode_steps=bad)


def test_the_gymnasium_vector_env_is_the_native_envs_with_same_step_autoreset():
    """``make_vec``: Gymnasium's vector API over the same envs, seeds ``seed + i``: the observations,
    rewards, flags and ``info`` numbers of ``MujocoEnvs`` stepped alike, and ``final_obs`` exactly where
    an episode ended."""
    from gymnasium.vector import AutoresetMode

    from sottac_jax.envs.mujoco.vector import make_vec

    vec = make_vec("Hopper-v5", num_envs=3, num_threads=1, max_episode_steps=30)
    ref = MujocoEnv.make("Hopper-v5", max_episode_steps=30).envs(3)
    try:
        assert vec.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        assert vec.observation_space.shape == (3, 11) and vec.action_space.shape == (3, 3)
        obs, _ = vec.reset(seed=7)
        np.testing.assert_array_equal(obs, ref.reset([7, 8, 9]))
        rng, ended = np.random.default_rng(0), 0
        for _ in range(80):
            action = rng.uniform(-1, 1, (3, 3))
            obs, reward, terminated, truncated, info = vec.step(action)
            r_obs, r_reward, r_term, r_trunc, r_final, r_info, _ = ref.step(action)
            np.testing.assert_array_equal(obs, r_obs)
            np.testing.assert_array_equal(reward, r_reward)
            np.testing.assert_array_equal(terminated, r_term)
            np.testing.assert_array_equal(truncated, r_trunc)
            np.testing.assert_array_equal(info["x_velocity"], r_info["x_velocity"])
            done = terminated | truncated
            assert bool(done.any()) == ("_final_obs" in info)
            if done.any():
                ended += int(done.sum())
                np.testing.assert_array_equal(info["_final_obs"], done)
                for i in np.flatnonzero(done):
                    np.testing.assert_array_equal(info["final_obs"][i], r_final[i])
        assert ended > 3 and vec.observation_space.contains(obs)
    finally:
        vec.close()
        ref.close()
