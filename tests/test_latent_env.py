import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import TD3

import sb3_latent  # noqa: F401
from sb3_latent import BFMLatentEnv
from sb3_latent.bfm import (
    CheckpointError,
    evaluate_latents,
    infer_task_z,
    task_reward_weights,
)
from sb3_latent.bfm.pretrained import DEFAULT_PRETRAINED, PRETRAINED_DIR
from sb3_latent.latent_env import latent_env_id

TASK = "sb3_latent/pointmass_maze-reach_top_left-v0"
LATENT = latent_env_id("pointmass_maze", "reach_top_left")
SHIPPED = (PRETRAINED_DIR / "pointmass_maze_fb" / "config.json").is_file()


def test_spaces_and_latents(tiny_fb_path):
    env = BFMLatentEnv(TASK, tiny_fb_path)
    bfm = env.bfm
    assert env.action_space == gym.spaces.Box(-1, 1, (8,), np.float32)
    assert env.observation_space == env.task_env.observation_space
    assert env.task_id == TASK and env.bfm_path == str(tiny_fb_path)
    for vector in (env.w_r, env.z_r, env.z_r_action):
        assert vector.shape == (8,) and vector.dtype == np.float32
    np.testing.assert_allclose(env.w_r, task_reward_weights(bfm, TASK).numpy(), rtol=1e-6)
    np.testing.assert_allclose(env.z_r, infer_task_z(bfm, TASK).numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(env.z_r), np.sqrt(8), rtol=1e-5)
    assert env.action_space.contains(env.z_r_action)
    np.testing.assert_allclose(bfm.project_z(env.z_r_action).numpy(), env.z_r, rtol=1e-5, atol=1e-6)


def test_step_runs_the_latent_policy(tiny_fb_path):
    env = BFMLatentEnv(TASK, tiny_fb_path)
    obs, _ = env.reset(seed=3)
    reference = gym.make(TASK)
    ref_obs, _ = reference.reset(seed=3)
    np.testing.assert_array_equal(obs, ref_obs)
    for _ in range(5):
        expected_action = env.bfm.act(obs[None], env.z_r)[0].numpy()
        obs, reward, terminated, truncated, info = env.step(env.z_r_action)
        np.testing.assert_allclose(info["z"], env.z_r, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(info["env_action"], expected_action)
        ref_obs, ref_reward, *_ = reference.step(expected_action)
        np.testing.assert_array_equal(obs, ref_obs)
        assert reward == ref_reward and not terminated and not truncated


def test_state_pass_through(tiny_fb_path):
    env = BFMLatentEnv(TASK, tiny_fb_path)
    env.reset(seed=0)
    for _ in range(10):
        env.step(env.action_space.sample())
    state = env.get_state()
    after = [env.step(env.z_r_action)[:2] for _ in range(5)]
    env.reset(seed=1)
    obs, _ = env.reset(options={"state": state})
    np.testing.assert_array_equal(env.get_state(), state)
    again = [env.step(env.z_r_action)[:2] for _ in range(5)]
    for (obs_a, rew_a), (obs_b, rew_b) in zip(after, again, strict=True):
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rew_a == rew_b


def test_action_noise_is_seeded_and_clipped(tiny_fb_path):
    def actions(seed):
        env = BFMLatentEnv(TASK, tiny_fb_path, action_noise=0.5, seed=seed)
        env.reset()
        return np.stack([env.step(env.z_r_action)[4]["env_action"] for _ in range(20)])

    noisy = actions(0)
    np.testing.assert_array_equal(noisy, actions(0))
    assert not np.array_equal(noisy, actions(1))
    assert np.all(np.abs(noisy) <= 1.0)
    with pytest.raises(ValueError, match="action_noise"):
        BFMLatentEnv(TASK, tiny_fb_path, action_noise=-1.0)


def test_registered_ids_and_env_checker(tiny_fb_path, monkeypatch):
    env = gym.make(LATENT, bfm=tiny_fb_path)
    assert isinstance(env.unwrapped, BFMLatentEnv) and env.spec.id == LATENT
    check_env(env.unwrapped, skip_render_check=True)
    assert latent_env_id("walker", "flip") in gym.registry
    # A domain without a default model asks for a checkpoint, by name.
    monkeypatch.delitem(DEFAULT_PRETRAINED, "walker")
    with pytest.raises(ValueError, match="walker"):
        gym.make(latent_env_id("walker", "flip"))


@pytest.mark.skipif(not SHIPPED, reason="needs the shipped model sb3_latent/pretrained/pointmass_maze_fb")
def test_shipped_model_is_the_default():
    env = gym.make(LATENT)
    assert env.unwrapped.bfm.z_dim == env.action_space.shape[0]
    env.reset(seed=0)
    env.step(env.unwrapped.z_r_action)


@pytest.mark.skipif(
    not (PRETRAINED_DIR / "pointmass_maze_hilp" / "config.json").is_file(), reason="needs the shipped HILP model"
)
def test_a_shipped_model_by_name(tmp_path, monkeypatch, make_tiny_fb):
    """bfm= takes a shipped model's name; a folder of that name in the working directory wins."""
    env = gym.make(LATENT, bfm="pointmass_maze_hilp")
    assert env.unwrapped.bfm.kind == "hilp"
    assert env.unwrapped.bfm_path == str(PRETRAINED_DIR / "pointmass_maze_hilp")
    monkeypatch.chdir(tmp_path)
    make_tiny_fb().save(tmp_path / "pointmass_maze_hilp")
    assert gym.make(LATENT, bfm="pointmass_maze_hilp").unwrapped.bfm.kind == "fb"
    with pytest.raises(CheckpointError, match="no_such_model"):
        gym.make(LATENT, bfm="no_such_model")


def test_clear_errors(tiny_fb_path, tmp_path, make_tiny_fb):
    wrong = tmp_path / "wrong_dims"
    make_tiny_fb(obs_dim=5).save(wrong)
    with pytest.raises(ValueError, match=f"{wrong}.*obs_dim is 5"):
        BFMLatentEnv(TASK, wrong)
    with pytest.raises(ValueError, match="Pendulum-v1.*relabelled"):
        BFMLatentEnv(gym.make("Pendulum-v1"), tiny_fb_path)
    with pytest.raises(ValueError, match="domain 'pointmass_maze'.*'walker'"):
        BFMLatentEnv("sb3_latent/walker-stand-v0", tiny_fb_path)
    with pytest.raises(RuntimeError, match="reset"):
        BFMLatentEnv(TASK, tiny_fb_path).step(np.zeros(8, np.float32))
    env = BFMLatentEnv(TASK, tiny_fb_path)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action has shape \(7,\), expected \(8,\): a latent of the BFM's z_dim 8"):
        env.step(np.zeros(7, np.float32))
    bfm = env.bfm
    with pytest.raises(ValueError, match=r"z has shape \(10,\), expected \[8\] or \[2, 8\]"):
        evaluate_latents(bfm, TASK, np.zeros(10), n_episodes=2)
    with pytest.raises(ValueError, match="is a latent env: pi_z runs on its task env, sb3_latent/pointmass_maze-"):
        evaluate_latents(bfm, LATENT, np.zeros(8), n_episodes=2)


def test_td3_on_the_latent_env(tiny_fb_path):
    """TD3-z: plain SB3 TD3 whose actions are latents."""
    env = gym.make(LATENT, bfm=tiny_fb_path)
    model = TD3("MlpPolicy", env, learning_starts=100, batch_size=32, policy_kwargs={"net_arch": [32, 32]}, seed=0)
    model.learn(300)
    assert model.num_timesteps == 300
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)


def test_evaluate_latents_matches_single_env_rollouts(tiny_fb_path):
    """evaluate_latents (one batch of envs, one latent per episode) gives the returns of plain
    single-env episodes of pi_z from the same seeds: copy i runs z[i] from reset(seed=seed + i)."""
    from sb3_latent.bfm import evaluate_latents, load_bfm

    bfm = load_bfm(tiny_fb_path)
    z = bfm.sample_z(2, generator=torch.Generator().manual_seed(0))
    batched = evaluate_latents(bfm, TASK, z, n_episodes=2, seed=5)
    assert abs(batched[0] - batched[1]) > 1.0  # the two latents act differently: a swap would show
    env = gym.make(TASK)
    for i in range(2):
        obs, _ = env.reset(seed=5 + i)
        total, done = 0.0, False
        while not done:
            with torch.no_grad():
                action = bfm.act(obs[None], z[i])[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            total, done = total + reward, terminated or truncated
        assert batched[i] == pytest.approx(total, rel=1e-6, abs=1e-6), i
