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
imageio's ffmpeg.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax import learner
from sottac_jax.learner import LearnerSpec, PolicyView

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


def _brax_frames(env, states) -> list[np.ndarray]:
    from brax.io import image

    try:
        return list(image.render_array(env.env.sys, [s.pipeline_state for s in states], height=240, width=320))
    except Exception as err:  # noqa: BLE001 - whatever the GL layer raised, said plainly
        raise VideoError(f"{env.name} cannot be rendered here: MuJoCo's renderer found no OpenGL context "
                         f"({type(err).__name__}: {str(err).splitlines()[0][:160]}); headless machines need "
                         f"MUJOCO_GL=egl (MUJOCO_GL is {os.environ.get('MUJOCO_GL', 'unset')})") from None


def episode_frames(saved, lane: int, max_steps: int | None = None) -> list[np.ndarray]:
    """The frames of one greedy episode of lane ``lane`` of a loaded checkpoint."""
    from sottac_jax import envs
    from sottac_jax.envs.brax_env import BraxEnv
    from sottac_jax.envs.gymnasium_env import GymnasiumEnv
    from sottac_jax.envs.gymnax_env import GymnaxEnv

    config = saved.config
    env = envs.get_spec(config.env).make()
    spec = LearnerSpec.from_config(config, env)
    act = _greedy(spec, saved, lane)
    steps = max_steps or env.max_episode_steps
    seed = int(config.seeds[lane % len(config.seeds)])
    if isinstance(env, GymnasiumEnv):
        return _gymnasium_frames(env, act, seed, steps)
    if isinstance(env, GymnaxEnv) and env.env_id == "CartPole-v1":
        return _cartpole_frames(_jax_states(env, act, seed, steps))
    if isinstance(env, BraxEnv):
        return _brax_frames(env, _jax_states(env, act, seed, steps))
    raise VideoError(f"{config.env} cannot be rendered: only gymnasium envs, gymnax CartPole-v1 and brax envs "
                     "have a renderer here")


def write_video(path: str | os.PathLike, frames: list[np.ndarray], fps: int = FPS):
    """``frames`` (``[H, W, 3]`` uint8) as a ``.gif`` or ``.mp4``, written whole."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    if path.suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    elif path.suffix == ".mp4":
        import imageio_ffmpeg

        h, w = np.asarray(frames[0]).shape[:2]
        writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, macro_block_size=1)
        writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(np.asarray(f, np.uint8)))
        writer.close()
    else:
        raise ValueError(f"video file {path} must end in {' or '.join(FORMATS)}")
    os.replace(tmp, path)


def record(saved, path: str | os.PathLike, max_steps: int | None = None) -> dict:
    """One greedy episode per seed (the first point's, in a sweep) into ``path``; what was written."""
    if Path(path).suffix not in FORMATS:
        raise ValueError(f"video file {path} must end in {' or '.join(FORMATS)}")
    frames, lengths = [], []
    for lane in range(len(saved.config.seeds)):
        episode = episode_frames(saved, lane, max_steps)
        lengths.append(len(episode))
        frames += episode
    write_video(path, frames)
    return {"file": str(path), "frames": len(frames), "episode_frames": lengths, "seeds": list(saved.config.seeds)}
