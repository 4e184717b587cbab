"""Bad numbers and bad input stop with a clear error, and nothing saved before is changed
(issue 21: one test, or a few, per defect found by a hostile try of the package)."""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.wrappers import TransformObservation, TransformReward
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent import BFMLatentEnv, LoLA, ReLA
from sb3_latent.baselines import TD3Init
from sb3_latent.bfm import (
    CheckpointError,
    FBConfig,
    FBModel,
    FBTrainer,
    HILPConfig,
    HILPModel,
    HILPTrainer,
    PSMConfig,
    PSMModel,
    PSMTrainer,
    TransitionBatch,
    evaluate_latents,
    load_bfm,
)
from sb3_latent.bfm.checkpoint import file_sha256, recover_interrupted_save
from sb3_latent.bfm.train import main as train_main
from sb3_latent.data.collect import CollectConfig, collect
from sb3_latent.data.exorl import load_transitions, read_episode
from sb3_latent.envs import TASKS, env_id, relabel

TASK = env_id("pointmass_maze", "reach_top_left")
LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
TINY_SET = [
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
LOLA_TINY = {"n_trajectories": 4, "n_latents_per_state": 2, "lookahead_horizon": 5}


def folder_bytes(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones included), by relative path: what "unchanged" compares."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def clean_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    collect(CollectConfig("pointmass_maze", "hold", episodes=3, out=root, start="uniform", episode_length=100), progress=False)
    return root / "point_mass_maze" / "hold_uniform" / "buffer"


def poison(buffer: Path, value: float, rows: slice) -> Path:
    """Write ``value`` into ``observation[rows]`` of the first episode of ``buffer``, in place."""
    file = sorted(buffer.glob("*.npz"))[0]
    episode = read_episode(file)
    arrays = {key: getattr(episode, key) for key in ("observation", "action", "reward", "discount", "physics")}
    arrays["observation"][rows] = value
    np.savez(file, **arrays)
    return file


def pretrain(dataset: Path, out: Path, steps: int, *extra: str) -> None:
    train_main(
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
            "10",
            "--eval-tasks",
            "none",
            "--log-every",
            "10",
            *TINY_SET,
            *extra,
        ]
    )


# -- 1. pretraining never saves a NaN model ------------------------------------------------
def test_pretraining_on_absurd_data_stops_and_keeps_the_last_good_checkpoint(clean_dataset, tmp_path):
    dataset = tmp_path / "buffer"
    shutil.copytree(clean_dataset, dataset)
    out = tmp_path / "run"
    pretrain(dataset, out, 10)
    saved = folder_bytes(out / "checkpoint")
    # One episode in three turns absurd: every batch of 32 holds some of its rows.
    file = poison(dataset, 1e30, slice(0, None))
    with pytest.warns(UserWarning, match=file.name):  # the loader names the outliers
        with pytest.raises(SystemExit, match="update 11: fb_loss"):
            pretrain(dataset, out, 200, "--resume")
    assert folder_bytes(out / "checkpoint") == saved


def test_the_dataset_loader_warns_about_outliers(clean_dataset, tmp_path):
    dataset = tmp_path / "buffer"
    shutil.copytree(clean_dataset, dataset)
    file = poison(dataset, 1e7, slice(5, 7))
    with pytest.warns(UserWarning, match=rf"{file.name}: 'observation' row 5 \(and 1 more\)"):
        load_transitions(dataset)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_transitions(clean_dataset)


@pytest.mark.parametrize("value", ["discount=nan", "discount=1.5", "batch_size=0", "lr_actor=inf", "tau=0", "z_dim=-3"])
def test_set_values_outside_their_domain_stop_before_the_data_is_read(value, tmp_path):
    field = value.split("=")[0]
    with pytest.raises(SystemExit, match=rf"--set: FBConfig\.{field}"):  # the dataset does not even exist
        pretrain(tmp_path / "no_dataset", tmp_path / "run", 10, "--set", value)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "model_cls, trainer_cls, config",
    [
        (FBModel, FBTrainer, FBConfig(z_dim=8, hidden_dim=32, embedding_dim=16, backward_hidden_dim=32, batch_size=16)),
        (HILPModel, HILPTrainer, HILPConfig(z_dim=8, hidden_dim=32, embedding_dim=16, feature_hidden_dim=32, batch_size=16)),
        (
            PSMModel,
            PSMTrainer,
            PSMConfig(
                z_dim=8,
                hidden_dim=32,
                embedding_dim=16,
                feature_hidden_dim=32,
                batch_size=16,
                codebook_size=8,
                basis_dim=8,
                feature_steps=0,
            ),
        ),
    ],
    ids=["fb", "hilp", "psm"],
)
def test_trainers_skip_non_finite_updates_and_stop_after_a_run_of_them(model_cls, trainer_cls, config):
    torch.manual_seed(0)
    trainer = trainer_cls(model_cls(4, 2, config), seed=0)
    obs = torch.rand(16, 4)
    batch = TransitionBatch(obs, torch.rand(16, 2) * 2 - 1, torch.rand(16, 4), torch.ones(16), future_obs=torch.rand(16, 4))
    trainer.update(batch)
    weights = copy.deepcopy(trainer.state_tensors())
    bad = batch._replace(obs=obs.clone().index_fill_(0, torch.tensor([3]), 1e30))
    assert trainer.update(bad) == {}
    assert trainer.num_updates == 1 and sum(trainer.nonfinite_steps.values()) == 1
    after = trainer.state_tensors()
    assert all(torch.equal(after[k], v) for k, v in weights.items() if k != "generator_state")
    with pytest.raises(FloatingPointError, match=r"update 2: \w+_loss"):  # NonFiniteTrainingError
        for _ in range(trainer.max_nonfinite_in_a_row):
            trainer.update(bad)
    assert trainer.update(batch) and trainer.num_updates == 2  # a finite batch trains again


def test_a_non_finite_model_is_never_saved_over_a_checkpoint(tiny_fb_path, tmp_path):
    path = tmp_path / "checkpoint"
    shutil.copytree(tiny_fb_path, path)
    saved = folder_bytes(tmp_path)
    model = load_bfm(path)
    with torch.no_grad():
        next(model.actor.parameters()).view(-1)[0] = float("nan")  # a diverged actor
    with pytest.raises(CheckpointError, match="model.safetensors.*non-finite"):
        model.save(path)
    assert folder_bytes(tmp_path) == saved


# -- 2. every env refuses non-finite actions and restore states ------------------------------
DOMAINS = sorted(TASKS)


def make_env(domain: str, batched: bool):
    id = env_id(domain, TASKS[domain][0])
    return gym.make_vec(id, num_envs=2) if batched else gym.make(id).unwrapped


@pytest.mark.parametrize("batched", [False, True], ids=["single", "batched"])
@pytest.mark.parametrize("domain", DOMAINS)
def test_envs_refuse_non_finite_actions_and_states(domain, batched):
    env = make_env(domain, batched)
    env.reset(seed=0)
    state, action = env.get_state(), np.zeros(env.action_space.shape, np.float32)
    for entry in (np.nan, np.inf, -np.inf):
        bad_action, bad_state = action.copy(), state.copy()
        bad_action.flat[-1], bad_state.flat[-1] = entry, entry
        with pytest.raises(ValueError, match="action"):
            env.step(bad_action)
        with pytest.raises(ValueError, match="state"):
            env.reset(options={"state": bad_state})
    for bad_action in (np.zeros(action.size + 1, np.float32), np.full(action.shape, "0.1"), action + 1j):
        with pytest.raises(ValueError, match="action"):
            env.step(bad_action)
    np.testing.assert_array_equal(env.get_state(), state)  # nothing was stepped or restored
    env.close()


@pytest.mark.parametrize(("entry", "refusal"), [(float("nan"), "non-finite"), (0.0, "norm")])
def test_a_latent_off_the_sphere_scores_no_return(tiny_fb_path, entry, refusal):
    bfm = load_bfm(tiny_fb_path)
    z = torch.full((bfm.z_dim,), entry)
    with pytest.raises(ValueError, match=refusal):
        evaluate_latents(bfm, TASK, z, n_episodes=2)
    many = bfm.sample_z(2)
    many[1] = z
    with pytest.raises(ValueError, match=rf"{refusal}.*row\(s\) \[1\]"):
        evaluate_latents(bfm, TASK, many, n_episodes=2)
    env = BFMLatentEnv(gym.make(TASK), bfm=bfm)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=refusal):
        env.step(z.numpy())
    for bad in (0, 2.5, "2"):
        with pytest.raises(ValueError, match="n_episodes"):
            evaluate_latents(bfm, TASK, bfm.sample_z(1)[0], n_episodes=bad)


@pytest.mark.parametrize("batched", [False, True], ids=["single", "batched"])
@pytest.mark.parametrize("domain", DOMAINS)
def test_property_any_non_finite_entry_raises_and_any_finite_one_steps(domain, batched):
    env = make_env(domain, batched)
    env.reset(seed=0)
    start, action_shape = env.get_state(), env.action_space.shape
    entries = st.sampled_from([np.nan, np.inf, -np.inf])

    @settings(max_examples=25, deadline=None, derandomize=True)
    @given(data=st.data())
    def check(data):
        # A restore state near a start state (a far one can be a finite but unstable physics state).
        shift = data.draw(st.lists(st.floats(-0.01, 0.01), min_size=start.size, max_size=start.size))
        state = start + np.asarray(shift).reshape(start.shape)
        action = np.asarray(
            data.draw(st.lists(st.floats(-1, 1), min_size=int(np.prod(action_shape)), max_size=int(np.prod(action_shape)))),
            np.float32,
        ).reshape(action_shape)
        bad_state, bad_action = data.draw(st.booleans()), data.draw(st.booleans())
        if bad_state:
            state.flat[data.draw(st.integers(0, state.size - 1))] = data.draw(entries)
        if bad_action:
            action.flat[data.draw(st.integers(0, action.size - 1))] = data.draw(entries)
        if bad_state:
            with pytest.raises(ValueError, match="state"):
                env.reset(options={"state": state})
            return
        env.reset(options={"state": state})
        if bad_action:
            with pytest.raises(ValueError, match="action"):
                env.step(action)
            return
        obs, reward, *_ = env.step(action)
        assert np.isfinite(obs).all() and np.isfinite(reward).all()

    check()
    env.close()


def test_relabel_refuses_non_finite_states(tiny_fb_path):
    buffer = load_bfm(tiny_fb_path).inference_buffer
    states = buffer.next_physics.copy()
    states[7, 1] = np.nan
    with pytest.raises(ValueError, match="physics_states.*row 7"):
        relabel(TASK, states, buffer.action)


# -- 3. wrappers that an algorithm would bypass are refused -----------------------------------
def plus_100(reward: float) -> float:
    return reward + 100.0


def test_lola_refuses_wrappers_its_rollouts_bypass(tiny_fb_path):
    latent = BFMLatentEnv(TASK, tiny_fb_path)
    for env, wrapper in [
        (TransformReward(latent, plus_100), "TransformReward"),
        (
            BFMLatentEnv(
                TransformObservation(gym.make(TASK), lambda o: 2 * o, gym.make(TASK).observation_space), tiny_fb_path
            ),
            "TransformObservation",
        ),
        (VecNormalize(DummyVecEnv([lambda: latent])), "VecNormalize"),
    ]:
        with pytest.raises(ValueError, match=wrapper):
            LoLA("BFMPolicy", env, seed=0, **LOLA_TINY)
    # What changes nothing is fine: Monitor, and gym.make's TimeLimit / OrderEnforcing / env checker.
    LoLA("BFMPolicy", Monitor(gym.make(LATENT, bfm=str(tiny_fb_path))), seed=0, **LOLA_TINY)


@pytest.mark.parametrize("algo", [ReLA, TD3Init], ids=["rela", "td3_init"])
def test_rela_and_baselines_refuse_wrappers_around_a_latent_env_and_honour_the_task_env_s(algo, tiny_fb_path):
    with pytest.raises(ValueError, match="TransformReward"):
        algo("BFMPolicy", TransformReward(BFMLatentEnv(TASK, tiny_fb_path), plus_100), buffer_size=100, batch_size=8)
    model = algo(
        "BFMPolicy", BFMLatentEnv(TransformReward(gym.make(TASK), plus_100), tiny_fb_path), buffer_size=100, batch_size=8
    )
    model.env.reset()
    _, reward, _, _ = model.env.step(np.zeros((1, 2), np.float32))
    assert reward[0] >= 100.0


# -- 4. LoLA's hyperparameters -------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"gamma": float("nan")}, "gamma"),
        ({"gamma": 1.5}, "gamma"),
        ({"gamma": 0.0}, "gamma"),
        ({"learning_rate": float("inf")}, "learning_rate"),
        ({"learning_rate": -0.1}, "learning_rate"),
        ({"learning_rate": lambda _: float("nan")}, "learning_rate"),
    ],
)
def test_lola_refuses_hyperparameters_that_break_it(kwargs, name, tiny_fb_path):
    with pytest.raises(ValueError, match=name):
        LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), seed=0, **LOLA_TINY, **kwargs)


def test_lola_refuses_a_bfm_whose_discount_is_not_a_discount(tiny_fb_path):
    bfm = load_bfm(tiny_fb_path)
    bfm.config.discount = float("nan")  # a model built in memory and edited: its config is not checked again
    with pytest.raises(ValueError, match="discount"):
        LoLA("BFMPolicy", BFMLatentEnv(TASK, bfm), seed=0, **LOLA_TINY)


def test_lola_rolls_back_a_step_that_makes_mu_non_finite_and_warns_after_a_run(tiny_fb_path, tmp_path):
    model = LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), seed=0, **LOLA_TINY)
    model.learn(model.n_trajectories * model.lookahead_horizon)
    model.save(tmp_path / "lola.zip")
    saved = (tmp_path / "lola.zip").read_bytes()
    mu, log_std = model.policy.mu.detach().clone(), model.policy.log_std.detach().clone()
    latents = model.policy.sample_latents(2, 2)
    returns = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    model.policy.optimizer.param_groups[0]["lr"] = float("inf")  # what a schedule gone wrong would do
    skipped = model.skipped_updates
    assert not model.update_from_returns(latents, returns)
    assert torch.equal(model.policy.mu, mu) and torch.equal(model.policy.log_std, log_std)
    assert model.skipped_updates == skipped + 1
    with pytest.warns(UserWarning, match="updates were skipped"):
        for _ in range(model.warn_after_skips):
            model.update_from_returns(latents, returns)
    with torch.no_grad():
        model.policy.mu[0] = float("nan")
    with pytest.raises(ValueError, match="mu"):
        model.save(tmp_path / "lola.zip")
    assert (tmp_path / "lola.zip").read_bytes() == saved


# -- 5. ReLA keeps no non-finite transition, and no actor step follows a skipped critic step ----
class NaNRewardAt(gym.Wrapper):
    """The task env with a NaN reward at one step (a broken reward function)."""

    def __init__(self, env: gym.Env, step: int) -> None:
        super().__init__(env)
        self.at, self.count = step, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.count += 1
        return obs, float("nan") if self.count == self.at else reward, terminated, truncated, info


def test_rela_drops_non_finite_transitions_and_never_steps_z_on_a_skipped_critic_step(tiny_fb_path):
    model = ReLA("BFMPolicy", NaNRewardAt(gym.make(TASK), 5), bfm=str(tiny_fb_path), buffer_size=100, batch_size=8, seed=0)
    with pytest.warns(UserWarning, match="not stored in the replay buffer"):
        model.learn(20)
    buffer = model.replay_buffer
    assert buffer.size() == 19 and np.isfinite(buffer.rewards[: buffer.size()]).all()
    assert model.nonfinite_dropped_transitions == 1 and model._nonfinite_skips == {"critic": 0, "actor": 0}
    # A NaN reward that got in anyway (a buffer loaded from elsewhere): the critic step is skipped, z stays.
    buffer.rewards[: buffer.size()] = np.nan
    z = model.z
    model.train(gradient_steps=3, batch_size=8)
    np.testing.assert_array_equal(model.z, z)
    assert model._nonfinite_skips == {"critic": 3, "actor": 0}


# -- 6. CLIs: one line on stderr, exit status 2, checks before the data is read -------------------
def run_command(main, argv, capsys) -> str:
    from sb3_latent.cli import run_cli

    with pytest.raises(SystemExit) as exit_info:
        run_cli(main, argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_cli_bad_numbers_are_refused_before_the_data_is_read(tmp_path, capsys):
    base = ["--model", "fb", "--domain", "pointmass_maze", "--dataset", str(tmp_path / "none"), "--out", str(tmp_path / "run")]
    for flag, value in [
        ("--checkpoint-every", "0"),
        ("--steps", "-5"),
        ("--eval-every", "0"),
        ("--log-every", "0"),
        ("--eval-episodes", "0"),
        ("--max-episodes", "0"),
    ]:
        argv = [*base, "--steps", "10", flag, value] if flag != "--steps" else [*base, flag, value]
        err = run_command(train_main, argv, capsys)
        assert flag in err and len(err.strip().splitlines()) == 1  # one line, not argparse's usage block
    assert not (tmp_path / "run").exists()


def test_cli_errors_are_one_line_unless_debug(tmp_path, capsys):
    argv = [
        "--model",
        "fb",
        "--domain",
        "pointmass_maze",
        "--dataset",
        str(tmp_path / "none"),
        "--steps",
        "10",
        "--out",
        str(tmp_path / "run"),
    ]
    err = run_command(train_main, argv, capsys)
    assert len(err.strip().splitlines()) == 1 and "none" in err and "--debug" in err
    from sb3_latent.cli import run_cli

    with pytest.raises(ValueError, match="none"):  # DatasetError, with its traceback
        run_cli(train_main, [*argv, "--debug"])


@pytest.mark.parametrize(
    "module, argv",
    [
        ("sb3_latent.bfm.export", ["{tmp}/no_checkpoint", "{tmp}/out"]),
        ("sb3_latent.data.coverage", ["{tmp}/no_dataset"]),
        (
            "sb3_latent.data.collect",
            ["--domain", "walker", "--explorer", "random", "--episodes", "1", "--out", "{tmp}", "--start", "uniform"],
        ),
        ("sb3_latent.data.collect", ["--domain", "walker", "--explorer", "random", "--episodes", "-1", "--out", "{tmp}"]),
    ],
)
def test_package_clis_print_one_line_and_exit_2(module, argv, tmp_path, capsys):
    import importlib

    main = importlib.import_module(module).main
    err = run_command(main, [arg.format(tmp=tmp_path) for arg in argv], capsys)
    assert len(err.strip().splitlines()) == 1


def test_the_zoo_cli_prints_one_line_and_exits_2(monkeypatch, capsys):
    from sb3_latent.zoo import run_zoo_script

    def script():
        raise ValueError("LoLA: learning_rate must be finite")

    monkeypatch.setattr(sys, "argv", ["train.py", "--algo", "lola", "--env", LATENT])
    with pytest.raises(SystemExit) as exit_info:
        run_zoo_script(script, default_config=False)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "learning_rate" in err and len(err.strip().splitlines()) == 1
    monkeypatch.setattr(sys, "argv", ["train.py", "--algo", "lola", "--env", LATENT, "--debug"])
    with pytest.raises(ValueError, match="learning_rate"):
        run_zoo_script(script, default_config=False)


def test_a_benchmark_cli_prints_one_line_and_exits_2(tmp_path, capsys, load_benchmark):
    err = run_command(load_benchmark("rank_sweep").main, [str(tmp_path / "runs.csv")], capsys)
    assert "runs.csv" in err


def test_the_real_entry_point_exits_2_without_a_traceback(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "sb3_latent.bfm.export", str(tmp_path / "none"), str(tmp_path / "out")],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("sb3_latent.bfm.export: error:")


# -- 7. checkpoints and zips ----------------------------------------------------------------
def test_a_checkpoint_without_sha256_loads_with_a_warning(tiny_fb_path, tmp_path):
    path = tmp_path / "checkpoint"
    shutil.copytree(tiny_fb_path, path)
    config = json.loads((path / "config.json").read_text())
    del config["sha256"]
    (path / "config.json").write_text(json.dumps(config))
    saved = folder_bytes(path)
    with pytest.warns(UserWarning, match="model.safetensors.*SHA-256"):
        load_bfm(path)
    assert folder_bytes(path) == saved
    assert "sha256" in json.loads((tiny_fb_path / "config.json").read_text())  # every save records it


def test_a_killed_save_leaves_no_orphan_after_the_next_save_or_resume(tiny_fb_path, tmp_path):
    path = tmp_path / "checkpoint"
    shutil.copytree(tiny_fb_path, path)
    for cleaner in (lambda: load_bfm(path).save(path), lambda: recover_interrupted_save(path)):
        orphan = tmp_path / ".checkpoint.k1ll3d00"  # what mkdtemp had made when the save was killed
        orphan.mkdir()
        (orphan / "model.safetensors").write_bytes(b"half")
        cleaner()
        assert not orphan.exists()
    mine = tmp_path / ".checkpoint.notes"  # not a temporary folder of a save: kept
    mine.mkdir()
    recover_interrupted_save(path)
    assert mine.exists() and load_bfm(path) is not None


def test_non_finite_weights_are_refused_at_load_naming_the_tensor(tiny_fb_path, tmp_path):
    path = tmp_path / "checkpoint"
    shutil.copytree(tiny_fb_path, path)
    weights = load_file(path / "model.safetensors")
    name = sorted(weights)[0]
    weights[name] = weights[name].clone().fill_(float("inf"))
    save_file(weights, path / "model.safetensors")
    config = json.loads((path / "config.json").read_text())
    config["sha256"]["model.safetensors"] = file_sha256(path / "model.safetensors")  # a consistent edit: the checksum passes
    (path / "config.json").write_text(json.dumps(config))
    saved = folder_bytes(path)
    with pytest.raises(CheckpointError, match=name):
        load_bfm(path)
    with pytest.raises(CheckpointError, match=name):
        BFMLatentEnv(TASK, path)  # named as the weights' fault, not the reward's
    assert folder_bytes(path) == saved


@pytest.mark.parametrize("damage", ["truncate", "no_data"])
def test_a_damaged_algorithm_zip_names_its_path(damage, tiny_fb_path, tmp_path):
    model = LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), seed=0, **LOLA_TINY)
    path = tmp_path / "lola.zip"
    model.save(path)
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    else:
        with zipfile.ZipFile(tmp_path / "lola.zip", "w") as archive:
            archive.writestr("policy.pth", b"")
    saved = path.read_bytes()
    with pytest.raises(ValueError, match="lola.zip"):
        LoLA.load(path, env=BFMLatentEnv(TASK, tiny_fb_path))
    assert path.read_bytes() == saved
