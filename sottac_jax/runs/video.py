"""One greedy episode per seed of a saved run, as a video: ``evaluate --video FILE``.

The policy is the checkpoint's (``evaluation.load_saved``) acting by its
mode. Frames come from each library's own renderer:

- gymnasium envs (LunarLander, ``gymnasium:<id>``): the env made with
  ``render_mode="rgb_array"``, stepped on the host;
- CartPole (gymnax): the episode runs in gymnax, and each of its states
  ``(x, ẋ, θ, θ̇)`` is drawn by gymnasium's CartPole renderer (the same
  dynamics, so the picture is the state);
- brax/MJX envs (Reacher, Humanoid, ``brax:<name>``): the episode runs in
  MJX and ``brax.io.image.render_array`` draws its states with MuJoCo's
  renderer, which needs an OpenGL context (``MUJOCO_GL=egl`` headless).

Other envs raise ``VideoError`` saying why. The seeds' episodes follow one
another in one file; ``.gif`` is written with Pillow, ``.mp4`` with
imageio's ffmpeg. A progress bar on stderr follows the episodes, and what
``record`` reports is read back from the written file (Pillow merges
identical consecutive frames of a gif into one shown longer).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax import envs
from sottac_jax.envs.brax_env import BraxEnv
from sottac_jax.envs.gymnasium_env import GymnasiumEnv
from sottac_jax.envs.gymnax_env import GymnaxEnv
from sottac_jax.envs.native_env import NativeEnv
from sottac_jax.envs.native_physics import model_with_sensors
from sottac_jax.training import learner
from sottac_jax.training.learner import LearnerSpec, PolicyView

FORMATS = (".gif", ".mp4")
FPS = 30


class VideoError(RuntimeError):
    """The env cannot be rendered here (the message says why)."""


def _lane(tree, i: int):
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def _greedy(spec: LearnerSpec, saved, lane: int):
    """A jitted ``obs [obs_dim] -> action`` of lane ``lane``'s policy mode."""
    hp = _lane(saved.state.hparams, lane)
    ls = _lane(saved.state.learner, lane)
    view = PolicyView(ls.policy_params, ls.obs_stats)
    noise = spec.make_policy(hp).noise(jax.random.PRNGKey(0), (1,))

    @jax.jit
    def act(obs):
        return learner.eval_actions(spec, hp, view, obs[None], jnp.zeros_like(noise), 0)[0]

    return act


@contextlib.contextmanager
def _quiet_sdl():
    """pygame (gymnasium's renderer) starts SDL's audio and video drivers, and on a machine with
    neither SDL writes ALSA errors and "XDG_RUNTIME_DIR is invalid" to stderr each time. Frames
    drawn into an ``rgb_array`` need no device: SDL's dummy drivers, where ``SDL_AUDIODRIVER`` /
    ``SDL_VIDEODRIVER`` are not set, while the renderer runs."""
    added = [name for name in ("SDL_AUDIODRIVER", "SDL_VIDEODRIVER") if name not in os.environ]
    os.environ.update({name: "dummy" for name in added})
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


def _gymnasium_frames(env, act, seed: int, max_steps: int) -> list[np.ndarray]:
    import gymnasium

    recipe = env.recipe()
    single = gymnasium.make(recipe.env_id, render_mode="rgb_array", **dict(recipe.make_kwargs))
    try:
        obs, _ = single.reset(seed=seed)
        frames = [single.render()]
        for _ in range(max_steps):
            action = recipe.to_env_actions(np.asarray(act(jnp.asarray(obs, jnp.float32)))[None])[0]
            obs, _, terminated, truncated, _ = single.step(action)
            frames.append(single.render())
            if terminated or truncated:
                break
    finally:
        single.close()
    return frames


def _jax_states(env, act, seed: int, max_steps: int) -> list:
    """One episode's states in a JAX env, stepped without resets."""
    reset = jax.jit(env.reset)
    transition = jax.jit(env.transition)
    key = jax.random.PRNGKey(seed)
    state, obs = reset(key)
    states = [state]
    for t in range(max_steps):
        out = transition(jax.random.fold_in(key, t), state, act(obs))
        state, obs = out.state, out.obs
        states.append(state)
        if bool(out.terminated) or bool(out.truncated):
            break
    return states


def _cartpole_frames(states) -> list[np.ndarray]:
    import gymnasium

    single = gymnasium.make("CartPole-v1", render_mode="rgb_array")
    try:
        single.reset(seed=0)
        frames = []
        for s in states:
            single.unwrapped.state = np.array([float(s.x), float(s.x_dot), float(s.theta), float(s.theta_dot)])
            frames.append(single.render())
    finally:
        single.close()
    return frames


def _native_states(env: NativeEnv, act, seed: int, max_steps: int) -> list:
    """One episode of native physics (an evaluation env seeded with ``seed``), its ``(q, qd)`` per step."""
    vec = env.vector_env(1, 1)
    try:
        obs = vec.eval_reset([seed])
        states = [SimpleNamespace(q=vec.eval_fields["qpos"][0], qd=vec.eval_fields["qvel"][0])]
        for _ in range(max_steps):
            obs, _, done = vec.eval_step(np.asarray(act(jnp.asarray(obs[0], jnp.float32)))[None])
            states.append(SimpleNamespace(q=vec.eval_fields["qpos"][0], qd=vec.eval_fields["qvel"][0]))
            if done[0]:
                break
    finally:
        vec.close()
    return states


def _brax_frames(brax_sys, states, name: str) -> list[np.ndarray]:
    """Frames of ``states`` (brax pipeline states, or anything with their ``q`` and ``qd``) by MuJoCo's renderer."""
    from brax.io import image

    try:
        return list(image.render_array(brax_sys, states, height=240, width=320))
    except Exception as err:  # noqa: BLE001 - whatever the GL layer raised, said plainly
        raise VideoError(f"{name} cannot be rendered here: MuJoCo's renderer found no OpenGL context "
                         f"({type(err).__name__}: {str(err).splitlines()[0][:160]}); headless machines need "
                         f"MUJOCO_GL=egl (MUJOCO_GL is {os.environ.get('MUJOCO_GL', 'unset')})") from None


def episode_frames(saved, lane: int, max_steps: int | None = None) -> list[np.ndarray]:
    """The frames of one greedy episode of lane ``lane`` of a loaded checkpoint."""
    config = saved.config
    env = envs.get_spec(config.env, config.physics, config.env_options).make()
    spec = LearnerSpec.from_config(config, env)
    act = _greedy(spec, saved, lane)
    steps = max_steps or env.max_episode_steps
    seed = int(config.seeds[lane % len(config.seeds)])
    if isinstance(env, GymnasiumEnv):
        with _quiet_sdl():
            return _gymnasium_frames(env, act, seed, steps)
    if isinstance(env, GymnaxEnv) and env.env_id == "CartPole-v1":
        states = _jax_states(env, act, seed, steps)
        with _quiet_sdl():
            return _cartpole_frames(states)
    if isinstance(env, BraxEnv):
        return _brax_frames(env.env.sys, [s.pipeline_state for s in _jax_states(env, act, seed, steps)], env.name)
    if isinstance(env, NativeEnv):
        model = SimpleNamespace(mj_model=model_with_sensors(env.env_id))  # what brax's renderer reads of a system
        return _brax_frames(model, _native_states(env, act, seed, steps), env.name)
    raise VideoError(f"{config.env} cannot be rendered: only gymnasium envs, gymnax CartPole-v1 and brax envs "
                     "have a renderer here")


def write_video(path: str | os.PathLike, frames: list[np.ndarray], fps: int = FPS, progress: bool = False):
    """``frames`` (``[H, W, 3]`` uint8) as a ``.gif`` or ``.mp4``, written whole, with a bar over the
    frames. A gif's frames are each given Pillow's adaptive palette here, what its writer would
    do to an RGB frame (the same bytes), so that the bar follows the slow part."""
    from tqdm.auto import tqdm

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    bar = tqdm(frames, desc=f"writing {path.name}", unit="frame", disable=not progress, leave=False)
    if path.suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, np.uint8)).convert("P", palette=Image.Palette.ADAPTIVE) for f in bar]
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    elif path.suffix == ".mp4":
        import imageio_ffmpeg

        h, w = np.asarray(frames[0]).shape[:2]
        writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, macro_block_size=1)
        writer.send(None)
        for f in bar:
            writer.send(np.ascontiguousarray(np.asarray(f, np.uint8)))
        writer.close()
    else:
        raise ValueError(f"video file {path} must end in {' or '.join(FORMATS)}")
    os.replace(tmp, path)


def frames_in(path: str | os.PathLike) -> int:
    """How many frames the video file at ``path`` holds."""
    path = Path(path)
    if path.suffix == ".gif":
        from PIL import Image

        with Image.open(path) as gif:
            return int(gif.n_frames)
    import imageio_ffmpeg

    return int(imageio_ffmpeg.count_frames_and_secs(str(path))[0])


def record(saved, path: str | os.PathLike, max_steps: int | None = None, progress: bool = True) -> dict:
    """One greedy episode per seed (the first point's, in a sweep) into ``path``; what was written:
    ``frames`` the file holds (read back), ``drawn`` before a gif merged identical ones, and
    ``episode_frames`` per seed (the reset and each step)."""
    from tqdm.auto import tqdm

    if Path(path).suffix not in FORMATS:
        raise ValueError(f"video file {path} must end in {' or '.join(FORMATS)}")
    seeds = list(saved.config.seeds)
    frames, lengths = [], []
    with tqdm(total=len(seeds), desc="video episodes", unit="episode", disable=not progress, leave=False) as bar:
        for lane, seed in enumerate(seeds):
            bar.set_postfix_str(f"seed {seed}")
            episode = episode_frames(saved, lane, max_steps)
            lengths.append(len(episode))
            frames += episode
            bar.update()
    write_video(path, frames, progress=progress)
    return {"file": str(path), "frames": frames_in(path), "drawn": len(frames), "episode_frames": lengths,
            "seeds": seeds}
