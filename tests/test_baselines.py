"""The TD3 baselines: TD3 (I), TD3-warm-start (I) (WSRL), ReLA-a, TD3-warm-start (I, R), TD3-z."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.noise import NormalActionNoise

from sb3_latent.baselines import ReLAa, TD3Init, TD3WarmStart, TD3WarmStartResidual, make_td3_z

ENV_ID = "sb3_latent/pointmass_maze-reach_top_left-v0"
FAST = dict(batch_size=32, seed=0)
SMALL_CRITIC = {"net_arch": [64, 64]}  # the paper's 2x1024 critic is the default; small keeps the test fast


@pytest.fixture(scope="module")
def bfm(make_tiny_fb):
    return make_tiny_fb()


def noise(sigma: float = 0.2) -> NormalActionNoise:
    return NormalActionNoise(np.zeros(2), sigma * np.ones(2))


def bfm_state(bfm) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in bfm.state_dict().items()}


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


def test_td3_init_starts_as_the_zero_shot_policy_and_trains_all_actor_weights(bfm, tmp_path):
    before = bfm_state(bfm)
    model = TD3Init("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), policy_kwargs=SMALL_CRITIC, **FAST)
    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    with torch.no_grad():
        zero_shot = bfm.act(obs, model.policy.z_r).numpy()
    # float32 rounding differs between the copied actor and the BFM's own act path
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], zero_shot, rtol=1e-6, atol=1e-6)
    actor_before = [p.clone() for p in model.actor.parameters()]
    model.learn(300)
    assert model._n_updates == 300
    assert all(not torch.equal(a, b) for a, b in zip(actor_before, model.actor.parameters(), strict=True))
    assert_same_state(before, bfm.state_dict())
    assert "adaptation/cos_sim_zr" in model.logger.name_to_value

    action = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "td3i.zip")
    loaded = TD3Init.load(tmp_path / "td3i.zip", bfm=bfm)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)


def test_td3_baselines_name_an_argument_of_the_wrong_type(bfm):
    with pytest.raises(TypeError, match="TD3WarmStart: gradient_steps must be an int, got 1.5"):
        TD3WarmStart("BFMPolicy", ENV_ID, bfm=bfm, gradient_steps=1.5)
    with pytest.raises(TypeError, match="TD3Init: warm_start_steps must be an int, got '100'"):
        TD3Init("BFMPolicy", ENV_ID, bfm=bfm, warm_start_steps="100")


def test_td3_init_critic_defaults_to_2x1024(bfm):
    model = TD3Init("BFMPolicy", ENV_ID, bfm=bfm)
    assert [m.out_features for m in model.critic.qf0 if isinstance(m, torch.nn.Linear)] == [1024, 1024, 1]
    assert model.learning_rate == 1e-4 and model.learning_starts == 0


def test_wsrl_warm_start_uses_the_frozen_zero_shot_policy(bfm):
    model = TD3WarmStart("BFMPolicy", ENV_ID, bfm=bfm, warm_start_steps=50, policy_kwargs=SMALL_CRITIC, **FAST)
    assert TD3WarmStart("BFMPolicy", ENV_ID, bfm=bfm, policy_kwargs=SMALL_CRITIC).warm_start_steps == 5000
    model.learn(50)
    assert model._n_updates == 0
    obs, actions = model.replay_buffer.observations[:50, 0], model.replay_buffer.actions[:50, 0]
    with torch.no_grad():
        np.testing.assert_allclose(actions, bfm.act(obs, model.policy.z_r).numpy(), rtol=1e-6, atol=1e-6)
    with pytest.raises(TypeError, match="warm_start_steps"):
        TD3Init("BFMPolicy", ENV_ID, bfm=bfm, learning_starts=100)


@pytest.mark.parametrize("cls", [ReLAa, TD3WarmStartResidual])
def test_rela_a_trains_actor_weights_with_the_residual_critic(bfm, tmp_path, cls):
    before = bfm_state(bfm)
    model = cls("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), warm_start_steps=100, **FAST)
    assert model.policy.adapt == "actor" and model.policy.residual_critic
    actor_before = [p.clone() for p in model.actor.parameters()]
    model.learn(300)
    assert model._n_updates == 200
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, model.actor.parameters(), strict=True))
    np.testing.assert_array_equal(model.z, model.z_r)  # the latent input stays z_r
    assert_same_state(before, bfm.state_dict())
    obs = np.stack([model.observation_space.sample() for _ in range(8)])
    action = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "a.zip")
    np.testing.assert_array_equal(cls.load(tmp_path / "a.zip", bfm=bfm).predict(obs, deterministic=True)[0], action)
    with pytest.raises(ValueError, match="adapt"):
        ReLAa("BFMPolicy", ENV_ID, bfm=bfm, adapt="z")


def test_td3_z_on_the_latent_env(bfm):
    latent_env = pytest.importorskip("sb3_latent.latent_env")
    env = latent_env.BFMLatentEnv(ENV_ID, bfm=bfm)
    model = make_td3_z(env, policy_kwargs=SMALL_CRITIC, **FAST)
    model.learn(50)
    assert model.action_space.shape == (bfm.z_dim,)
    with pytest.raises(ValueError, match="latent"):
        make_td3_z(ENV_ID)
