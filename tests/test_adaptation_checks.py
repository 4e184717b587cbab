"""A saved model never meets the wrong task, and numbers that would silently break adaptation are
refused (issue 37, parts 2 and 3: the algorithms' side)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import TransformReward
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent import BFMLatentEnv, LoLA, ReLA
from sb3_latent.baselines import TD3Z, TD3Init
from sb3_latent.envs import env_id
from sb3_latent.serialization import load_replay_buffer

TASK = env_id("pointmass_maze", "reach_top_left")
OTHER = env_id("pointmass_maze", "reach_bottom_right")
LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
LOLA_TINY = {"n_trajectories": 4, "n_latents_per_state": 2, "lookahead_horizon": 5}
RELA_TINY = {"buffer_size": 100, "batch_size": 8, "seed": 0}


def _rela(env, tiny_fb_path: Path, **kwargs) -> ReLA:
    return ReLA("BFMPolicy", env, bfm=str(tiny_fb_path), **{**RELA_TINY, **kwargs})


def _edit_zip_data(path: Path, **changes) -> None:
    """Rewrite the ``data`` entry of an SB3 zip with ``changes``, as a hand-edited download would."""
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    data.update(changes)
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)


def test_rela_loaded_on_another_task_is_refused(tmp_path: Path, tiny_fb_path: Path) -> None:
    model = _rela(TASK, tiny_fb_path)
    model.save(tmp_path / "r.zip")
    saved = (tmp_path / "r.zip").read_bytes()
    with pytest.raises(ValueError, match="reach_bottom_right"):
        ReLA.load(tmp_path / "r.zip", env=gym.make(OTHER))
    with pytest.raises(ValueError, match="reach_bottom_right"):
        model.set_env(gym.make(OTHER))
    with pytest.raises(ValueError, match="reach_margin"):
        ReLA.load(tmp_path / "r.zip", env=gym.make(TASK, reach_margin=0.5))
    loaded = ReLA.load(tmp_path / "r.zip", env=gym.make(TASK))  # the same task still loads
    np.testing.assert_array_equal(loaded.w_r, model.w_r)
    assert (tmp_path / "r.zip").read_bytes() == saved


def test_reward_arguments_change_the_zero_shot_latent(tiny_fb_path: Path) -> None:
    default = BFMLatentEnv(TASK, tiny_fb_path)
    wide = BFMLatentEnv(gym.make(TASK, reach_margin=0.5), tiny_fb_path)
    assert wide.reward_kwargs == {"reach_margin": 0.5}
    assert not np.allclose(default.z_r, wide.z_r)
    # ReLA infers the same w_r from the task env as the latent env does.
    np.testing.assert_allclose(_rela(gym.make(TASK, reach_margin=0.5), tiny_fb_path).w_r, wide.w_r, atol=1e-6)
    # start changes only the start states, not the reward: the same z_r.
    np.testing.assert_allclose(BFMLatentEnv(gym.make(TASK, start="uniform"), tiny_fb_path).z_r, default.z_r, atol=1e-6)


def test_lola_refuses_a_vec_env_whose_copies_differ(tiny_fb_path: Path) -> None:
    def plus_100(reward: float) -> float:
        return reward + 100.0

    mixed = [  # wrapped, another task, another margin
        lambda: TransformReward(BFMLatentEnv(TASK, tiny_fb_path), plus_100),
        lambda: BFMLatentEnv(OTHER, tiny_fb_path),
        lambda: BFMLatentEnv(gym.make(TASK, reach_margin=0.5), tiny_fb_path),
    ]
    for second in mixed:
        with pytest.raises(ValueError, match="copy 1"):
            LoLA("BFMPolicy", DummyVecEnv([lambda: BFMLatentEnv(TASK, tiny_fb_path), second]), seed=0, **LOLA_TINY)
    two = DummyVecEnv([lambda: BFMLatentEnv(TASK, tiny_fb_path)] * 2)
    assert LoLA("BFMPolicy", two, seed=0, **LOLA_TINY).adapted_task == [TASK, {}]


def test_rela_refuses_a_vec_env_of_two_tasks(tiny_fb_path: Path) -> None:
    with pytest.raises(ValueError, match="copy 1 is .*reach_bottom_right"):
        _rela(DummyVecEnv([lambda: gym.make(TASK), lambda: gym.make(OTHER)]), tiny_fb_path)


def test_lola_refuses_episodes_shorter_than_its_lookahead(tiny_fb_path: Path) -> None:
    short = gym.make(LATENT, bfm=str(tiny_fb_path), max_episode_steps=30)
    with pytest.raises(ValueError, match="lookahead_horizon"):
        LoLA("BFMPolicy", short, seed=0, **{**LOLA_TINY, "lookahead_horizon": 250})
    LoLA("BFMPolicy", short, seed=0, **{**LOLA_TINY, "lookahead_horizon": 30})  # fits


@pytest.mark.parametrize("field, value", [("gamma", 5.0), ("reset_prob", 7.0), ("n_trajectories", 0)])
def test_lola_load_checks_what_the_zip_holds(tmp_path: Path, tiny_fb_path: Path, field: str, value: float) -> None:
    LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), seed=0, **LOLA_TINY).save(tmp_path / "l.zip")
    _edit_zip_data(tmp_path / "l.zip", **{field: value})
    saved = (tmp_path / "l.zip").read_bytes()
    with pytest.raises(ValueError, match=field):
        LoLA.load(tmp_path / "l.zip", env=BFMLatentEnv(TASK, tiny_fb_path))
    assert (tmp_path / "l.zip").read_bytes() == saved


BAD_TD3 = [
    ("gamma", float("nan")),
    ("gamma", 1.5),
    ("tau", 5.0),
    ("buffer_size", 0),
    ("buffer_size", -5),
    ("batch_size", 0),
    ("policy_delay", 0),
    ("target_policy_noise", -1.0),
    ("target_noise_clip", float("inf")),
    ("train_freq", 0),
    ("train_freq", (0, "episode")),
    ("gradient_steps", 0),
    ("gradient_steps", -3),
]


@pytest.mark.parametrize("field, value", BAD_TD3)
@pytest.mark.parametrize("algo", ["rela", "td3-i", "td3-z"])
def test_td3_family_refuses_hyperparameters_that_break_it(tiny_fb_path: Path, algo: str, field: str, value: float) -> None:
    kwargs = {**RELA_TINY, field: value}
    with pytest.raises((ValueError, TypeError), match=field):
        if algo == "rela":
            _rela(TASK, tiny_fb_path, **{field: value})
        elif algo == "td3-i":
            TD3Init("BFMPolicy", TASK, bfm=str(tiny_fb_path), **kwargs)
        else:
            TD3Z("MlpPolicy", BFMLatentEnv(TASK, tiny_fb_path), **kwargs)


def test_rela_load_checks_what_the_zip_holds(tmp_path: Path, tiny_fb_path: Path) -> None:
    _rela(TASK, tiny_fb_path).save(tmp_path / "r.zip")
    _edit_zip_data(tmp_path / "r.zip", tau=5.0)
    with pytest.raises(ValueError, match="tau"):
        ReLA.load(tmp_path / "r.zip", env=gym.make(TASK))


def _negative_after_30_percent(progress_remaining: float) -> float:
    return 1e-4 if progress_remaining > 0.7 else -1e-4


def test_a_learning_rate_schedule_that_turns_negative_is_refused(tiny_fb_path: Path) -> None:
    lola = LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), learning_rate=_negative_after_30_percent, seed=0, **LOLA_TINY)
    with pytest.raises(ValueError, match="learning-rate schedule"):
        lola.learn(100)
    assert 0 < lola.num_timesteps < 100  # it ran, then stopped when the rate turned
    rela = _rela(TASK, tiny_fb_path, learning_rate=_negative_after_30_percent, warm_start_steps=0)
    with pytest.raises(ValueError, match="learning-rate schedule"):
        rela.learn(40)
    assert 0 < rela.num_timesteps < 40


def _saved_buffer(tmp_path: Path, tiny_fb_path: Path) -> tuple[ReLA, Path]:
    model = _rela(TASK, tiny_fb_path, warm_start_steps=0)
    model.learn(20)
    model.save_replay_buffer(tmp_path / "buffer.npz")
    return model, tmp_path / "buffer.npz"


def _rewrite_npz(path: Path, header_changes: dict | None = None, **arrays: np.ndarray) -> None:
    with np.load(path) as npz:
        contents = {name: npz[name] for name in npz.files}
    header = json.loads(str(contents["header"]))
    header.update(header_changes or {})
    contents.update(header=np.array(json.dumps(header)), **arrays)
    with open(path, "wb") as f:
        np.savez(f, **contents)


def test_replay_buffer_header_and_values_are_checked(tmp_path: Path, tiny_fb_path: Path) -> None:
    model, path = _saved_buffer(tmp_path, tiny_fb_path)
    with np.load(path) as npz:
        rewards = npz["rewards"]
    cases = {
        "pos": ({"pos": 10**6}, {}),
        "rows": ({"pos": 5}, {}),
        "buffer_size": ({"buffer_size": 0}, {}),
        "rewards": ({}, {"rewards": np.full_like(rewards, np.nan)}),
        "full": ({"full": "yes"}, {}),
    }
    for name, (header, arrays) in cases.items():
        case = tmp_path / f"{name}.npz"
        case.write_bytes(path.read_bytes())
        _rewrite_npz(case, header, **arrays)
        saved = case.read_bytes()
        with pytest.raises(ValueError, match=str(case.name)):
            model.load_replay_buffer(case)
        assert case.read_bytes() == saved
    model.load_replay_buffer(path)  # the untouched file still loads
    assert model.replay_buffer.pos == 20


def test_replay_buffer_of_optimized_memory_round_trips(tmp_path: Path, tiny_fb_path: Path) -> None:
    """The check accepts the extra next-observation row that ``optimize_memory_usage`` stores."""
    model = TD3Z(
        "MlpPolicy",
        BFMLatentEnv(TASK, tiny_fb_path),
        learning_starts=0,
        optimize_memory_usage=True,
        replay_buffer_kwargs={"handle_timeout_termination": False},
        **RELA_TINY,
    )
    model.learn(10)
    model.save_replay_buffer(tmp_path / "b.npz")
    buffer = load_replay_buffer(tmp_path / "b.npz", model.observation_space, model.action_space, "cpu", 1)
    np.testing.assert_array_equal(buffer.observations[:11], model.replay_buffer.observations[:11])
