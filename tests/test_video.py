"""Writing a video: what the file holds is what is reported; pygame's device messages stay quiet."""

from __future__ import annotations

import os

import numpy as np
import pytest

from sottac_jax.envs.gymnasium_env import quiet_sdl
from sottac_jax.runs import video

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)


def _frames():
    a, b, c = (np.full((8, 12, 3), v, np.uint8) for v in (0, 120, 250))
    return [a, b, b, b, c]  # three identical in a row


def test_a_gif_merges_identical_frames_and_the_count_is_read_back(tmp_path):
    from PIL import Image

    path = tmp_path / "v.gif"
    video.write_video(path, _frames())
    assert video.frames_in(path) == 3  # Pillow shows b once, three times as long
    with Image.open(path) as gif:
        assert gif.n_frames == 3
    assert not list(tmp_path.glob(".*partial*"))


def test_the_gif_is_the_bytes_pillow_writes_from_rgb_frames(tmp_path):
    from PIL import Image

    frames = [np.random.default_rng(i).integers(0, 255, (16, 16, 3), dtype=np.uint8) for i in range(4)]
    video.write_video(tmp_path / "ours.gif", frames)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(tmp_path / "pillow.gif", save_all=True, append_images=images[1:], duration=int(1000 / video.FPS),
                   loop=0)
    assert (tmp_path / "ours.gif").read_bytes() == (tmp_path / "pillow.gif").read_bytes()


def test_an_mp4_holds_every_frame(tmp_path):
    path = tmp_path / "v.mp4"
    video.write_video(path, _frames())
    assert video.frames_in(path) == 5


def test_rendering_under_quiet_sdl_writes_nothing_to_stderr_and_restores_the_environment(capfd, monkeypatch):
    import gymnasium

    monkeypatch.delenv("SDL_AUDIODRIVER", raising=False)
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    with quiet_sdl():
        assert os.environ["SDL_AUDIODRIVER"] == os.environ["SDL_VIDEODRIVER"] == "dummy"
        env = gymnasium.make("CartPole-v1", render_mode="rgb_array")
        env.reset(seed=0)
        frame = env.render()
        env.close()
    assert "SDL_AUDIODRIVER" not in os.environ and "SDL_VIDEODRIVER" not in os.environ
    assert frame.shape == (400, 600, 3) and frame.min() < frame.max()
    err = capfd.readouterr().err  # the file descriptor: SDL and ALSA write from C
    assert "ALSA" not in err and "XDG_RUNTIME_DIR" not in err
    monkeypatch.setenv("SDL_AUDIODRIVER", "pulseaudio")  # a user's own setting is kept
    with quiet_sdl():
        assert os.environ["SDL_AUDIODRIVER"] == "pulseaudio" and os.environ["SDL_VIDEODRIVER"] == "dummy"
    assert os.environ["SDL_AUDIODRIVER"] == "pulseaudio"


def test_a_file_of_another_kind_is_refused(tmp_path):
    with pytest.raises(ValueError, match="must end in .gif or .mp4"):
        video.write_video(tmp_path / "v.avi", _frames())
