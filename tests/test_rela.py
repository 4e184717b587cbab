"""ReLA: learning, the frozen BFM, the residual critic, warm start, NaN safety, save/load, seeding."""

from __future__ import annotations

import copy
import json
import math
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

from sb3_latent.bfm import CheckpointError, FBModel, InferenceBuffer, bfm_fingerprint, task_reward_weights
from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.train import MODELS
from sb3_latent.rela import ReLA
from sb3_latent.rela import remedies as remedies_module
from sb3_latent.rela.remedies import (
    FLAT_STATE,
    pooled_std,
    residual_fit,
    return_gate_accepts,
    return_gate_min_gain,
    z_step_accepted,
)
from sb3_latent.rela.state_parts import (
    actor_from_observation_part,
    actor_observation_part,
    has_state_parts,
    successor_latent_part,
    value_from_latent_part,
)

ENV_ID = "sb3_latent/pointmass_maze-reach_top_left-v0"
FAST = dict(batch_size=32, seed=0)


@pytest.fixture(scope="module")
def bfm(make_tiny_fb) -> FBModel:
    return make_tiny_fb()


def noise(sigma: float = 0.2) -> NormalActionNoise:
    return NormalActionNoise(np.zeros(2), sigma * np.ones(2))


def bfm_state(bfm: FBModel) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in bfm.state_dict().items()}


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize(
    "variant",
    [
        {},
        {"z_init": "random"},
        {"residual_critic": False, "policy_kwargs": {"critic_arch": [64, 64]}},
        {"adapt": "actor"},
    ],
    ids=["rela", "no-I", "no-R", "rela-a"],
)
def test_learns_saves_and_loads(bfm, tmp_path, variant):
    before = bfm_state(bfm)
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), **FAST, **variant)
    start = model.z
    model.learn(300)
    assert model.num_timesteps == 300 and model._n_updates == 300
    assert_same_state(before, bfm.state_dict())  # the BFM is frozen
    assert model.policy.state_dict().keys().isdisjoint(f"forward_net.{k}" for k in bfm.state_dict())
    for key in ("adaptation/cos_sim_zr", "adaptation/z_norm", "train/critic_loss", "train/actor_loss"):
        assert key in model.logger.name_to_value
    if variant.get("adapt") != "actor":
        assert not np.allclose(model.z, start)
        assert np.isclose(np.linalg.norm(model.z), np.sqrt(bfm.z_dim), atol=1e-5)  # back on the sphere

    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "rela.zip")
    loaded = ReLA.load(tmp_path / "rela.zip", bfm=bfm)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)
    np.testing.assert_array_equal(loaded.z, model.z)
    np.testing.assert_array_equal(loaded.w_r, model.w_r)
    loaded.set_env(gym.make(ENV_ID))
    loaded.learn(20, reset_num_timesteps=False)  # training resumes after a load


def test_zero_shot_start_and_frozen_base_critic(bfm):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, **FAST)
    w_r = task_reward_weights(bfm, ENV_ID)
    np.testing.assert_allclose(model.w_r, w_r.numpy(), rtol=1e-6)
    np.testing.assert_allclose(model.z_r, bfm.project_z(w_r).numpy(), rtol=1e-6)
    np.testing.assert_array_equal(model.z, model.z_r)  # init at z_r
    assert np.linalg.norm(model.w_r) < 0.9 * np.linalg.norm(model.z_r)  # the two vectors differ in scale

    obs = torch.as_tensor(np.stack([model.observation_space.sample() for _ in range(16)]))
    action = torch.rand(16, 2) * 2 - 1
    with torch.no_grad():
        expected = (bfm.successor_features(obs, action, model.policy.z_r) * model.policy.w_r).sum(-1)
        torch.testing.assert_close(model.policy.base_q(obs, action).squeeze(-1), expected)
        # The critic of eq. (3): base + residual.
        residual = model.critic(obs, action)[0]
        model.policy.set_training_mode(False)
        predicted, _ = model.predict(obs.numpy(), deterministic=True)
    np.testing.assert_allclose(
        predicted, bfm.act(obs, model.policy.z_r).numpy(), rtol=1e-6, atol=1e-6
    )  # float32 rounding of two matmul paths
    assert residual.shape == (16, 1)


def test_zero_shot_vectors_use_the_rewards_the_env_gave(bfm):
    """w_r is the reward the env itself gave at each inference-buffer transition, regressed on
    the features (FB: mean of r B(s')); z_r is its projection. The rewards are recorded from the
    env while the buffer is made, not recomputed by the relabelling code under test."""
    env = gym.make(ENV_ID)
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=3)
    rows: dict[str, list] = {name: [] for name in InferenceBuffer.field_names()}
    rewards = []
    for _ in range(400):
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        next_obs, reward, *_ = env.step(action)
        for name, value in zip(rows, (obs, action, next_obs, env.unwrapped.get_state()), strict=True):
            rows[name].append(value)
        rewards.append(reward)
        obs = next_obs
    assert np.count_nonzero(rewards) > 10  # the start room's target: some reward to regress
    torch.manual_seed(0)
    bfm = FBModel(4, 2, bfm.config, domain="pointmass_maze", preset="cpu")
    bfm.set_inference_buffer(
        InferenceBuffer(**{n: np.asarray(v, dtype=np.float64 if n == "next_physics" else np.float32) for n, v in rows.items()})
    )
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, **FAST)
    with torch.no_grad():
        expected = bfm.reward_weights(np.asarray(rows["next_observation"], np.float32), np.asarray(rewards, np.float32))
    np.testing.assert_allclose(model.w_r, expected.numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(model.z_r, bfm.project_z(expected).numpy(), rtol=1e-5, atol=1e-6)


def test_one_update_is_algorithm_1(bfm):
    """One update on a fixed batch, recomputed by hand from the frozen BFM and the critics:
    the TD target r + gamma (1 - d) (psi(s', pi_z(s'), z_r)^T w_r + min_k Q'_res_k(s', pi_z(s'))),
    the critic loss sum_k mse(psi(s, a, z_r)^T w_r + Q_res_k(s, a), y), and the z step: Adam's
    first step along the gradient of E[psi(s', pi_z(s'), z_r)^T w_r + Q_res_1(s', pi_z(s'))]
    (ascent, under the critic just updated), then back onto the sphere."""
    lr = 1e-2
    model = ReLA(
        "BFMPolicy",
        ENV_ID,
        bfm=bfm,
        learning_rate=lr,
        warm_start_steps=64,
        target_policy_noise=0.0,
        action_noise=noise(),
        **FAST,
    )
    model.learn(64)  # the warm start: transitions, no update
    assert model._n_updates == 0
    data = model.replay_buffer.sample(32)
    model.replay_buffer.sample = lambda *args, **kwargs: data
    policy, z_old = model.policy, model.policy.actor.z.detach().clone()
    z_r, w_r, gamma = policy.z_r, policy.w_r, model.gamma
    with torch.no_grad():
        next_actions = bfm.act(data.next_observations, z_old)
        next_q = torch.minimum(*model.critic_target(data.next_observations, next_actions)) + bfm.q_value(
            data.next_observations, next_actions, z_r, w_r
        ).unsqueeze(-1)
        target = data.rewards + gamma * (1 - data.dones) * next_q
        base = bfm.q_value(data.observations, data.actions, z_r, w_r).unsqueeze(-1)
        expected_loss = sum(
            torch.nn.functional.mse_loss(base + q, target) for q in model.critic(data.observations, data.actions)
        )

    model.train(gradient_steps=1, batch_size=32)
    assert model._n_updates == 1
    np.testing.assert_allclose(model.logger.name_to_value["train/critic_loss"], expected_loss.item(), rtol=1e-5)

    z = z_old.clone().requires_grad_(True)
    actions = bfm.act(data.next_observations, z)
    objective = (
        model.critic.q1_forward(data.next_observations, actions).squeeze(-1)
        + bfm.q_value(data.next_observations, actions, z_r, w_r)
    ).mean()
    (gradient,) = torch.autograd.grad(objective, z)
    adam_first_step = lr * gradient / (gradient.abs() + 1e-8)  # m_hat = g, v_hat = g^2 at step 1
    expected_z = math.sqrt(bfm.z_dim) * torch.nn.functional.normalize(z_old + adam_first_step, dim=0)
    torch.testing.assert_close(model.policy.actor.z.detach(), expected_z, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        after = bfm.act(data.next_observations, model.policy.actor.z)
        improved = (
            model.critic.q1_forward(data.next_observations, after).squeeze(-1)
            + bfm.q_value(data.next_observations, after, z_r, w_r)
        ).mean()
    assert improved > objective  # the step went up the critic, not down


def test_z_changes_only_through_the_actor_step(bfm):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, policy_delay=10_000, action_noise=noise(), **FAST)
    critic_before = [p.clone() for p in model.critic.parameters()]
    model.learn(100)
    np.testing.assert_array_equal(model.z, model.z_r)  # no actor step yet: z untouched
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, model.critic.parameters(), strict=True))
    model.policy_delay = 1
    model.learn(5, reset_num_timesteps=False)
    assert not np.array_equal(model.z, model.z_r)


def test_training_mode_reaches_every_actor_and_critic_module(bfm):
    """set_training_mode sets the flag of every module of the actor and the critic, for both
    adaptation modes; the critic targets stay in eval mode (as SB3's TD3 policy)."""
    for adapt in ("z", "actor"):
        policy = ReLA("BFMPolicy", ENV_ID, bfm=bfm, adapt=adapt, **FAST).policy
        modules = [*policy.actor.modules(), *policy.critic.modules()]
        for mode in (True, False, True):
            policy.set_training_mode(mode)
            assert policy.training is mode and all(module.training is mode for module in modules)
            assert not any(module.training for module in policy.critic_target.modules())


def test_critic_warmup_trains_the_critic_before_any_z_step(bfm):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, critic_warmup_steps=60, action_noise=noise(), **FAST)
    critic_before = [p.clone() for p in model.critic.parameters()]
    target_before = [p.clone() for p in model.critic_target.parameters()]
    model.learn(60)
    np.testing.assert_array_equal(model.z, model.z_r)  # z untouched during the critic warm-up
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, model.critic.parameters(), strict=True))
    assert any(not torch.equal(a, b) for a, b in zip(target_before, model.critic_target.parameters(), strict=True))
    assert model._n_updates == 60
    model.learn(1, reset_num_timesteps=False)
    assert not np.array_equal(model.z, model.z_r)  # the first z step is update 61
    with pytest.raises(ValueError, match="critic_warmup_steps"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, critic_warmup_steps=-1)


def test_trust_region_keeps_z_near_z_r(bfm):
    def cos_to_z_r(model: ReLA) -> float:
        return float(np.dot(model.z, model.z_r) / (np.linalg.norm(model.z) * np.linalg.norm(model.z_r)))

    # A large step size moves z far from z_r within a few dozen steps...
    free = ReLA("BFMPolicy", ENV_ID, bfm=bfm, learning_rate=0.05, action_noise=noise(), **FAST)
    free.learn(80)
    assert cos_to_z_r(free) < 0.99
    # ...unless the trust region holds it on the cap around z_r, on the sphere.
    bounded = ReLA("BFMPolicy", ENV_ID, bfm=bfm, learning_rate=0.05, trust_region_min_cos=0.99, action_noise=noise(), **FAST)
    bounded.learn(80)
    assert not np.allclose(bounded.z, bounded.z_r)
    assert cos_to_z_r(bounded) >= 0.99 - 1e-5
    assert np.linalg.norm(bounded.z) == pytest.approx(np.sqrt(bfm.z_dim), rel=1e-5)
    with pytest.raises(ValueError, match="trust_region_min_cos"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, trust_region_min_cos=1.5)
    with pytest.raises(ValueError, match="adapt='z'"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, trust_region_min_cos=0.9, adapt="actor")
    with pytest.raises(ValueError, match="z_init='zero_shot'"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, trust_region_min_cos=0.9, z_init="random")
    with pytest.raises(TypeError, match="trust_region_min_cos"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, trust_region_min_cos=True)


@pytest.mark.parametrize("key, value", [("adapt", "actor"), ("residual_critic", False)])
def test_the_variants_checks_cannot_be_bypassed_through_policy_kwargs(bfm, key, value):
    """adapt and residual_critic decide which remedies can work: as policy_kwargs keys they
    would replace ReLA's checked arguments, so that a remedy on z would silently do nothing."""
    with pytest.raises(ValueError, match=key):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, trust_region_min_cos=0.9, policy_kwargs={key: value})


def test_z_step_accepted_keeps_gains_and_drops_within_the_tolerance():
    assert z_step_accepted(1.0, 1.5, tol=0.0)  # an improvement
    assert z_step_accepted(1.0, 1.0, tol=0.0)
    assert not z_step_accepted(1.0, 0.999, tol=0.0)  # strict: no drop at all
    assert z_step_accepted(-2.0, -2.05, tol=0.1)  # a drop within the tolerance
    assert not z_step_accepted(-2.0, -2.2, tol=0.1)  # beyond it
    assert not z_step_accepted(1.0, math.nan, tol=10.0)
    assert not z_step_accepted(1.0, math.inf, tol=10.0)


def z_step_values(model: ReLA, with_residual: bool) -> list[tuple[bool, float, float]]:
    """Wrap ``model.train`` to record, for every update, whether z moved and the critic's
    estimate V of z before and after it at the batch's next states, computed here from the BFM
    and the critic: E_s[psi(s, pi_z(s), z_r)^T w_r (+ Q_res_1(s, pi_z(s)))]."""
    policy, bfm, records, batches = model.policy, model.bfm, [], []
    sample, train = model.replay_buffer.sample, model.train

    def recorded_sample(*args, **kwargs):
        batches.append(sample(*args, **kwargs))
        return batches[-1]

    def value(z: torch.Tensor, obs: torch.Tensor) -> float:
        with torch.no_grad():
            actions = bfm.act(obs, z)
            v = bfm.q_value(obs, actions, policy.z_r, policy.w_r)
            if with_residual:
                v = v + model.critic.q1_forward(obs, actions).squeeze(-1)
        return v.mean().item()

    def recorded_train(gradient_steps: int, batch_size: int = 100) -> None:
        z_before = policy.actor.z.detach().clone()
        train(gradient_steps, batch_size)
        z_after, obs = policy.actor.z.detach(), batches[-1].next_observations
        records.append((not torch.equal(z_before, z_after), value(z_before, obs), value(z_after, obs)))

    model.replay_buffer.sample, model.train = recorded_sample, recorded_train
    return records


@pytest.mark.parametrize("mode", ["full", "base"])
def test_z_acceptance_never_lets_the_estimate_drop(bfm, mode):
    """With a harmful step size (Adam at lr 0.5 throws z around the sphere), plain ReLA moves z
    to latents whose estimate is lower than the one before; with the acceptance test z never
    does, and the rejected steps are counted in the logger."""
    harmful = dict(learning_rate=0.5, action_noise=noise(), **FAST)
    plain = ReLA("BFMPolicy", ENV_ID, bfm=bfm, **harmful)
    plain_steps = z_step_values(plain, with_residual=mode == "full")
    plain.learn(200)
    assert any(before - after > 1e-3 * abs(before) for _, before, after in plain_steps)

    tested = ReLA("BFMPolicy", ENV_ID, bfm=bfm, z_acceptance=mode, **harmful)
    steps = z_step_values(tested, with_residual=mode == "full")
    tested.learn(200)
    moved = [(before, after) for changed, before, after in steps if changed]
    assert moved, "every step rejected: the test checks nothing"
    for before, after in moved:
        assert after >= before - 1e-5 * (1 + abs(before))  # rounding of two ways to compute the same value
    assert tested.acceptance.rejections == len(steps) - len(moved) > 0
    assert tested.logger.name_to_value["train/z_rejected"] == tested.acceptance.rejections
    assert np.linalg.norm(tested.z) == pytest.approx(np.sqrt(bfm.z_dim), rel=1e-5)


@pytest.mark.parametrize("mode", ["full", "base"])
def test_z_acceptance_that_accepts_every_step_changes_nothing(bfm, mode):
    """The test itself draws no randomness and changes nothing: with a tolerance no step
    reaches, the run is the plain run (same seed, same z)."""
    common = dict(learning_rate=0.05, action_noise=noise(), **FAST)
    plain = ReLA("BFMPolicy", ENV_ID, bfm=bfm, **common)
    plain.learn(100)
    tested = ReLA("BFMPolicy", ENV_ID, bfm=bfm, z_acceptance=mode, z_acceptance_tol=1e9, **common)
    tested.learn(100)
    assert tested.acceptance.rejections == 0
    assert tested.logger.name_to_value["train/z_rejected"] == 0
    np.testing.assert_array_equal(tested.z, plain.z)
    assert not np.allclose(plain.z, plain.z_r)


@pytest.mark.parametrize(
    "kwargs, error, word",
    [
        ({"z_acceptance": "strict"}, ValueError, "z_acceptance"),
        ({"z_acceptance": "full", "adapt": "actor"}, ValueError, "adapt='z'"),
        ({"z_acceptance": "base", "residual_critic": False}, ValueError, "residual_critic"),
        ({"z_acceptance": "full", "z_acceptance_tol": -0.1}, ValueError, "z_acceptance_tol"),
        ({"z_acceptance": "full", "z_acceptance_tol": math.nan}, ValueError, "z_acceptance_tol"),
        ({"z_acceptance": "full", "z_acceptance_tol": "0.1"}, TypeError, "z_acceptance_tol"),
        ({"z_acceptance_tol": 0.1}, ValueError, "z_acceptance"),
    ],
    ids=["mode", "adapt", "no-R", "negative", "nan", "string", "tol-alone"],
)
def test_z_acceptance_bad_arguments(bfm, kwargs, error, word):
    with pytest.raises(error, match=word):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, **kwargs)


def test_residual_fit_is_the_explained_share_of_the_residual_target():
    target = torch.linspace(-1.0, 1.0, 64).unsqueeze(1)
    assert residual_fit(target + 3.0, target) == pytest.approx(1.0)  # a perfect fit, up to a constant
    assert residual_fit(0.5 * target, target) == pytest.approx(0.75)  # 1 - Var(0.5 y) / Var(y)
    assert residual_fit(torch.zeros_like(target), target) == 0.0  # an untrained residual
    assert residual_fit(-target, target) == 0.0  # worse than nothing: clipped
    assert residual_fit(target, torch.ones_like(target)) == 0.0  # a target with no variance
    assert residual_fit(torch.full_like(target, math.nan), target) == 0.0


@pytest.mark.parametrize(
    "cached, trust_region", [(True, None), (False, None), (True, 0.99)], ids=["cached", "plain-buffer", "trust-region"]
)
@pytest.mark.parametrize("fit, moves", [(0.0, False), (1.0, True)])
def test_residual_fit_step_scales_each_z_step_by_the_fit(bfm, monkeypatch, fit, moves, cached, trust_region):
    """A fit of 0 leaves z at z_r while the critic learns; a fit of 1 is plain ReLA, step for step
    (with the trust region too: the scaled step is then projected onto the cap). The fit is taken
    of the residual critic's output before its step against the residual's target y - psi^T w_r,
    with the base values cached by ReLA's buffer or computed (a plain SB3 buffer)."""
    common = dict(learning_rate=0.05, action_noise=noise(), trust_region_min_cos=trust_region, **FAST)
    if not cached:
        common["replay_buffer_class"] = ReplayBuffer
    plain = ReLA("BFMPolicy", ENV_ID, bfm=bfm, **common)
    plain.learn(60)
    fits, batches = [], []
    monkeypatch.setattr(remedies_module, "residual_fit", lambda *args: fits.append(args) or fit)
    scaled = ReLA("BFMPolicy", ENV_ID, bfm=bfm, residual_fit_step=True, **common)
    sample, td_target, targets = scaled.replay_buffer.sample, scaled.policy.td_target, []
    scaled.replay_buffer.sample = lambda *args, **kwargs: batches.append(sample(*args, **kwargs)) or batches[-1]
    scaled.policy.td_target = lambda *args: targets.append(td_target(*args)) or targets[-1]
    first_critic = copy.deepcopy(scaled.critic)
    scaled.learn(60)
    assert len(fits) == len(batches) > 0
    first = batches[0]
    with torch.no_grad():  # the first fit: Q_res_1 of the first batch under the untrained critic...
        expected = first_critic.q1_forward(first.observations, first.actions)
        base = scaled.policy.base_q(first.observations, first.actions)
    torch.testing.assert_close(fits[0][0], expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fits[0][1], targets[0] - base, rtol=1e-4, atol=1e-5)  # ...against y - psi^T w_r
    assert scaled.logger.name_to_value["train/z_step_scale"] == fit
    assert any(not torch.equal(a, b) for a, b in zip(first_critic.parameters(), scaled.critic.parameters(), strict=True))
    if moves:
        np.testing.assert_allclose(scaled.z, plain.z, rtol=1e-5, atol=1e-6)
    else:
        np.testing.assert_allclose(scaled.z, scaled.z_r, rtol=1e-5, atol=1e-6)
        assert not np.allclose(plain.z, plain.z_r)


def test_residual_fit_step_moves_z_by_the_fit_of_the_step(bfm):
    """z <- z_before + rho (z_step - z_before), with rho the residual critic's fit: here the residual
    explains half the target (rho = 1 - Var(y / 2) / Var(y) = 0.75)."""
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, residual_fit_step=True, **FAST)
    z_before = model.actor.z.detach().clone()
    z_step = torch.roll(z_before, 1)
    with torch.no_grad():
        model.actor.z.copy_(z_step)
    target, base = torch.linspace(-1.0, 1.0, 32).unsqueeze(1), torch.full((32, 1), 2.0)
    rho = model.fit_step.scale(model.actor.z, z_before, base, base + 0.5 * target, base + target)
    assert rho == pytest.approx(0.75)
    torch.testing.assert_close(model.actor.z.detach(), z_before + 0.75 * (z_step - z_before))


def test_residual_fit_step_needs_the_residual_critic_and_z(bfm):
    for kwargs in ({"adapt": "actor"}, {"residual_critic": False}):
        with pytest.raises(ValueError, match="residual_fit_step"):
            ReLA("BFMPolicy", ENV_ID, bfm=bfm, residual_fit_step=True, **kwargs)
    with pytest.raises(TypeError, match="residual_fit_step"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, residual_fit_step="yes")


def test_early_drop_remedies_are_saved_and_loaded(bfm, tmp_path):
    remedies = dict(
        critic_warmup_steps=5, trust_region_min_cos=0.9, z_acceptance="base", z_acceptance_tol=0.25, residual_fit_step=True
    )
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, learning_rate=0.5, action_noise=noise(), **remedies, **FAST)
    model.learn(40)
    model.save(tmp_path / "rela.zip")
    loaded = ReLA.load(tmp_path / "rela.zip", bfm=bfm, env=gym.make(ENV_ID))
    assert {key: getattr(loaded, key) for key in remedies} == remedies


def test_loaded_remedies_keep_acting(bfm, tmp_path):
    """After loading, the acceptance test goes on rejecting (its count carries on) and the trust
    region holds z on its cap, which z leaves at this step size without one."""

    def saved_and_loaded(**remedies) -> tuple[ReLA, ReLA]:
        model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, learning_rate=0.5, action_noise=noise(), **remedies, **FAST)
        model.learn(40)
        model.save(tmp_path / "rela.zip")
        return model, ReLA.load(tmp_path / "rela.zip", bfm=bfm, env=gym.make(ENV_ID))

    model, loaded = saved_and_loaded(z_acceptance="base", z_acceptance_tol=1e-9)
    assert loaded.acceptance.rejections == model.acceptance.rejections > 0
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.acceptance.rejections > model.acceptance.rejections
    assert loaded.logger.name_to_value["train/z_rejected"] == loaded.acceptance.rejections

    def cos_to_z_r(model: ReLA) -> float:
        return float(np.dot(model.z, model.z_r) / (np.linalg.norm(model.z) * np.linalg.norm(model.z_r)))

    for trust_region in (None, 0.9):
        model, loaded = saved_and_loaded(trust_region_min_cos=trust_region)
        loaded.learn(40, reset_num_timesteps=False)
        assert not np.allclose(loaded.z, model.z)
        assert (cos_to_z_r(loaded) >= 0.9 - 1e-5) == (trust_region is not None)


def test_return_gate_accepts_a_return_at_least_the_reference():
    assert return_gate_accepts(10.0, 10.0) and return_gate_accepts(10.5, 10.0)
    assert not return_gate_accepts(9.9, 10.0)
    assert not return_gate_accepts(math.nan, 10.0) and not return_gate_accepts(math.inf, -math.inf)
    assert return_gate_accepts(12.0, 10.0, min_gain=2.0) and not return_gate_accepts(11.9, 10.0, min_gain=2.0)
    assert not return_gate_accepts(12.0, 10.0, min_gain=math.nan)


def test_return_gate_margin_asks_a_gain_of_c_standard_errors_of_a_pooled_spread():
    groups = [np.array([1.0, 3.0, 8.0]), np.array([10.0, 14.0])]  # two latents' returns around their own means
    squares = sum(float(((g - g.mean()) ** 2).sum()) for g in groups)
    sigma = pooled_std(squares, 3)
    assert sigma == pytest.approx(math.sqrt((np.var(groups[0]) * 3 + np.var(groups[1]) * 2) / 3))
    assert return_gate_min_gain(2.0, sigma, 3, 2) == pytest.approx(2.0 * sigma * math.sqrt(1 / 3 + 1 / 2))
    assert return_gate_min_gain(0.0, sigma, 3, 2) == 0.0
    assert math.isnan(pooled_std(0.0, 0))


class XReward(gym.Wrapper):
    """A dense reward (the x position) on the maze, so that the latents' returns differ; NaN at
    the steps of the first episode listed in ``nan_steps``."""

    def __init__(self, env: gym.Env, nan_steps: tuple[int, ...] = ()) -> None:
        super().__init__(env)
        self.nan_steps, self.steps = nan_steps, 0

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, math.nan if self.steps in self.nan_steps else float(obs[0]), terminated, truncated, info


def gated_env(nan_steps: tuple[int, ...] = ()) -> gym.Env:
    return XReward(gym.make(ENV_ID, max_episode_steps=20), nan_steps)


def gated_model(bfm: FBModel, nan_steps: tuple[int, ...] = (), **kwargs) -> ReLA:
    """ReLA with the return gate on :func:`gated_env`; ``kwargs`` add to or replace the gate's arguments."""
    kwargs = {"learning_rate": 0.05, "return_gate": True, **FAST, **kwargs}
    return ReLA("BFMPolicy", gated_env(nan_steps), bfm=bfm, **kwargs)


class GateRecorder(BaseCallback):
    """At every step: the observation acted on and the action, the latent that acted, the deployed and the trained
    latents, the reward and the episode's end."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[dict] = []

    def _on_step(self) -> bool:
        policy = self.model.policy
        self.steps.append(
            dict(
                obs=self.model._last_obs.copy(),
                action=self.locals["actions"].copy(),
                behaviour=policy.z_behaviour.clone(),
                deployed=policy.z_deployed.clone(),
                trained=policy.actor.z.detach().clone(),
                reward=float(self.locals["rewards"][0]),
                done=bool(self.locals["dones"][0]),
            )
        )
        return True


def replay_gate(
    steps: list[dict],
    k: int,
    deployed: torch.Tensor,
    reference: float | None,
    count: int,
    candidate_returns: list[float],
    margin: float = 0.0,
    squares: float = 0.0,
    dof: int = 0,
) -> dict:
    """The gate's rule, replayed from recorded steps: one latent plays until it is tested (a candidate after
    ``k`` episodes, the deployed one once it has that many finite returns), then the trained z at that episode's end
    plays; the deployed latent's returns average into its reference, a candidate is deployed iff its mean return
    reaches the reference plus, with ``margin``, margin * sigma * sqrt(1/k + 1/count), sigma pooled over the returns of
    each latent around its mean. The gate's state at the first step: ``deployed``, ``reference``, ``count`` (the
    episodes averaged into it), ``candidate_returns``, and the sum of squares ``squares`` and degrees of freedom ``dof``
    of the returns before (the returned ``squares`` adds those of the returns since)."""
    deployments = rejections = by_margin = 0
    episode: list[dict] = []
    candidate_returns = list(candidate_returns)
    groups: list[list[float]] = [[]]  # each latent's finite returns; the last-but-open one is the deployed latent's
    deployed_group = groups[0]

    def sum_squares() -> float:
        return squares + sum(float(((np.array(g) - np.mean(g)) ** 2).sum()) for g in groups if g)

    def degrees() -> int:
        return dof + sum(max(len(g) - 1, 0) for g in groups)

    def sigma() -> float:
        return math.sqrt(sum_squares() / degrees())

    expected_behaviour = steps[0]["behaviour"]
    for step in steps:
        episode.append(step)
        assert torch.equal(step["deployed"], deployed)  # the deployed latent changes only at an episode's end
        assert torch.equal(step["behaviour"], expected_behaviour)  # one candidate until its test
        if not step["done"]:
            continue
        episode_return = sum(s["reward"] for s in episode)
        episode = []
        if torch.allclose(expected_behaviour, deployed, rtol=0, atol=1e-6):
            if math.isfinite(episode_return):
                count += 1
                reference = episode_return if count == 1 else reference + (episode_return - reference) / count
                deployed_group.append(episode_return)
            tested = count >= k
        else:
            candidate_returns.append(episode_return)
            tested = len(candidate_returns) == k
            if tested and np.isfinite(candidate_returns).all():
                groups.append(list(candidate_returns))
            gain = margin * sigma() * math.sqrt(1 / k + 1 / count) if tested and margin > 0 else 0.0
            by_margin += int(tested and reference <= np.mean(candidate_returns) < reference + gain)
            if tested and np.mean(candidate_returns) >= reference + gain:
                deployed, reference, count = expected_behaviour, float(np.mean(candidate_returns)), k
                deployed_group = groups[-1]
                deployments += 1
            elif tested:
                rejections += 1
            if tested:
                candidate_returns = []
        if tested:
            expected_behaviour = step["trained"]
    return dict(
        deployed=deployed,
        reference=reference,
        count=count,
        deployments=deployments,
        rejections=rejections,
        squares=sum_squares(),
        dof=degrees(),
        by_margin=by_margin,
    )


@pytest.mark.slow
@pytest.mark.parametrize("episodes, margin", [(1, 0.0), (3, 0.0), (3, 0.5)])
def test_return_gate_deploys_a_candidate_only_on_its_episode_return(bfm, episodes, margin):
    """Each candidate (the trained z at the previous test, while the trained z moves) plays its episodes, and the
    deployed latent -- what predict(deterministic=True) and model.z give -- follows the gate's rule, replayed here from
    the recorded returns; the warm start's episodes (z_r) average into z_r's reference. With a margin, a candidate
    needs a gain of margin standard errors of the returns' pooled spread."""
    model = gated_model(bfm, return_gate_episodes=episodes, return_gate_margin=margin, warm_start_steps=40)
    recorder = GateRecorder()
    model.learn(400 * episodes, callback=recorder)
    steps = recorder.steps

    with torch.no_grad():  # the actions came from the latent recorded as the one acting (no exploration noise here)
        for step in steps[::7]:
            acted = bfm.act(torch.as_tensor(step["obs"]), step["behaviour"], deterministic=True).numpy()
            np.testing.assert_allclose(step["action"], np.clip(acted, -1, 1), atol=1e-5)
    assert not torch.equal(steps[40]["trained"], steps[59]["trained"])  # the trained z moves within an episode
    replay = replay_gate(steps, episodes, torch.as_tensor(model.z_r), None, 0, [], margin)
    assert replay["deployments"] > 0 and replay["rejections"] > 0
    assert model.gate.return_ss == pytest.approx(replay["squares"], rel=1e-5, abs=1e-3)
    assert model.gate.return_dof == replay["dof"]
    assert (replay["by_margin"] > 0) == (margin > 0)  # the margin rejects some candidate the plain gate deploys
    assert model.gate.reference_episodes >= episodes and model.gate.deployments == replay["deployments"]
    assert model.gate.reference == pytest.approx(replay["reference"], abs=1e-4)  # Monitor rounds to 6 decimals
    np.testing.assert_array_equal(model.z, replay["deployed"].numpy())
    assert not np.allclose(model.z, model.policy.actor.z.detach().numpy())
    obs = np.stack([model.observation_space.sample() for _ in range(8)])
    with torch.no_grad():
        expected = bfm.act(torch.as_tensor(obs), replay["deployed"], deterministic=True).numpy()
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], np.clip(expected, -1, 1), atol=1e-6)
    assert model.logger.name_to_value["adaptation/gate_deployments"] == replay["deployments"]


def episodes_of(steps: list[dict]) -> list[list[dict]]:
    """Recorded steps split into episodes."""
    episodes: list[list[dict]] = [[]]
    for step in steps:
        episodes[-1].append(step)
        if step["done"]:
            episodes.append([])
    return episodes[:-1]


@pytest.mark.slow
def test_return_gate_paired_duels_from_shared_reset_states(bfm):
    """With return_gate_paired, each duel is k episodes of the deployed latent then k of one candidate (the trained z
    at the end of the deployed latent's), the candidate's j-th episode starting where the deployed latent's j-th did,
    each duel from new starts; the candidate is deployed iff its mean return reaches the deployed latent's in the duel."""
    k = 2
    model = gated_model(bfm, return_gate_episodes=k, return_gate_paired=True, action_noise=noise())
    recorder = GateRecorder()
    model.learn(20 * 2 * k * 12, callback=recorder)
    episodes = episodes_of(recorder.steps)
    assert len(episodes) == 2 * k * 12
    deployed, deployments, rejections, starts = torch.as_tensor(model.z_r), 0, 0, []
    for duel in range(12):
        played = episodes[2 * k * duel : 2 * k * (duel + 1)]
        reference, candidate = played[:k], played[k:]
        assert all(torch.equal(step["behaviour"], deployed) for episode in reference for step in episode)
        challenger = reference[-1][-1]["trained"]
        assert all(torch.equal(step["behaviour"], challenger) for episode in candidate for step in episode)
        for ours, theirs in zip(reference, candidate, strict=True):
            np.testing.assert_array_equal(ours[0]["obs"], theirs[0]["obs"])
        starts.append(reference[0][0]["obs"])
        reference_return, candidate_return = (
            np.mean([sum(s["reward"] for s in e) for e in g]) for g in (reference, candidate)
        )
        if candidate_return >= reference_return:
            deployed, deployments = challenger, deployments + 1
        else:
            rejections += 1
    assert deployments > 0 and rejections > 0 and model.gate.deployments == deployments
    assert model.gate.reference == pytest.approx(reference_return, abs=1e-4)  # the last duel's
    assert not np.allclose(starts[0], starts[1])  # each duel draws new reset seeds
    np.testing.assert_array_equal(model.z, deployed.numpy())


@pytest.mark.parametrize("warm_start_steps, nan_steps", [(40, ()), (0, (5,))])
def test_return_gate_paired_restarts_a_duel_without_a_candidate_or_a_finite_reference(bfm, warm_start_steps, nan_steps):
    """A duel whose reference ends with the trained z still the deployed latent (a warm start of k episodes) or with a
    non-finite return (a NaN reward) tests nothing: the deployed latent plays a new duel, from new starts."""
    model = gated_model(
        bfm,
        nan_steps=nan_steps,
        return_gate_episodes=2,
        return_gate_paired=True,
        warm_start_steps=warm_start_steps,
        action_noise=noise(),
    )
    recorder = GateRecorder()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the NaN reward's warning
        model.learn(20 * 4, callback=recorder)
    episodes = episodes_of(recorder.steps)
    z_r = torch.as_tensor(model.z_r)
    assert all(torch.equal(step["behaviour"], z_r) for episode in episodes for step in episode)
    assert not np.allclose(episodes[2][0]["obs"], episodes[0][0]["obs"])  # not the first duel's starts
    assert model.gate.deployments == 0 and len(model.gate.duel_reference_returns) == 2  # the second duel's, played


def test_return_gate_paired_starts_a_new_duel_after_load(bfm, tmp_path):
    """Saved mid-duel, a loaded model keeps its deployed latent and counts, and its next learn starts a new duel:
    the deployed latent plays first, from new seeds."""
    kwargs = dict(return_gate_episodes=2, return_gate_paired=True, action_noise=noise())
    model = gated_model(bfm, **kwargs)
    model.learn(20 * 7 + 7)  # in the second duel, after its candidate's first episode
    assert len(model.gate.duel_reference_returns) == 2 and len(model.gate.candidate_returns) == 1
    model.save(tmp_path / "rela.zip")
    loaded = ReLA.load(tmp_path / "rela.zip", bfm=bfm, env=gated_env())
    assert loaded.return_gate_paired and vars(loaded.gate) == vars(model.gate)
    np.testing.assert_array_equal(loaded.z, model.z)
    recorder = GateRecorder()
    loaded.learn(20, reset_num_timesteps=False, callback=recorder)
    assert all(torch.equal(step["behaviour"], model.policy.z_deployed) for step in recorder.steps)
    assert loaded.gate.duel_seeds != model.gate.duel_seeds and len(loaded.gate.duel_reference_returns) == 1


def test_return_gate_waits_for_a_finite_reference(bfm):
    """A NaN reward in the first episode gives z_r no reference: z_r plays again (no candidate could be judged)."""
    model = gated_model(bfm, nan_steps=(5,))
    recorder = GateRecorder()
    with pytest.warns(UserWarning, match="non-finite"):
        model.learn(200, callback=recorder)
    assert torch.equal(recorder.steps[25]["behaviour"], torch.as_tensor(model.z_r))  # the second episode is z_r's
    assert model.gate.reference_episodes >= 1 and math.isfinite(model.gate.reference)
    replay = replay_gate(recorder.steps, 1, torch.as_tensor(model.z_r), None, 0, [])
    assert model.gate.deployments == replay["deployments"]


def test_return_gate_is_saved_and_goes_on_after_load(bfm, tmp_path):
    """Saved mid-episode and loaded, the gate goes on from its saved state: the interrupted episode's candidate plays
    a new episode, judged against the saved reference."""
    model = gated_model(bfm, return_gate_episodes=2, return_gate_margin=0.5, action_noise=noise())
    model.learn(230)
    model.save(tmp_path / "rela.zip")
    loaded = ReLA.load(tmp_path / "rela.zip", bfm=bfm, env=gated_env())
    for key in ("return_gate", "return_gate_episodes", "return_gate_margin"):
        assert getattr(loaded, key) == getattr(model, key), key
    assert vars(loaded.gate) == vars(model.gate)  # its arguments, reference, counts, returns and their spread
    assert len(model.gate.candidate_returns) == 1  # saved between a candidate's two episodes
    for key in ("z_deployed", "z_behaviour"):
        assert torch.equal(getattr(loaded.policy, key), getattr(model.policy, key)), key
    recorder = GateRecorder()
    loaded.learn(200, reset_num_timesteps=False, callback=recorder)
    assert torch.equal(recorder.steps[0]["behaviour"], model.policy.z_behaviour)
    state = (model.policy.z_deployed, model.gate.reference, model.gate.reference_episodes, model.gate.candidate_returns)
    replay = replay_gate(recorder.steps, 2, *state, margin=0.5, squares=model.gate.return_ss, dof=model.gate.return_dof)
    assert loaded.gate.deployments == model.gate.deployments + replay["deployments"]
    assert loaded.gate.reference == pytest.approx(replay["reference"], abs=1e-4)
    assert loaded.gate.return_ss == pytest.approx(replay["squares"], rel=1e-5, abs=1e-3)
    np.testing.assert_array_equal(loaded.z, replay["deployed"].numpy())


def test_a_zip_of_the_earlier_flat_layout_resumes_its_remedies(bfm, tmp_path):
    """Zips saved before the remedies were objects hold their state as flat attributes of ReLA (``gate_reference``,
    ``z_rejections``...): loaded, the remedies resume it, and the flat attributes are gone."""
    model = gated_model(bfm, return_gate_episodes=2, z_acceptance="base", action_noise=noise())
    model.learn(230)
    assert model.gate.deployments > 0 and model.acceptance.rejections > 0
    model.save(tmp_path / "rela.zip")
    with zipfile.ZipFile(tmp_path / "rela.zip") as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    state = {**data.pop("gate")["state"], **data.pop("acceptance")["state"]}
    data.update({flat: state[name] for flat, name in FLAT_STATE.items() if name in state})
    for name in ("critic_warmup", "trust_region", "fit_step"):
        del data[name]
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(tmp_path / "flat.zip", "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
    loaded = ReLA.load(tmp_path / "flat.zip", bfm=bfm, env=gated_env())
    assert vars(loaded.gate) == vars(model.gate) and vars(loaded.acceptance) == vars(model.acceptance)
    assert not any(hasattr(loaded, flat) for flat in FLAT_STATE)
    loaded.learn(100, reset_num_timesteps=False)  # the gate goes on from its reference
    assert loaded.gate.reference_episodes > 0 and loaded.acceptance.rejections > model.acceptance.rejections


def test_return_gate_bad_arguments(bfm):
    with pytest.raises(ValueError, match="return_gate.*adapt='z'"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate=True, adapt="actor")
    with pytest.raises(ValueError, match="return_gate"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, policy_kwargs={"return_gate": True})
    with pytest.raises(TypeError, match="return_gate"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate="yes")
    with pytest.raises(ValueError, match="return_gate_episodes=0"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate=True, return_gate_episodes=0)
    with pytest.raises(ValueError, match="return_gate_episodes=2.*set return_gate"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate_episodes=2)
    for margin in (-1.0, math.nan):
        with pytest.raises(ValueError, match="return_gate_margin=-?nan|return_gate_margin=-1.0: expected"):
            ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate=True, return_gate_episodes=2, return_gate_margin=margin)
    with pytest.raises(ValueError, match="return_gate_margin=1.0 needs.*return_gate_episodes >= 2.*return_gate_episodes=1"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate=True, return_gate_margin=1.0)
    with pytest.raises(ValueError, match="return_gate_margin=1.0 needs.*return_gate=False"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate_margin=1.0)
    with pytest.raises(ValueError, match="return_gate_paired.*set return_gate"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, return_gate_paired=True)
    with pytest.raises(ValueError, match="return_gate_margin=1.0 with return_gate_paired=True"):
        ReLA(
            "BFMPolicy",
            ENV_ID,
            bfm=bfm,
            return_gate=True,
            return_gate_episodes=2,
            return_gate_margin=1.0,
            return_gate_paired=True,
        )
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    model = ReLA("BFMPolicy", make_vec_env(ENV_ID, n_envs=2, seed=0), bfm=bfm, return_gate=True, **FAST)
    with pytest.raises(ValueError, match="return_gate.*one env, got 2"):
        model.learn(10)
    model = ReLA("BFMPolicy", DummyVecEnv([lambda: gym.make(ENV_ID)]), bfm=bfm, return_gate=True, **FAST)
    with pytest.raises(ValueError, match="return_gate.*Monitor"):
        model.learn(10)


def test_the_gated_zoo_config_is_the_default_one_with_the_return_gate(bfm):
    """zoo_hyperparams/rela_gated.yml names the gated variant: rela.yml's default with the gate (and a longer budget),
    for the same tasks, and ReLA takes its arguments."""
    from sb3_latent.zoo import ZOO_HYPERPARAMS_DIR  # here: it imports rl-zoo3 and optuna, which no other test here needs

    plain, gated = (yaml.safe_load((ZOO_HYPERPARAMS_DIR / f"{name}.yml").read_text()) for name in ("rela", "rela_gated"))
    gate = {"return_gate": True, "return_gate_episodes": 3}
    assert gated["default"] == {**plain["default"], **gate, "n_timesteps": gated["default"]["n_timesteps"]}
    assert set(gated) - {"default"} <= set(plain) and ENV_ID in gated
    arguments = {k: v for k, v in gated[ENV_ID].items() if k not in ("policy", "n_timesteps", "noise_type", "noise_std")}
    model = ReLA("BFMPolicy", gated_env(), bfm=bfm, **{**arguments, "batch_size": 32})
    assert isinstance(model.gate, remedies_module.ReturnGate) and model.gate.episodes == 3


def test_warm_start_collects_with_the_zero_shot_policy(bfm):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, warm_start_steps=60, **FAST)
    model.learn(60)
    assert model._n_updates == 0  # nothing is trained during the warm start
    buffer = model.replay_buffer
    obs, actions = buffer.observations[:60, 0], buffer.actions[:60, 0]
    with torch.no_grad():
        expected = bfm.act(obs, model.policy.z_r).numpy()
    np.testing.assert_allclose(actions, expected, rtol=1e-6, atol=1e-6)  # not uniform random actions
    model.learn(10, reset_num_timesteps=False)
    assert model._n_updates == 10  # updates start right after


def test_warm_start_noise_is_the_exploration_noise(bfm):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, warm_start_steps=200, action_noise=noise(0.1), **FAST)
    model.learn(200)
    obs, actions = model.replay_buffer.observations[:200, 0], model.replay_buffer.actions[:200, 0]
    with torch.no_grad():
        deviation = actions - bfm.act(obs, model.policy.z_r).numpy()
    inside = np.abs(actions) < 1  # unclipped steps: the deviation is the N(0, 0.1) noise
    assert abs(deviation[inside].std() - 0.1) < 0.02 and abs(deviation[inside].mean()) < 0.02


def test_nonfinite_step_is_skipped(bfm, tmp_path):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), **FAST)
    model.learn(50)
    z, critic = model.z, [p.clone() for p in model.critic.parameters()]
    size = model.replay_buffer.size()
    # Every loss and gradient becomes NaN (the actor step runs on the next states).
    model.replay_buffer.observations[:size] = np.nan
    model.replay_buffer.next_observations[:size] = np.nan
    model.train(gradient_steps=4, batch_size=16)
    np.testing.assert_array_equal(model.z, z)
    assert all(torch.equal(a, b) for a, b in zip(critic, model.critic.parameters(), strict=True))
    assert np.isfinite(model.z).all()
    assert model.logger.name_to_value["train/nonfinite_skipped_critic"] == 4
    assert model.logger.name_to_value["train/nonfinite_skipped_actor"] == 0  # no actor step follows a skipped critic step
    model.save(tmp_path / "rela.zip")  # the counts are saved, as the rejected z steps and dropped transitions are
    loaded = ReLA.load(tmp_path / "rela.zip", bfm=bfm, env=gym.make(ENV_ID))
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.logger.name_to_value["train/nonfinite_skipped_critic"] == 4


def test_nan_in_rewards_only_skips_the_critic(bfm):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), **FAST)
    model.learn(50)
    critic = [p.clone() for p in model.critic.parameters()]
    model.replay_buffer.rewards[: model.replay_buffer.size()] = np.inf
    model.train(gradient_steps=3, batch_size=16)
    assert all(torch.equal(a, b) for a, b in zip(critic, model.critic.parameters(), strict=True))
    assert model.logger.name_to_value["train/nonfinite_skipped_critic"] == 3
    assert model.logger.name_to_value["train/nonfinite_skipped_actor"] == 0


def test_seeded_runs_are_reproducible(bfm):
    def run(seed: int) -> tuple[np.ndarray, list[torch.Tensor]]:
        model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), z_init="random", batch_size=32, seed=seed)
        model.learn(120)
        return model.z, [p.detach().clone() for p in model.critic.parameters()]

    (z1, c1), (z2, c2), (z3, _) = run(3), run(3), run(4)
    np.testing.assert_array_equal(z1, z2)
    assert all(torch.equal(a, b) for a, b in zip(c1, c2, strict=True))
    assert not np.array_equal(z1, z3)


def test_load_from_checkpoint_path_and_wrong_bfm(tmp_path, make_tiny_fb):
    bfm = make_tiny_fb()
    bfm.save(tmp_path / "bfm")
    model = ReLA("BFMPolicy", ENV_ID, bfm=str(tmp_path / "bfm"), action_noise=noise(), **FAST)
    model.learn(30)
    model.save(tmp_path / "rela.zip")
    obs = np.stack([model.observation_space.sample() for _ in range(8)])
    loaded = ReLA.load(tmp_path / "rela.zip")  # the BFM comes back from the recorded checkpoint
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert loaded.bfm_fingerprint == bfm_fingerprint(loaded.bfm)
    with pytest.raises(ValueError, match="not the one this model was adapted on"):
        ReLA.load(tmp_path / "rela.zip", bfm=make_tiny_fb(seed=1))


def test_load_from_another_working_directory(tmp_path, monkeypatch, make_tiny_fb):
    """A BFM given by a relative path is recorded by its absolute one: load() works from elsewhere."""
    make_tiny_fb().save(tmp_path / "runs" / "fb")
    monkeypatch.chdir(tmp_path)
    model = ReLA("BFMPolicy", ENV_ID, bfm="runs/fb", **FAST)
    model.save(tmp_path / "rela.zip")
    monkeypatch.chdir(tmp_path / "runs")
    assert ReLA.load(tmp_path / "rela.zip").bfm_source == str(tmp_path / "runs" / "fb")
    (tmp_path / "runs" / "fb").rename(tmp_path / "runs" / "moved")
    with pytest.raises(CheckpointError, match="pass it as load"):
        ReLA.load(tmp_path / "rela.zip")


def test_in_memory_bfm_must_be_given_on_load(bfm, tmp_path):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, **FAST)
    model.save(tmp_path / "rela.zip")
    with pytest.raises(ValueError, match="pass it to load"):
        ReLA.load(tmp_path / "rela.zip")


def test_clear_errors(bfm):
    with pytest.raises(ValueError, match="z_init"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, z_init="zero")
    with pytest.raises(ValueError, match="adapt"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, adapt="weights")
    wrong = FBModel(5, 2, bfm.config)
    wrong.set_inference_buffer(InferenceBuffer(*(np.zeros((4, d), np.float32) for d in (5, 2, 5)), np.zeros((4, 4))))
    with pytest.raises(ValueError, match="obs_dim is 5"):
        ReLA("BFMPolicy", ENV_ID, bfm=wrong)
    # Values as a YAML file or -params can give them: a float where an int goes, a truthy string for False.
    for bad, message in (
        ({"gradient_steps": 1.5}, "ReLA: gradient_steps must be an int, got 1.5"),
        ({"warm_start_steps": "100"}, "ReLA: warm_start_steps must be an int, got '100'"),
        ({"residual_critic": "false"}, "ReLA: residual_critic must be a bool"),
    ):
        with pytest.raises(TypeError, match=message):
            ReLA("BFMPolicy", ENV_ID, bfm=bfm, **bad)
    # The reward inference names the domains (relabelling another domain's buffer would only fail on a shape).
    with pytest.raises(
        ValueError, match="the BFM was trained on domain 'pointmass_maze', but the task env sb3_latent/walker-walk-v0"
    ):
        ReLA("BFMPolicy", "sb3_latent/walker-walk-v0", bfm="pointmass_maze_fb")


def test_gamma_defaults_to_the_bfm_discount(bfm):
    assert ReLA("BFMPolicy", ENV_ID, bfm=bfm).gamma == bfm.config.discount


def test_accepts_a_latent_env(bfm, tmp_path, make_tiny_fb):
    from sb3_latent.latent_env import BFMLatentEnv

    latent = BFMLatentEnv(ENV_ID, bfm=bfm)
    model = ReLA("BFMPolicy", latent, action_noise=noise(), **FAST)
    assert model.action_space.shape == (2,)  # it acts on the task env, with env actions
    np.testing.assert_array_equal(model.w_r, latent.w_r)
    np.testing.assert_array_equal(model.z_r, latent.z_r)
    model.learn(20)
    model.save(tmp_path / "rela.zip")
    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    loaded = ReLA.load(tmp_path / "rela.zip", env=latent)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    with pytest.raises(ValueError, match="its own BFM"):
        ReLA("BFMPolicy", latent, bfm=make_tiny_fb(seed=1))


def test_callbacks_and_vec_env(bfm):
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.monitor import Monitor

    env = make_vec_env(ENV_ID, n_envs=2, seed=0)
    callback = EvalCallback(Monitor(gym.make(ENV_ID)), eval_freq=40, n_eval_episodes=1)
    model = ReLA("BFMPolicy", env, bfm=bfm, action_noise=noise(), **FAST)
    model.learn(80, callback=callback)
    assert callback.n_calls == 40 and np.isfinite(callback.last_mean_reward)  # one evaluation ran


def test_replay_buffer_caches_the_frozen_base_value(bfm, tmp_path):
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_latent.rela.buffers import BaseValueReplayBuffer

    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), warm_start_steps=40, **FAST)
    model.learn(120)
    buffer = model.replay_buffer
    assert isinstance(buffer, BaseValueReplayBuffer)
    buffer.update_cache()
    size = buffer.size()
    obs, actions = torch.as_tensor(buffer.observations[:size, 0]), torch.as_tensor(buffer.actions[:size, 0])
    with torch.no_grad():
        expected = (bfm.successor_features(obs, actions, model.policy.z_r) * model.policy.w_r).sum(-1)
    np.testing.assert_allclose(buffer.base_values[:size, 0], expected.numpy(), rtol=1e-5, atol=1e-6)
    data = buffer.sample(16)
    with torch.no_grad():
        torch.testing.assert_close(
            data.base_values, model.policy.base_q(data.observations, data.actions), rtol=1e-5, atol=1e-6
        )
        # The stored state-only parts of s' finish into pi_z(s') and psi(s', pi_z(s'), z_r)^T w_r.
        next_actions = model.actor(data.next_observations)
        torch.testing.assert_close(model.actor.forward_from_observation_part(data.next_state_parts["actor"]), next_actions)
        torch.testing.assert_close(
            model.policy.base_q(data.next_observations, next_actions, data.next_state_parts["successor"]),
            model.policy.base_q(data.next_observations, next_actions),
            rtol=1e-5,
            atol=1e-5,
        )

    # Saved and reloaded, the buffer recomputes its values with the model it is loaded into.
    model.save_replay_buffer(tmp_path / "buffer")
    other = ReLA("BFMPolicy", ENV_ID, bfm=bfm, **FAST)
    other.load_replay_buffer(tmp_path / "buffer")
    assert other.replay_buffer._n_pending == size
    other.replay_buffer.update_cache()
    np.testing.assert_allclose(other.replay_buffer.base_values[:size], buffer.base_values[:size], rtol=1e-5, atol=1e-6)

    # Same maths as recomputing the base value at every update (SB3's plain buffer).
    def run(replay_buffer_class):
        m = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), replay_buffer_class=replay_buffer_class, **FAST)
        m.learn(80)
        return m.z, [p.detach().clone() for p in m.critic.parameters()]

    (z_cached, critic_cached), (z_plain, critic_plain) = run(None), run(ReplayBuffer)
    np.testing.assert_allclose(z_cached, z_plain, rtol=1e-4, atol=1e-5)
    for a, b in zip(critic_cached, critic_plain, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert not np.allclose(z_cached, ReLA("BFMPolicy", ENV_ID, bfm=bfm, **FAST).z_r, atol=1e-4)  # z moved: the check has teeth


def test_next_state_parts_follow_the_adapted_parameters(bfm):
    """What the buffer stores of s' must not depend on what adaptation trains: with ReLA-a
    (the actor's weights train) only psi's part is stored; without the residual critic only
    the actor's; with ``cache_next_state_parts=False`` neither."""
    cases = [
        ({}, {"actor", "successor"}),
        ({"adapt": "actor"}, {"successor"}),
        ({"residual_critic": False}, {"actor"}),
        ({"replay_buffer_kwargs": {"cache_next_state_parts": False}}, None),
    ]
    for kwargs, expected in cases:
        model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), **{**FAST, **kwargs})
        model.learn(30)
        parts = model.replay_buffer.sample(4).next_state_parts
        assert (None if parts is None else set(parts)) == expected, kwargs


def test_replay_cache_fills_when_a_sample_draws_a_new_row(bfm):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), **FAST)
    model.learn(40)
    buffer = model.replay_buffer
    buffer.update_cache()
    obs = np.zeros((1, 4), np.float32)
    buffer.add(obs, obs + 0.1, np.zeros((1, 2), np.float32), np.zeros(1), np.zeros(1), [{}])
    new_row = buffer.pos - 1
    buffer._get_samples(np.array([0, 1]))  # old rows only: nothing to compute yet
    assert buffer._n_pending == 1
    data = buffer._get_samples(np.array([0, new_row]))
    assert buffer._n_pending == 0
    with torch.no_grad():
        expected = model.policy.base_q(torch.as_tensor(obs), torch.zeros(1, 2))
    torch.testing.assert_close(data.base_values[1:], expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("buffer_size", [64, 100_000])  # wrapped around, and far from full
def test_next_state_parts_stay_right_as_the_cache_grows_and_wraps(bfm, buffer_size):
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), buffer_size=buffer_size, **FAST)
    model.learn(150)
    buffer = model.replay_buffer
    buffer.update_cache()
    size = buffer.size()
    actor_part = buffer.next_state_parts["actor"]
    assert len(actor_part) == min(buffer_size, 1024)  # memory follows the stored rows
    with torch.no_grad():
        expected = actor_observation_part(bfm.actor, torch.as_tensor(buffer.next_observations[:size, 0]))
    torch.testing.assert_close(torch.as_tensor(actor_part[:size, 0]), expected)


def test_set_env_with_vec_normalize_turns_the_replay_cache_off(bfm):
    """The cache holds values of raw observations: once the critic sees VecNormalize's
    normalised ones, every value must be recomputed from the sampled batch."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), **FAST)
    model.learn(40)
    assert model.replay_buffer.sample(4).next_state_parts is not None
    model.set_env(VecNormalize(DummyVecEnv([lambda: gym.make(ENV_ID)])))
    model.learn(20, reset_num_timesteps=False)
    data = model.replay_buffer.sample(4, env=model.get_vec_normalize_env())
    assert data.base_values is None and data.next_state_parts is None


@pytest.mark.parametrize("steps", [40, 300])  # a buffer partly filled, and one that wrapped around
def test_replay_buffer_files_round_trip_without_pickle(bfm, tmp_path, steps):
    """save_replay_buffer writes an .npz read with allow_pickle=False: the same transitions, write
    position and flags come back, and a seeded sample draws the same rows; SB3's pickle is refused."""
    import pickle

    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, action_noise=noise(), buffer_size=256, **FAST)
    model.learn(steps)
    model.save_replay_buffer(tmp_path / "buffer")
    other = ReLA("BFMPolicy", ENV_ID, bfm=bfm, buffer_size=256, **FAST)
    other.load_replay_buffer(tmp_path / "buffer")
    saved, loaded = model.replay_buffer, other.replay_buffer
    assert (
        type(loaded) is type(saved) and (loaded.pos, loaded.full) == (saved.pos, saved.full) and loaded.full == (steps > 256)
    )
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(saved, name))
    np.random.seed(0)
    expected = saved.sample(8)
    np.random.seed(0)
    got = loaded.sample(8)
    torch.testing.assert_close(got.base_values, expected.base_values, rtol=1e-5, atol=1e-6)

    with open(tmp_path / "buffer.pkl", "wb") as f:
        pickle.dump({"not": "a buffer"}, f)
    with pytest.raises(ValueError, match="not a replay buffer saved by this package"):
        other.load_replay_buffer(tmp_path / "buffer.pkl")
    wrong = ReLA("BFMPolicy", gym.make(ENV_ID), bfm=bfm, **FAST)
    wrong.observation_space = gym.spaces.Box(-1, 1, (5,))
    with pytest.raises(ValueError, match="'observations' has shape"):
        wrong.load_replay_buffer(tmp_path / "buffer")


def test_replay_buffer_files_with_two_envs_memory_optimised_and_exact_paths(bfm, tmp_path):
    """Two envs: the per-env size and the env count come back (a 1-env model is refused);
    optimize_memory_usage: the last transition's next observation survives; a path with a
    suffix (CheckpointCallback's ".pkl") is written exactly there."""
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.vec_env import DummyVecEnv

    two = DummyVecEnv([lambda: gym.make(ENV_ID)] * 2)
    model = ReLA("BFMPolicy", two, bfm=bfm, buffer_size=256, **FAST)
    model.learn(300)  # 150 steps of 2 envs: the 128-row buffer wrapped
    model.save_replay_buffer(tmp_path / "rb_100_steps.pkl")
    assert (tmp_path / "rb_100_steps.pkl").is_file() and not (tmp_path / "rb_100_steps.pkl.npz").exists()
    other = ReLA("BFMPolicy", DummyVecEnv([lambda: gym.make(ENV_ID)] * 2), bfm=bfm, buffer_size=256, **FAST)
    other.load_replay_buffer(tmp_path / "rb_100_steps.pkl")
    assert other.replay_buffer.buffer_size == 128 and other.replay_buffer.full
    np.testing.assert_array_equal(other.replay_buffer.observations, model.replay_buffer.observations)
    with pytest.raises(ValueError, match="2 envs, but this model steps 1"):
        ReLA("BFMPolicy", ENV_ID, bfm=bfm, **FAST).load_replay_buffer(tmp_path / "rb_100_steps.pkl")

    lean = ReLA(
        "BFMPolicy",
        ENV_ID,
        bfm=bfm,
        replay_buffer_class=ReplayBuffer,
        buffer_size=64,
        optimize_memory_usage=True,
        replay_buffer_kwargs={"handle_timeout_termination": False},
        **FAST,
    )
    lean.learn(40)
    lean.save_replay_buffer(tmp_path / "lean")
    lean_copy = ReLA("BFMPolicy", ENV_ID, bfm=bfm, replay_buffer_class=ReplayBuffer, buffer_size=64, **FAST)
    lean_copy.load_replay_buffer(tmp_path / "lean")
    pos = lean.replay_buffer.pos
    np.testing.assert_array_equal(lean_copy.replay_buffer.observations[: pos + 1], lean.replay_buffer.observations[: pos + 1])
    assert lean_copy.replay_buffer.observations[pos].any()  # the next observation of the last transition


def test_update_to_data_ratio(bfm):
    """gradient_steps updates every train_freq env steps: UTD = gradient_steps / train_freq."""
    model = ReLA("BFMPolicy", ENV_ID, bfm=bfm, train_freq=2, gradient_steps=3, policy_delay=3, **FAST)
    model.learn(60)
    assert model._n_updates == 90
    assert model.logger.name_to_value["train/n_updates"] == 90


def test_a_vec_env_of_latent_envs_is_refused(bfm, tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_latent import BFMLatentEnv

    bfm.save(tmp_path / "bfm")
    latent = DummyVecEnv([lambda: BFMLatentEnv(ENV_ID, tmp_path / "bfm")])
    with pytest.raises(ValueError, match="VecEnv of latent envs"):
        ReLA("BFMPolicy", latent)


def test_a_shipped_model_is_recorded_by_name():
    """bfm= a shipped model's name is saved as that name (the zip then loads on any install)."""
    model = ReLA("BFMPolicy", ENV_ID, bfm="pointmass_maze_hilp", **FAST)
    assert model.bfm_source == "pointmass_maze_hilp" and model.bfm.kind == "hilp"


@pytest.mark.parametrize("kind", ["fb", "hilp", "psm"])
def test_state_parts_reproduce_act_and_q_value(kind):
    """ReLA's buffer stores the z-free part of pi_z(s) and the action-free part of psi(s, ., z);
    finishing them from those parts must give the full networks' outputs (Q through the value head)."""
    model_cls, _ = MODELS[kind]
    torch.manual_seed(0)
    model = model_cls(4, 2, model_cls.config_class(z_dim=8, hidden_dim=32, embedding_dim=16)).eval()
    assert has_state_parts(model)
    obs = torch.rand(64, 4) * 0.6 - 0.3
    action, w = torch.rand(64, 2) * 2 - 1, torch.randn(8)
    with torch.no_grad():
        for latent in (model.sample_z(1)[0], model.sample_z(64)):  # one latent for the batch, or one per row
            actions = actor_from_observation_part(model.actor, actor_observation_part(model.actor, obs), latent)
            torch.testing.assert_close(actions, model.act(obs, latent))
            part = successor_latent_part(model.successor_network, obs, latent.expand(64, -1))
            value = value_from_latent_part(model.successor_network, part, obs, action, w).mean(0).squeeze(-1)
            torch.testing.assert_close(value, model.successor_features(obs, action, latent) @ w)


class WholeForwardsBFM(BaseBFM):
    """A BFM that implements only the interface (act, successor_features, features,
    reward_weights), here by calling an FB model's networks whole: it has no state parts."""

    kind = "whole_forwards_test"

    def __init__(self, fb: FBModel) -> None:
        super().__init__(fb.obs_dim, fb.action_dim, fb.config, domain=fb.domain)
        self.fb = fb
        self.inference_buffer = fb.inference_buffer

    def act(self, obs, z, deterministic=True):
        return self.fb.act(obs, z, deterministic)

    def successor_features(self, obs, action, z):
        return self.fb.successor_features(obs, action, z)

    def features(self, obs):
        return self.fb.features(obs)

    def reward_weights(self, next_obs, reward):
        return self.fb.reward_weights(next_obs, reward)


def test_a_bfm_without_state_parts_adapts_through_its_interface(bfm):
    """The generic path (issue 19): ReLA on a BFM with only BaseBFM's contract caches the base
    value, no next-state parts, and tracks ReLA on the same networks with the parts (same maths)."""
    generic = WholeForwardsBFM(bfm)
    assert not has_state_parts(generic)
    obs, action, z = torch.rand(16, 4) * 0.6 - 0.3, torch.rand(16, 2) * 2 - 1, bfm.sample_z(1)[0]
    with torch.no_grad():
        torch.testing.assert_close(generic.q_value(obs, action, z, z), bfm.q_value(obs, action, z, z), rtol=1e-5, atol=1e-5)
    runs = {}
    for name, model_bfm in (("parts", bfm), ("generic", generic)):
        model = ReLA("BFMPolicy", ENV_ID, bfm=model_bfm, action_noise=noise(), **FAST)
        model.learn(60)
        runs[name] = model
    data = runs["generic"].replay_buffer.sample(8)
    assert data.base_values is not None and data.next_state_parts is None
    assert runs["parts"].replay_buffer.sample(8).next_state_parts
    np.testing.assert_allclose(runs["generic"].z, runs["parts"].z, atol=1e-4)
