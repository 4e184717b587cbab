"""The pretraining CLI end to end: logs, checkpoints, zero-shot curve, resume, export."""

import csv
import dataclasses
import json
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch

from sb3_latent.bfm import CheckpointError, FBModel, FBTrainer, load_bfm
from sb3_latent.bfm.pretrained import export_model
from sb3_latent.bfm.train import main
from sb3_latent.data.collect import CollectConfig, collect

TINY = [
    "--set",
    "z_dim=8",
    "--set",
    "hidden_dim=32",
    "--set",
    "embedding_dim=16",
    "--set",
    "backward_hidden_dim=32",
    "--set",
    "batch_size=32",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    collect(CollectConfig("pointmass_maze", "hold", episodes=3, out=root, start="uniform", episode_length=200), progress=False)
    return root / "point_mass_maze" / "hold_uniform" / "buffer"


def train(dataset: Path, out: Path, steps: int, *extra: str) -> None:
    main(
        [
            "--model",
            "fb",
            "--domain",
            "pointmass_maze",
            "--dataset",
            str(dataset),
            "--steps",
            str(steps),
            "--out",
            str(out),
            "--checkpoint-every",
            "20",
            "--eval-every",
            "20",
            "--eval-tasks",
            "reach_top_left,loop",
            "--eval-episodes",
            "2",
            "--log-every",
            "10",
            *TINY,
            *extra,
        ]
    )


def test_train_resume_and_export(dataset, tmp_path):
    out = tmp_path / "run"
    train(dataset, out, 40)
    model = load_bfm(out / "checkpoint", expected_kind="fb")
    assert isinstance(model, FBModel) and model.z_dim == 8 and model.config.hidden_dim == 32
    assert len(model.inference_buffer) == 600
    with (out / "zero_shot.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["updates"], r["task"]) for r in rows] == [
        ("20", "reach_top_left"),
        ("20", "loop"),
        ("40", "reach_top_left"),
        ("40", "loop"),
    ]
    assert list((out / "logs").glob("events.out.tfevents.*")), "no TensorBoard log"
    assert "train/fb_loss" in (out / "logs" / "progress.csv").read_text().splitlines()[0]
    assert (out / "command.txt").read_text().startswith("python -m sb3_latent.bfm.train")

    with pytest.raises(SystemExit, match="--resume"):
        train(dataset, out, 60)  # never overwrites a run by accident
    first_log = (out / "logs" / "progress.csv").read_text()
    train(dataset, out, 60, "--resume")
    with (out / "zero_shot.csv").open() as f:
        assert [r["updates"] for r in csv.DictReader(f)][-1] == "60"
    # Nothing the first part wrote is lost: its log is kept under its last update, its command above the resumed one.
    assert (out / "logs" / "progress_until_40.csv").read_text() == first_log
    with (out / "logs" / "progress.csv").open() as f:
        assert [float(r["time/updates"]) for r in csv.DictReader(f)] == [50.0, 60.0]
    commands = (out / "command.txt").read_text().splitlines()
    assert commands[1] == "# resumed at 40 updates:" and commands[2].endswith("--resume")

    shipped = export_model(out / "checkpoint", tmp_path / "frozen")
    assert sorted(p.name for p in shipped.iterdir()) == ["config.json", "inference_buffer.safetensors", "model.safetensors"]
    # A smaller inference buffer: rows of the checkpoint's, the weights and the whitening unchanged.
    full, small = (
        load_bfm(out / "checkpoint"),
        load_bfm(export_model(out / "checkpoint", tmp_path / "small", inference_buffer_size=100)),
    )
    assert len(small.inference_buffer) == 100
    rows = {row.tobytes() for row in full.inference_buffer.next_physics}
    assert all(row.tobytes() in rows for row in small.inference_buffer.next_physics)
    for key, value in full.state_dict().items():
        assert torch.equal(value, small.state_dict()[key]), key
    with pytest.raises(ValueError, match="inference_buffer_size"):
        export_model(out / "checkpoint", tmp_path / "none", inference_buffer_size=0)
    assert not (tmp_path / "none").exists()


def test_bad_arguments_are_named(dataset, tmp_path):
    with pytest.raises(SystemExit, match="not tasks of pointmass_maze"):
        train(dataset, tmp_path / "a", 10, "--eval-tasks", "walk")
    with pytest.raises(SystemExit, match="has no field 'nope'"):
        train(dataset, tmp_path / "b", 10, "--set", "nope=1")
    with pytest.raises(SystemExit, match="batch_size=1e3: batch_size takes a int"):
        train(dataset, tmp_path / "c", 10, "--set", "batch_size=1e3")
    with pytest.raises(SystemExit, match="hidden_dim|parameters.*GiB"):  # 1e10 parameters: refused before any is allocated
        train(dataset, tmp_path / "big", 10, "--set", "hidden_dim=3000000")
    with pytest.raises(SystemExit, match="batch_size=100000000: larger than the dataset"):
        train(dataset, tmp_path / "big", 10, "--set", "batch_size=100000000")
    assert not (tmp_path / "big").exists()
    with pytest.raises(SystemExit, match="--resume: .*does not exist"):
        train(dataset, tmp_path / "typo", 10, "--resume")
    with pytest.raises(SystemExit, match="observations have 4 dims, expected 24 for domain walker"):
        main(["--model", "fb", "--domain", "walker", "--dataset", str(dataset), "--steps", "10", "--out", str(tmp_path / "d")])
    wide = tmp_path / "wide"  # the pointmass episodes with 5-wide physics states (pointmass has 4)
    for file in sorted(dataset.glob("*.npz")):
        arrays = dict(np.load(file))
        arrays["physics"] = np.concatenate([arrays["physics"], np.zeros((len(arrays["physics"]), 1))], axis=1)
        wide.mkdir(exist_ok=True)
        np.savez(wide / file.name, **arrays)
    with pytest.raises(SystemExit, match="physics states have 5 dims, expected 4 for domain pointmass_maze"):
        train(wide, tmp_path / "e", 10)
    assert not (tmp_path / "e").exists() or not any((tmp_path / "e").iterdir())
    # A bad --device is named before the dataset is read (this one does not exist).
    missing = [
        "--model",
        "fb",
        "--domain",
        "pointmass_maze",
        "--dataset",
        str(tmp_path / "no_data"),
        "--steps",
        "10",
        "--out",
        str(tmp_path / "e"),
    ]
    with pytest.raises(SystemExit, match="--device 'gpu' is not usable here"):
        main([*missing, "--device", "gpu"])
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="--device 'cuda' is not usable here"):
            main([*missing, "--device", "cuda"])


def test_resuming_never_loses_what_was_saved(dataset, tmp_path):
    """A resume that dies before its first checkpoint, resumed again, keeps both earlier logs;
    a resume that changes the config is refused; a save interrupted after moving the old
    checkpoint aside is recovered; a checkpoint is never exported onto itself."""
    out = tmp_path / "run"
    train(dataset, out, 20)
    first_log, commands = (out / "logs" / "progress.csv").read_text(), (out / "command.txt").read_text()
    # Refused resumes touch nothing: no more updates asked for, another preset, another dataset.
    for extra, message in (((), "already has 20: ask for more"), (("--preset", "paper"), "--preset paper differs")):
        with pytest.raises(SystemExit, match=message):
            train(dataset, out, 40 if extra else 20, "--resume", *extra)
    other_data = dataset.parent.parent / "other" / "buffer"
    other_data.mkdir(parents=True, exist_ok=True)
    for episode in dataset.iterdir():
        (other_data / episode.name).write_bytes(episode.read_bytes())
    with pytest.raises(SystemExit, match="--resume keeps the run's data"):
        train(other_data, out, 40, "--resume")
    assert (out / "logs" / "progress.csv").read_text() == first_log and (out / "command.txt").read_text() == commands
    real_update, calls = FBTrainer.update, []

    def dying_update(self, batch):
        calls.append(1)
        if len(calls) > 5:
            raise KeyboardInterrupt
        return real_update(self, batch)

    with mock.patch.object(FBTrainer, "update", dying_update), pytest.raises(KeyboardInterrupt):
        train(dataset, out, 40, "--resume")  # killed before its first checkpoint
    train(dataset, out, 40, "--resume")
    assert (out / "logs" / "progress_until_20.csv").read_text() == first_log
    assert (out / "logs" / "progress_until_20_2.csv").is_file()
    with pytest.raises(SystemExit, match="hidden_dim"):
        train(dataset, out, 40, "--resume", "--set", "hidden_dim=64")
    (out / "checkpoint").rename(out / ".checkpoint.old")  # as a save killed between its two renames leaves it
    train(dataset, out, 60, "--resume")
    assert load_bfm(out / "checkpoint").config.hidden_dim == 32 and not (out / ".checkpoint.old").exists()
    with pytest.raises(ValueError, match="onto itself"):
        export_model(out / "checkpoint", out / "checkpoint")
    # Exporting into another run's checkpoint would delete the trainer state that run needs to resume.
    other = tmp_path / "other_run"
    train(dataset, other, 20)
    with pytest.raises(CheckpointError, match="holds trainer.safetensors"):
        export_model(out / "checkpoint", other / "checkpoint")
    assert (other / "checkpoint" / "trainer.safetensors").is_file()
    train(dataset, other, 40, "--resume")
    with pytest.raises(CheckpointError, match=r"a training run's folder, not a checkpoint: pass .*other_run/checkpoint"):
        load_bfm(other)
    assert (out / "checkpoint" / "trainer.safetensors").is_file()


def test_a_damaged_trainer_state_is_named_before_anything_is_touched(dataset, tmp_path):
    from safetensors.torch import load_file, save_file

    out = tmp_path / "run"
    train(dataset, out, 20)
    trainer_file = out / "checkpoint" / "trainer.safetensors"
    commands, intact = (out / "command.txt").read_text(), trainer_file.read_bytes()
    trainer_file.write_bytes(intact[: len(intact) // 2])
    with pytest.raises(SystemExit, match="trainer.safetensors: unreadable or truncated"):
        train(dataset, out, 40, "--resume")
    trainer_file.write_bytes(intact)
    tensors = load_file(str(trainer_file))
    del tensors["actor_optimizer.0.exp_avg"]
    save_file(tensors, str(trainer_file))
    with pytest.raises(SystemExit, match="trainer.safetensors: its bytes differ from the SHA-256 recorded in config.json"):
        train(dataset, out, 40, "--resume")
    config_file = out / "checkpoint" / "config.json"
    config = json.loads(config_file.read_text())
    del config["sha256"]  # as in a checkpoint written before checksums were recorded
    config_file.write_text(json.dumps(config))
    with pytest.raises(SystemExit, match=r"trainer.safetensors: .*optimiser 'actor_optimizer'.*lacking \{0: \['exp_avg'\]\}"):
        train(dataset, out, 40, "--resume")
    assert (out / "command.txt").read_text() == commands and (out / "logs" / "progress.csv").is_file()


@pytest.mark.slow
def test_init_from_forks_a_run_with_new_hyperparameters(dataset, tmp_path):
    """--init-from starts a new run from another run's checkpoint: its update count goes on,
    the --set changes reach the config and the optimisers, the parent's files stay as they
    were; an architecture change, a weight average switched on or off, a --steps the parent
    already has, a folder without trainer state or an --out inside the parent are refused; a
    fork killed before its first checkpoint restarts with --resume and keeps what it wrote."""
    import argparse

    from sb3_latent.bfm.buffer import OfflineReplay
    from sb3_latent.bfm.fb import FBModel as FB
    from sb3_latent.bfm.fb import FBTrainer
    from sb3_latent.bfm.train import _restore, load_dataset

    parent = tmp_path / "parent"
    train(dataset, parent, 20)
    parent_files = {path: path.read_bytes() for path in (parent / "checkpoint").iterdir()}
    fork = tmp_path / "fork"
    fork_args = ("--init-from", str(parent / "checkpoint"), "--set", "discount=0.998", "--set", "lr_forward=1e-4")
    train(dataset, fork, 40, *fork_args)
    assert {path: path.read_bytes() for path in (parent / "checkpoint").iterdir()} == parent_files
    forked = load_bfm(fork / "checkpoint")
    assert forked.config.discount == 0.998 and forked.config.lr_forward == 1e-4 and forked.config.hidden_dim == 32
    with (fork / "zero_shot.csv").open() as f:
        assert [r["updates"] for r in csv.DictReader(f)] == ["40", "40"]  # the fork's own curve
    assert (fork / "command.txt").read_text().startswith(f"# initialised from {parent / 'checkpoint'} at 20 updates")

    # What the fork starts from: the parent's state, with the new learning rate in the optimiser.
    data = load_dataset([str(dataset)], None, "pointmass_maze")
    replay = OfflineReplay(data["observation"], data["action"], data["next_observation"], data["discount"])
    exported = load_bfm(parent / "checkpoint")
    args = argparse.Namespace(domain="pointmass_maze", seed=0, compile=False, precision="fp32", device="cpu", steps=40)
    config = dataclasses.replace(exported.config, discount=0.998, lr_forward=1e-4)
    _, trainer = _restore(FB, FBTrainer, parent / "checkpoint", exported, config, args, replay)
    assert trainer.num_updates == 20 and [g["lr"] for g in trainer.fb_optimizer.param_groups] == [
        1e-4,
        exported.config.lr_backward,
    ]

    with pytest.raises(SystemExit, match=r"not the architecture: \{'hidden_dim': \(32, 64\)\}"):
        train(dataset, tmp_path / "wider", 40, "--init-from", str(parent / "checkpoint"), "--set", "hidden_dim=64")
    with pytest.raises(SystemExit, match="weight_ema 0.999 -> 0.0 turns the weight average on or off"):
        train(dataset, tmp_path / "no_ema", 40, "--init-from", str(parent / "checkpoint"), "--set", "weight_ema=0")
    with pytest.raises(SystemExit, match="--steps 20 is the total update count"):
        train(dataset, tmp_path / "short", 20, "--init-from", str(parent / "checkpoint"))
    with pytest.raises(SystemExit, match="is a run folder, not its checkpoint"):
        train(dataset, tmp_path / "from_run", 40, "--init-from", str(parent))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="--init-from: .*empty holds no model"):
        train(dataset, tmp_path / "from_empty", 40, "--init-from", str(tmp_path / "empty"))
    with pytest.raises(SystemExit, match="is a model's checkpoint folder"):
        train(dataset, parent / "checkpoint", 40, "--init-from", str(parent / "checkpoint"))
    with pytest.raises(SystemExit, match="is a model's checkpoint folder"):
        train(dataset, parent / "checkpoint" / "nested", 40, "--init-from", str(parent / "checkpoint"))
    with pytest.raises(SystemExit, match="is OUT's own checkpoint"):
        train(dataset, parent, 40, "--init-from", str(parent / "checkpoint"), "--resume")
    assert {path: path.read_bytes() for path in (parent / "checkpoint").iterdir()} == parent_files

    # A fork killed before its first checkpoint: the restart keeps the first attempt's command and log.
    killed = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt), mock.patch.object(FB, "save", side_effect=KeyboardInterrupt):
        train(dataset, killed, 40, *fork_args)
    first_log = (killed / "logs" / "progress.csv").read_text()
    train(dataset, killed, 40, *fork_args, "--resume")
    assert (killed / "logs" / "progress_until_20.csv").read_text() == first_log
    # The killed attempt's evaluation at 40 is kept aside; the curve holds the new one once.
    with (killed / "zero_shot_after_20.csv").open() as f:
        assert [r["updates"] for r in csv.DictReader(f)] == ["40", "40"]
    with (killed / "zero_shot.csv").open() as f:
        assert [r["updates"] for r in csv.DictReader(f)] == ["40", "40"]
    commands = (killed / "command.txt").read_text().splitlines()
    assert [line.startswith("# initialised from") for line in commands] == [True, False, True, False]
    assert load_bfm(killed / "checkpoint").config.discount == 0.998


def test_init_from_an_export_continues_its_training(dataset, tmp_path):
    """--init-from an exported model (no trainer state): 0 updates export the same model (weights,
    whitening, inference buffer, so the same z_r and actions) with its lineage; a few updates
    stay finite and move the weights from fresh optimisers; the lineage counts every run and
    its commands through a resume; a bad lineage in config.json is named."""
    import argparse

    from sb3_latent.bfm.buffer import OfflineReplay
    from sb3_latent.bfm.train import _continue, load_dataset
    from sb3_latent.bfm.zero_shot import infer_task_z

    train(dataset, tmp_path / "parent", 20)
    frozen = export_model(tmp_path / "parent" / "checkpoint", tmp_path / "frozen", inference_buffer_size=60)
    original = load_bfm(frozen)
    assert original.lineage["updates"] == 20 and original.lineage["runs"][0]["updates_before"] == 0
    data_command = "python -m sb3_latent.data.collect --domain pointmass_maze --explorer hold"

    train(dataset, tmp_path / "zero", 20, "--init-from", str(frozen), "--data-command", data_command)
    same = load_bfm(tmp_path / "zero" / "checkpoint")
    for key, value in original.state_dict().items():
        assert torch.equal(same.state_dict()[key], value), key
    assert len(same.inference_buffer) == 60
    task = "sb3_latent/pointmass_maze-reach_top_left-v0"
    z = infer_task_z(original, task)
    assert torch.equal(infer_task_z(same, task), z)
    obs = original.inference_buffer.observation[:16]
    assert torch.equal(same.act(obs, z), original.act(obs, z))
    runs = same.lineage["runs"]
    assert same.lineage["updates"] == 20 and [(r["updates_before"], r["updates_after"]) for r in runs] == [(0, 20), (20, 20)]
    assert runs[1]["data_command"] == data_command and runs[1]["init_from"] == str(frozen)

    # What a continuation starts from: the export's weights everywhere, no optimiser state.
    data = load_dataset([str(dataset)], None, "pointmass_maze")
    replay = OfflineReplay(data["observation"], data["action"], data["next_observation"], data["discount"])
    args = argparse.Namespace(domain="pointmass_maze", seed=0, compile=False, precision="fp32", device="cpu", steps=30)
    _, trainer = _continue(FBModel, FBTrainer, frozen, original, original.config, args, replay)
    assert trainer.num_updates == 20 and not trainer.fb_optimizer.state and not trainer.actor_optimizer.state
    for online, target in (
        (trainer.model.forward_net, trainer.target_forward),
        (trainer.model.backward_net, trainer.target_backward),
    ):
        assert all(torch.equal(a, b) for a, b in zip(online.state_dict().values(), target.state_dict().values(), strict=True))
    assert all(torch.equal(trainer.ema_model.state_dict()[k], v) for k, v in original.state_dict().items())

    out = tmp_path / "more"
    train(dataset, out, 30, "--init-from", str(frozen), "--data-command", data_command)
    moved = load_bfm(out / "checkpoint")
    assert all(torch.isfinite(v).all() for v in moved.state_dict().values())
    assert not any(torch.equal(moved.actor.state_dict()[k], v) for k, v in original.actor.state_dict().items())
    assert not torch.equal(moved.backward_cov_inv, original.backward_cov_inv)  # re-estimated once the weights moved
    train(dataset, out, 40, "--init-from", str(frozen), "--data-command", data_command, "--resume")
    lineage = load_bfm(out / "checkpoint").lineage
    assert lineage["updates"] == 40 and [(r["updates_before"], r["updates_after"]) for r in lineage["runs"]] == [
        (0, 20),
        (20, 40),
    ]
    assert len(lineage["runs"][1]["commands"]) == 2 and lineage["runs"][1]["commands"][1].endswith("--resume")

    with pytest.raises(SystemExit, match="a model of domain 'walker'; --domain is 'pointmass_maze'"):
        train(dataset, tmp_path / "walker", 10**6, "--init-from", "walker_fb")  # a shipped model, by name
    config = json.loads((frozen / "config.json").read_text())
    config["lineage"]["updates"] = 7
    (frozen / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="'lineage.updates' is 7, but its last run ends at 20"):
        load_bfm(frozen)


def test_a_fresh_restart_keeps_the_killed_attempt(dataset, tmp_path):
    """A run killed before its first checkpoint, started again without --resume (there is
    nothing to resume), keeps the first attempt's command, CSV log and evaluations."""
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt), mock.patch.object(FBModel, "save", side_effect=KeyboardInterrupt):
        train(dataset, out, 20)
    first_log = (out / "logs" / "progress.csv").read_text()
    train(dataset, out, 20)
    assert (out / "logs" / "progress_until_0.csv").read_text() == first_log
    commands = (out / "command.txt").read_text().splitlines()
    assert commands[1] == "# restarted from scratch (no checkpoint was left):" and commands[0] == commands[2]
    with (out / "zero_shot_after_0.csv").open() as f:
        assert [r["updates"] for r in csv.DictReader(f)] == ["20", "20"]
    with (out / "zero_shot.csv").open() as f:
        assert [r["updates"] for r in csv.DictReader(f)] == ["20", "20"]
