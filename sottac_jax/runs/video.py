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
  renderer, which needs an OpenGL context (``MUJOCO_GL=egl`` headless);
  brax's envs on native physics likewise, from the native episode's states;
- Gymnasium's MuJoCo tasks on native physics (``Hopper-v5``, ...): the
  episode runs natively and Gymnasium's own renderer draws each state.

Each family's renderer is its adapter's ``render_episode``, named in
``sottac_jax.envs.families``; other envs raise ``VideoError`` saying why. The seeds' episodes follow one
another in one file; ``.gif`` is written with Pillow, ``.mp4`` with
imageio's ffmpeg. A progress bar on stderr follows the episodes, and what
``record`` reports is read back from the written file (Pillow merges
identical consecutive frames of a gif into one shown longer).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sottac_jax import envs
from sottac_jax.envs.base import RenderError
from sottac_jax.training import learner
from sottac_jax.training.learner import LearnerSpec, PolicyView

FORMATS = (".gif", ".mp4")
FPS = 30


# The env cannot be rendered here (the message says why): the adapters' own error.
VideoError = RenderError


def spec_of(config):
    """The registry's spec of ``config``'s env, on its physics, with its options."""
    return envs.get_spec(config.env, config.physics, config.env_options)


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


def episode_frames(saved, lane: int, max_steps: int | None = None) -> list[np.ndarray]:
    """The frames of one greedy episode of lane ``lane`` of a loaded checkpoint."""
    config = saved.config
    env_spec = spec_of(config)
    env = env_spec.make()
    spec = LearnerSpec.from_config(config, env)
    act = _greedy(spec, saved, lane)
    steps = max_steps or env.max_episode_steps
    seed = int(config.seeds[lane % len(config.seeds)])
    renderer = envs.FAMILIES[env_spec.family].load("renderer")
    if renderer is None:
        raise VideoError(f"{config.env} cannot be rendered: its family ({env_spec.family}) has no renderer here")
    return renderer(env, act, seed, steps)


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
