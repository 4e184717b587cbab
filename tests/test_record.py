"""The recording command: policies side by side in one GIF, rendered offscreen."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from PIL import Image

from sb3_latent import BFMLatentEnv, LoLA
from sb3_latent.record import main

LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"


def record(*argv: str, cwd) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "sb3_latent.record", *argv], cwd=cwd, env=env, capture_output=True, text=True)


@pytest.mark.slow  # a fresh process, to choose the GL backend before mujoco loads
def test_zero_shot_beside_a_saved_model(tiny_fb_path, tmp_path):
    model = LoLA("BFMPolicy", BFMLatentEnv(LATENT.replace("-latent", ""), tiny_fb_path), n_trajectories=10)
    model.save(tmp_path / "lola.zip")
    argv = ["--env", LATENT, "--bfm", str(tiny_fb_path), "--zero-shot", "-i", "lola.zip", "-n", "20", "--every", "5"]
    result = record(*argv, "--size", "32", "24", "--out", "a.gif", cwd=tmp_path)
    if result.returncode != 0 and "OpenGL" in result.stderr + result.stdout:
        pytest.skip(f"no offscreen OpenGL here: {result.stderr.strip().splitlines()[-1]}")
    assert result.returncode == 0, result.stderr[-2000:]
    gif = Image.open(tmp_path / "a.gif")
    assert gif.size == (2 * 32, 24 + 14) and gif.n_frames == 4


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", LATENT.replace("-latent", ""), "--zero-shot", "--out", "a.gif"], "latent env id"),
        (["--env", LATENT, "--out", "a.gif"], "nothing to render"),
        (["--env", LATENT, "--zero-shot", "--out", "a.mp4"], ".gif"),
    ],
)
def test_bad_arguments_are_named(argv, message, tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    with pytest.raises(SystemExit, match=message):
        main([*argv[:-1], str(tmp_path / argv[-1])])
    assert not any(tmp_path.iterdir())


def test_a_missing_gl_backend_is_named(monkeypatch, tmp_path):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(SystemExit, match="MUJOCO_GL"):
        main(["--env", LATENT, "--zero-shot", "--out", str(tmp_path / "a.gif")])
