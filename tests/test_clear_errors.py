"""Bad input through the commands and the Python API ends in one error that names it (issue 37,
part 5): a line on stderr and exit status 2 from the zoo commands, a ``ValueError`` or
``TypeError`` naming the argument from Python, never a traceback from deep inside SB3 or rl-zoo3."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import TransformReward
from rl_zoo3.enjoy import enjoy as zoo_enjoy
from rl_zoo3.train import train as zoo_train

from sb3_latent import BFMLatentEnv, LoLA, ReLA
from sb3_latent.envs import env_id, register_task
from sb3_latent.zoo import run_zoo_script

TASK = env_id("pointmass_maze", "reach_top_left")
LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"


def zoo_error(script, argv: list[str], monkeypatch, capsys, cwd: Path) -> str:
    """Run ``script`` as our zoo command in ``cwd``: it must stop with status 2 and print one line."""
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", ["zoo", *argv])
    with pytest.raises(SystemExit) as exit_info:
        run_zoo_script(script, default_config=script is zoo_train)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--algo", "lola"], "--env"),  # rl-zoo3 would fall back on CartPole-v1
        (["--algo", "nosuch", "--env", LATENT], "--algo"),
        (["--algo", "lola", "--env", LATENT, "--seed", "abc"], "--seed"),
        (["--algo", "lola", "--env", LATENT, "-n", "10", "-params", "policy_kwargs:dict(log_std_init=100)"], "log_std_init"),
        (["--algo", "rela", "--env", TASK, "-n", "10", "-params", "train_freq:0"], "train_freq"),
        (["--algo", "rela", "--env", TASK, "-n", "10", "-params", "policy_delay:0"], "policy_delay"),
    ],
)
def test_zoo_train_names_the_bad_argument_in_one_line(argv, named, monkeypatch, capsys, tmp_path):
    assert named in zoo_error(zoo_train, [*argv, "--log-folder", str(tmp_path / "logs")], monkeypatch, capsys, tmp_path)


def test_zoo_train_reports_a_config_that_does_not_parse(monkeypatch, capsys, tmp_path):
    (tmp_path / "bad.yml").write_text("lola: [1, 2\n")
    err = zoo_error(zoo_train, ["--algo", "lola", "--env", LATENT, "-conf", "bad.yml"], monkeypatch, capsys, tmp_path)
    assert "bad.yml, line 2" in err


def test_zoo_enjoy_names_a_missing_folder_in_one_line(monkeypatch, capsys, tmp_path):
    err = zoo_error(zoo_enjoy, ["--algo", "lola", "--env", LATENT, "-f", "nowhere"], monkeypatch, capsys, tmp_path)
    assert "nowhere/lola" in err


@pytest.fixture
def lola(tiny_fb_path) -> LoLA:
    return LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), n_trajectories=10, lookahead_horizon=20)


@pytest.mark.parametrize("bad", ["100", 2.5, -1, None])
def test_learn_refuses_a_number_of_steps_that_is_not_a_whole_number(lola, tiny_fb_path, bad):
    rela = ReLA("BFMPolicy", TASK, bfm=str(tiny_fb_path), buffer_size=100, batch_size=8)
    for model in (lola, rela):
        with pytest.raises((TypeError, ValueError), match="total_timesteps"):
            model.learn(bad)
        assert model.num_timesteps == 0


def test_learn_takes_a_whole_float(lola):
    lola.learn(4e2)  # SB3 examples write learn(1e5)
    assert lola.num_timesteps == 400


@pytest.mark.parametrize("bad", ["abc", 2.5, -1, 2**40])
def test_a_bad_seed_is_named(tiny_fb_path, bad):
    with pytest.raises((TypeError, ValueError), match="seed"):
        LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), seed=bad)
    with pytest.raises((TypeError, ValueError), match="seed"):
        ReLA("BFMPolicy", TASK, bfm=str(tiny_fb_path), seed=bad)


@pytest.mark.parametrize("bad", [100.0, -30.0, float("nan"), "0.5"])
def test_lola_refuses_a_log_std_its_samples_cannot_hold(tiny_fb_path, bad):
    with pytest.raises(ValueError, match="log_std_init"):
        LoLA("BFMPolicy", BFMLatentEnv(TASK, tiny_fb_path), policy_kwargs={"log_std_init": bad})


def test_a_reward_beyond_float32_is_named_as_such():
    id = register_task("pointmass_maze", "test_huge_reward", lambda physics, action: 1e300)
    env = gym.make(id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"1e\+300.*float32"):
        env.step(np.zeros(2))


def test_rela_whose_every_reward_overflows_stops_with_a_named_error(tiny_fb_path):
    model = ReLA(
        "BFMPolicy", TransformReward(gym.make(TASK), lambda r: 1e300), bfm=str(tiny_fb_path), buffer_size=100, batch_size=8
    )
    with pytest.warns(UserWarning, match="float32"), pytest.raises(FloatingPointError, match="replay buffer is empty"):
        model.learn(20)
