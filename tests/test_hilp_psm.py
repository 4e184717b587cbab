"""HILP and PSM: training on a tiny synthetic dataset, the BFM contract, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sb3_latent.bfm import (
    CheckpointError,
    HILPConfig,
    HILPModel,
    InferenceBuffer,
    OfflineReplay,
    PSMConfig,
    PSMModel,
    infer_task_z,
    load_bfm,
    load_pretrained,
)
from sb3_latent.bfm.psm import codebook_action
from sb3_latent.bfm.train import MODELS

OBS_DIM, ACTION_DIM, Z_DIM = 4, 2, 8
STEPS = 400
#: Small networks and short horizons (discounts 0.5) so that the TD losses settle in STEPS updates.
SMALL = dict(z_dim=Z_DIM, hidden_dim=64, embedding_dim=64, feature_hidden_dim=64, batch_size=64, discount=0.5)
CONFIGS = {
    "hilp": HILPConfig.preset("cpu", **SMALL, feature_discount=0.5),
    "psm": PSMConfig.preset("cpu", **SMALL, feature_steps=STEPS // 2, codebook_size=64, basis_dim=Z_DIM),
}
#: The losses that must fall: feature learning, then successor features.
LOSSES = {"hilp": ("hilp_value_loss", "sf_loss"), "psm": ("psm_loss", "sf_loss")}


def synthetic_data(n: int = 2000, seed: int = 0) -> dict[str, np.ndarray]:
    """Transitions of a noisy linear system s' = A s + B a + noise, with random states and actions."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, OBS_DIM)).astype(np.float32)
    action = rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32)
    dynamics = 0.9 * np.eye(OBS_DIM) + 0.1 * np.roll(np.eye(OBS_DIM), 1, axis=1)
    control = 0.1 * rng.normal(size=(ACTION_DIM, OBS_DIM))
    next_obs = (obs @ dynamics.T + action @ control + 0.01 * rng.normal(size=obs.shape)).astype(np.float32)
    return {"observation": obs, "action": action, "next_observation": next_obs, "discount": np.ones(n, np.float32)}


def replay_of(data: dict[str, np.ndarray]) -> OfflineReplay:
    """The synthetic transitions as a replay, each its own one-step episode."""
    steps_left = np.zeros(len(data["observation"]), dtype=np.int64)
    return OfflineReplay(
        data["observation"], data["action"], data["next_observation"], data["discount"], steps_left=steps_left
    )


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    return synthetic_data()


@pytest.fixture(scope="module", params=["hilp", "psm"])
def trained(request, data):
    """(name, trainer, per-update losses) after STEPS updates."""
    name = request.param
    model_cls, trainer_cls = MODELS[name]
    torch.manual_seed(0)
    model = model_cls(OBS_DIM, ACTION_DIM, CONFIGS[name])
    model.set_inference_buffer(
        InferenceBuffer(
            observation=data["observation"],
            action=data["action"],
            next_observation=data["next_observation"],
            next_physics=np.zeros((len(data["observation"]), 3)),
        )
    )
    trainer = trainer_cls(model, seed=0)
    history = [trainer.update(trainer.sample(replay_of(data))) for _ in range(STEPS)]
    return name, trainer, history


def test_losses_fall(trained):
    name, _, history = trained
    for key in LOSSES[name]:
        values = [losses[key] for losses in history if key in losses]
        assert len(values) >= 100, key
        assert np.mean(values[-50:]) < np.mean(values[:50]), f"{name}: {key} did not fall"


def test_schedules(trained):
    """HILP trains features and successor features together; PSM features first, then frozen."""
    name, trainer, history = trained
    feature_key = LOSSES[name][0]
    split = trainer.model.config.feature_steps
    assert all(feature_key in h and "sf_loss" not in h for h in history[:split])
    if name == "hilp":
        assert split == 0 and all(feature_key in h and "sf_loss" in h for h in history)
    else:
        assert split > 0 and all("sf_loss" in h and feature_key not in h for h in history[split:])


def test_contract(trained, data):
    name, trainer, _ = trained
    model = trainer.export_model()
    n = 32
    obs = data["observation"][:n]
    z = model.sample_z(n)
    assert torch.allclose(z.norm(dim=-1), torch.full((n,), math.sqrt(Z_DIM)), atol=1e-4)
    for deterministic in (True, False):
        action = model.act(obs, z, deterministic=deterministic)
        assert action.shape == (n, ACTION_DIM)
        assert action.abs().max() <= 1.0
    assert model.successor_features(obs, data["action"][:n], z).shape == (n, Z_DIM)
    features = model.features(obs)
    assert features.shape == (n, Z_DIM)
    if name == "psm":  # varphi is l2-normalised; HILP's phi is not
        assert torch.allclose(features.norm(dim=-1), torch.full((n,), math.sqrt(Z_DIM)), atol=1e-4)

    # A reward exactly linear in the features regresses back to its weights, at their scale.
    next_obs = data["next_observation"]
    true_weights = 3.0 * torch.randn(Z_DIM, generator=torch.Generator().manual_seed(1))
    reward = model.features(next_obs) @ true_weights
    weights = model.reward_weights(next_obs, reward)
    assert weights.shape == (Z_DIM,)
    torch.testing.assert_close(weights, true_weights, atol=1e-2 * true_weights.abs().max().item(), rtol=0)
    z_r = model.infer_z(next_obs, reward)
    assert torch.allclose(z_r.norm(), torch.tensor(math.sqrt(Z_DIM)), atol=1e-4)
    torch.testing.assert_close(z_r, model.project_z(weights))


def test_checkpoint_round_trip(trained, data, tmp_path):
    name, trainer, _ = trained
    model = trainer.export_model()
    model.save(tmp_path / name)
    loaded = load_bfm(tmp_path / name)
    assert type(loaded) is type(model) and loaded.config == model.config
    obs, action = data["observation"][:16], data["action"][:16]
    z = model.sample_z(16, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(loaded.act(obs, z), model.act(obs, z), rtol=0, atol=0)
    torch.testing.assert_close(
        loaded.successor_features(obs, action, z), model.successor_features(obs, action, z), rtol=0, atol=0
    )
    torch.testing.assert_close(loaded.features(obs), model.features(obs), rtol=0, atol=0)
    np.testing.assert_array_equal(loaded.inference_buffer.next_observation, data["next_observation"])

    other = PSMModel if name == "hilp" else HILPModel
    with pytest.raises(CheckpointError, match=r"config\.json.*'kind'"):
        other.load(tmp_path / name)


def test_trainer_resumes_exactly(trained, data):
    """The saved trainer state (targets, PSM's decomposition, optimisers, generator) continues
    training exactly as the original trainer does."""
    name, trainer, _ = trained
    model_cls, trainer_cls = MODELS[name]
    resumed = trainer_cls(model_cls(OBS_DIM, ACTION_DIM, trainer.model.config), seed=123)
    # Cloned, as a saved file would be: the live tensors would share Adam's moments.
    resumed.load_state_tensors({key: value.clone() for key, value in trainer.state_tensors().items()})
    replay = replay_of(data)
    for _ in range(2):
        expected = trainer.update(trainer.sample(replay))
        assert resumed.update(resumed.sample(replay)) == expected


def test_codebook_policies_are_deterministic_and_distinct():
    obs = torch.randn(6, OBS_DIM, generator=torch.Generator().manual_seed(0))
    seeds = torch.tensor([0, 0, 1, 2, 3, 65535])
    action = codebook_action(obs, seeds, ACTION_DIM)
    assert action.shape == (6, ACTION_DIM) and action.abs().max() < 1.0
    torch.testing.assert_close(codebook_action(obs, seeds, ACTION_DIM), action, rtol=0, atol=0)
    same_state = codebook_action(obs[:1].expand(4, -1), torch.arange(4), ACTION_DIM)
    assert torch.cdist(same_state, same_state).add(torch.eye(4)).min() > 1e-3


@pytest.mark.parametrize("config_cls", [HILPConfig, PSMConfig])
def test_presets(config_cls):
    cpu = config_cls.preset("cpu", "walker")
    assert (cpu.z_dim, cpu.hidden_dim, cpu.batch_size, cpu.lr_sf, cpu.tau) == (50, 256, 256, 1e-3, 0.01)
    paper = config_cls.preset("paper", "pointmass_maze")
    assert (paper.z_dim, paper.hidden_dim, paper.batch_size, paper.discount, paper.tau) == (100, 1024, 1024, 0.99, 0.01)
    assert config_cls.preset("paper", "cheetah").z_dim == 50
    with pytest.raises(ValueError, match="preset"):
        config_cls.preset("huge")


def test_paper_table_values():
    hilp = HILPConfig.preset("paper", "walker")
    assert (hilp.expectile, hilp.feature_discount, hilp.feature_tau, hilp.lr_features) == (0.5, 0.98, 0.005, 1e-5)
    psm = PSMConfig.preset("paper", "walker")
    assert (psm.z_dim, psm.codebook_size, psm.feature_steps, psm.ortho_coef) == (100, 2**16, 400_000, 1.0)


def test_the_shipped_hilp_model_loads_and_infers_task_latents():
    bfm = load_pretrained("pointmass_maze_hilp")
    assert bfm.kind == "hilp" and (bfm.obs_dim, bfm.action_dim, bfm.z_dim) == (4, 2, 50)
    z_top_left = infer_task_z(bfm, "sb3_latent/pointmass_maze-reach_top_left-v0")
    z_bottom_right = infer_task_z(bfm, "sb3_latent/pointmass_maze-reach_bottom_right-v0")
    assert z_top_left.norm().item() == pytest.approx(math.sqrt(50), rel=1e-5)
    # Opposite corners of the maze get clearly different latents.
    assert torch.nn.functional.cosine_similarity(z_top_left, z_bottom_right, dim=0) < 0.9


# -- HILP's goals: later states of the same trajectory ------------------------------------------
def chain_episodes(n_states: int = 8, episodes: int = 40, length: int = 30, seed: int = 0) -> dict[str, np.ndarray]:
    """Random walks on a chain of ``n_states`` cells (one-hot observations), one episode after the other."""
    rng = np.random.default_rng(seed)
    eye = np.eye(n_states, dtype=np.float32)
    parts: dict[str, list[np.ndarray]] = {key: [] for key in ("observation", "action", "next_observation", "steps_left")}
    for _ in range(episodes):
        cells = [int(rng.integers(n_states))]
        moves = rng.choice([-1, 1], size=length)
        for move in moves:
            cells.append(int(np.clip(cells[-1] + move, 0, n_states - 1)))
        cells = np.array(cells)
        parts["observation"].append(eye[cells[:-1]])
        parts["next_observation"].append(eye[cells[1:]])
        parts["action"].append(moves[:, None].astype(np.float32))
        parts["steps_left"].append(np.arange(length - 1, -1, -1))
    data = {key: np.concatenate(value) for key, value in parts.items()}
    data["discount"] = np.ones(len(data["action"]), np.float32)
    return data


def test_future_goals_are_later_states_of_the_same_episode():
    episodes, length = 50, 30
    episode, step = np.divmod(np.arange(episodes * length), length)
    obs = np.stack([episode, step], axis=1).astype(np.float32)  # each state names its episode and step
    next_obs = np.stack([episode, step + 1], axis=1).astype(np.float32)
    replay = OfflineReplay(
        obs, np.zeros((len(obs), 1), np.float32), next_obs, np.ones(len(obs), np.float32), steps_left=length - 1 - step
    )
    batch = replay.sample(20_000, torch.Generator().manual_seed(0), future_discount=0.9)
    (here_episode, here_step), (goal_episode, goal_step) = batch.obs.T, batch.future_obs.T
    assert torch.equal(goal_episode, here_episode)  # never another episode's state
    assert (goal_step > here_step).all() and (goal_step <= length).all()  # later, and not past the episode's end
    # From the first half of an episode the offset is (nearly) uncut: geometric with mean 1 / (1 - 0.9) = 10.
    offsets = (goal_step - here_step)[here_step < 5]
    assert 9.0 < offsets.mean() < 10.5 and (offsets == 1).float().mean().item() == pytest.approx(0.1, abs=0.02)
    with pytest.raises(ValueError, match="steps_left"):
        OfflineReplay(obs, np.zeros((len(obs), 1), np.float32), next_obs, np.ones(len(obs), np.float32)).sample(
            4, future_discount=0.9
        )


def test_a_hilp_batch_without_future_goals_is_refused(data):
    trainer = MODELS["hilp"][1](HILPModel(OBS_DIM, ACTION_DIM, CONFIGS["hilp"]), seed=0)
    plain = OfflineReplay(data["observation"], data["action"], data["next_observation"], data["discount"])
    with pytest.raises(ValueError, match="future"):
        trainer.update(plain.sample(8, trainer.generator))
    assert trainer.num_updates == 0
    with pytest.raises(ValueError, match="future_goal_prob"):
        HILPConfig(future_goal_prob=0.8, next_goal_prob=0.3)


@pytest.mark.slow
def test_hilp_distances_order_a_chain_by_its_shortest_paths():
    """Trained on random walks, ||phi(s) - phi(g)|| grows with the number of steps from s to g: with
    expectile 0.9 (towards the optimal value) about one unit per step of the shortest path."""
    data = chain_episodes()
    sizes = dict(z_dim=8, feature_hidden_dim=64, hidden_dim=32, embedding_dim=32, batch_size=128)
    config = HILPConfig.preset("cpu", **sizes, expectile=0.9, feature_tau=0.05)
    torch.manual_seed(0)
    model = HILPModel(8, 1, config)
    trainer = MODELS["hilp"][1](model, seed=0)
    replay = OfflineReplay(
        data["observation"], data["action"], data["next_observation"], data["discount"], steps_left=data["steps_left"]
    )
    for _ in range(600):
        trainer.update(trainer.sample(replay))
    with torch.no_grad():
        phi = model.feature_net(torch.eye(8))
    distance = torch.cdist(phi, phi)
    by_steps = [distance.diagonal(k).mean().item() for k in range(1, 8)]  # mean distance of the cells k steps apart
    assert all(near < far for near, far in zip(by_steps, by_steps[1:], strict=False)), by_steps
    assert by_steps[-1] / by_steps[0] > 5, by_steps  # 7 steps against 1 (a random walk's hitting times grow faster)
