"""Faults never lose a user's file or crash (issue 37, part 4): exports that would replace what a
folder holds, two trainings on one run folder, and a LoLA that would build millions of envs."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent import BFMLatentEnv, LoLA
from sb3_latent.bfm import CheckpointError, load_bfm
from sb3_latent.bfm.pretrained import export_model
from sb3_latent.bfm.train import main as train_main
from sb3_latent.bfm.train import run_folder_lock
from sb3_latent.envs import env_id

TASK = env_id("pointmass_maze", "reach_top_left")


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_export_never_replaces_a_folder_it_did_not_write(tmp_path: Path, tiny_fb_path: Path) -> None:
    # A run folder: the run's own config.json (its FB config, no model kind) beside its checkpoint.
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(load_bfm(tiny_fb_path).config)))
    (run / "command.txt").write_text("python -m sb3_latent.bfm.train ...\n")
    user = tmp_path / "mine"
    user.mkdir()
    (user / "config.json").write_text('{"my": "settings"}')
    for folder in (run, user):
        before = folder_bytes(folder)
        with pytest.raises(ValueError, match="no exported model"):
            export_model(tiny_fb_path, folder)
        with pytest.raises(ValueError, match="no exported model"):
            export_model(tiny_fb_path, folder, overwrite=True)
        assert folder_bytes(folder) == before
    # The model's own save refuses a foreign config.json too.
    with pytest.raises(CheckpointError, match="config.json"):
        load_bfm(tiny_fb_path).save(user)
    assert (user / "config.json").read_text() == '{"my": "settings"}'


@pytest.mark.slow
def test_export_replaces_an_exported_model_only_with_overwrite(tmp_path: Path, tiny_fb_path: Path) -> None:
    out = export_model(tiny_fb_path, tmp_path / "model")
    (out / "README.md").write_text("my model card")
    before = folder_bytes(out)
    with pytest.raises(ValueError, match="overwrite"):
        export_model(tiny_fb_path, out)
    assert folder_bytes(out) == before
    command = [sys.executable, "-m", "sb3_latent.bfm.export", str(tiny_fb_path), str(out)]
    refused = subprocess.run(command, capture_output=True, text=True)
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1
    assert subprocess.run([*command, "--overwrite"], capture_output=True, text=True).returncode == 0
    assert (out / "README.md").read_text() == "my model card"  # what the folder holds besides the model is kept
    load_bfm(out)


def test_a_second_training_on_the_same_run_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with run_folder_lock(out):  # as a first bfm.train holds it
        (out / "command.txt").write_text("the first run's\n")
        before = folder_bytes(out)
        argv = ["--model", "fb", "--domain", "pointmass_maze", "--dataset", str(tmp_path / "none"), "--steps", "10"]
        with pytest.raises(SystemExit, match="another bfm.train"):
            train_main([*argv, "--out", str(out)])
        assert folder_bytes(out) == before
    with run_folder_lock(out):  # released with its holder
        pass
    with pytest.raises(SystemExit), run_folder_lock(tmp_path / "refused"):
        raise SystemExit("a run refused before writing")
    assert not (tmp_path / "refused").exists()  # the folder the lock created is not left behind


def test_lola_bounds_the_envs_it_builds_up_front(tiny_fb_path: Path) -> None:
    with pytest.raises(ValueError, match="n_trajectories"):
        LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), n_trajectories=2_000_000, n_latents_per_state=2)
