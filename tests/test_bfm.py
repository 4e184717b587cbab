"""FB: contracts, training, checkpoints (round trip, resume, every bad input)."""

import dataclasses
import json
import math
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_latent.bfm import CheckpointError, FBConfig, FBModel, FBTrainer, InferenceBuffer, OfflineReplay, load_bfm
from sb3_latent.bfm import checkpoint as bfm_checkpoint
from sb3_latent.bfm.nn import project_to_cap, project_to_sphere
from sb3_latent.bfm.trainer import TRAINER_FILE

OBS_DIM, ACTION_DIM = 4, 2
TINY = FBConfig(z_dim=8, hidden_dim=32, embedding_dim=16, backward_hidden_dim=32, batch_size=64, weight_ema=0.99)


def random_transitions(n: int = 2000, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-0.3, 0.3, (n, OBS_DIM)).astype(np.float32)
    action = rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32)
    next_obs = np.clip(obs + 0.05 * np.pad(action, ((0, 0), (0, OBS_DIM - ACTION_DIM))), -0.3, 0.3).astype(np.float32)
    return obs, action, next_obs


def make_model(seed: int = 0) -> FBModel:
    torch.manual_seed(seed)
    model = FBModel(OBS_DIM, ACTION_DIM, TINY, domain="pointmass_maze", preset="cpu")
    obs, action, next_obs = random_transitions()
    model.set_inference_buffer(InferenceBuffer(obs, action, next_obs, next_obs.astype(np.float64)))
    return model


@pytest.fixture
def replay():
    obs, action, next_obs = random_transitions()
    return OfflineReplay(obs, action, next_obs, np.ones(len(obs), np.float32))


def test_fb_losses_fall(replay):
    trainer = FBTrainer(make_model(), seed=0)
    history = [trainer.update(replay.sample(TINY.batch_size, trainer.generator)) for _ in range(300)]
    first = np.mean([h["fb_loss"] for h in history[:30]])
    last = np.mean([h["fb_loss"] for h in history[-30:]])
    assert last < first
    assert trainer.num_updates == 300


def test_fb_contracts():
    model = make_model().eval()
    obs = torch.rand(7, OBS_DIM)
    z = model.sample_z(7)
    assert torch.allclose(z.norm(dim=-1), torch.full((7,), math.sqrt(TINY.z_dim)))
    action = model.act(obs, z)
    assert action.shape == (7, ACTION_DIM) and action.abs().max() <= 1
    assert torch.equal(model.act(obs.numpy(), z.numpy()), action)  # numpy accepted
    noisy = model.act(obs, z, deterministic=False)
    assert not torch.equal(noisy, action) and noisy.abs().max() <= 1
    assert model.successor_features(obs, action, z).shape == (7, TINY.z_dim)
    assert model.features(obs).shape == (7, TINY.z_dim)

    # w_r is the regression-scale E[r B]; z_r its projection; Q uses w_r.
    next_obs = model.inference_buffer.next_observation
    reward = next_obs[:, 0] > 0
    w_r = model.reward_weights(next_obs, reward.astype(np.float32))
    z_r = model.infer_z(next_obs, reward.astype(np.float32))
    assert w_r.norm() < 0.9 * z_r.norm()
    assert torch.allclose(z_r, math.sqrt(TINY.z_dim) * w_r / w_r.norm(), atol=1e-5)
    q = model.q_value(obs, action, z_r, w_r)
    assert torch.allclose(q, (model.successor_features(obs, action, z_r) * w_r).sum(-1))


def test_whitened_features_regress_rewards_linear_in_b():
    trainer = FBTrainer(make_model(), seed=0)
    model = trainer.export_model()  # export computes Cov(B)^{-1} over the inference buffer
    next_obs = torch.as_tensor(model.inference_buffer.next_observation)
    true_w = torch.randn(TINY.z_dim)
    with torch.no_grad():
        reward = model.backward_net(next_obs) @ true_w  # a reward exactly linear in B
        w_r = model.reward_weights(next_obs, reward)
        predicted = model.features(next_obs) @ w_r
    assert torch.allclose(predicted, reward, atol=1e-2 * reward.abs().max())


def test_save_load_round_trip(tmp_path):
    model = make_model().eval()
    model.save(tmp_path / "ckpt")
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["config.json", "inference_buffer.safetensors", "model.safetensors"]
    loaded = FBModel.load(tmp_path / "ckpt")
    obs, z = torch.rand(5, OBS_DIM), model.sample_z(5)
    assert torch.equal(loaded.act(obs, z), model.act(obs, z))
    assert torch.equal(
        loaded.successor_features(obs, loaded.act(obs, z), z), model.successor_features(obs, model.act(obs, z), z)
    )
    for name in InferenceBuffer.field_names():
        np.testing.assert_array_equal(getattr(loaded.inference_buffer, name), getattr(model.inference_buffer, name))
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert config["kind"] == "fb" and config["obs_dim"] == OBS_DIM and config["z_dim"] == TINY.z_dim
    assert not any(p.requires_grad for p in loaded.parameters())


def test_resume_reproduces_uninterrupted_training(tmp_path, replay):
    trainer = FBTrainer(make_model(), seed=3)
    for _ in range(20):
        trainer.update(replay.sample(TINY.batch_size, trainer.generator))
    trainer.export_model().save(tmp_path / "ckpt", extra_files={TRAINER_FILE: trainer.state_tensors()})
    expected = [trainer.update(replay.sample(TINY.batch_size, trainer.generator)) for _ in range(5)]

    from safetensors.torch import load_file

    resumed = FBTrainer(FBModel(OBS_DIM, ACTION_DIM, TINY), seed=99)
    resumed.load_state_tensors(load_file(str(tmp_path / "ckpt" / TRAINER_FILE)))
    assert resumed.num_updates == 20
    got = [resumed.update(replay.sample(TINY.batch_size, resumed.generator)) for _ in range(5)]
    assert got == expected


def test_a_state_from_another_device_reseeds_the_generator(replay):
    """A run moved between CPU and GPU: the other kind of generator's state cannot be set, so the
    generator is re-seeded from it (the same seed each time), with a warning; the rest is restored.
    Simulated on the CPU: a CUDA generator's state is 16 bytes, recorded as "cuda"."""
    trainer = FBTrainer(make_model(), seed=3)
    for _ in range(3):
        trainer.update(replay.sample(TINY.batch_size, trainer.generator))
    tensors = trainer.state_tensors()
    assert bytes(tensors["generator_device"].tolist()) == b"cpu"
    tensors["generator_device"] = torch.tensor(list(b"cuda"), dtype=torch.uint8)
    tensors["generator_state"] = torch.arange(16, dtype=torch.uint8)
    draws = []
    for _ in range(2):
        resumed = FBTrainer(FBModel(OBS_DIM, ACTION_DIM, TINY), seed=99)
        with pytest.warns(UserWarning, match="random-number state is a cuda generator's and this run is on cpu"):
            resumed.load_state_tensors(dict(tensors))
        assert resumed.num_updates == 3
        draws.append(torch.rand(4, generator=resumed.generator))
    assert torch.equal(draws[0], draws[1])
    assert not torch.equal(draws[0], torch.rand(4, generator=torch.Generator().manual_seed(99)))
    # A checkpoint from before the device was recorded restores its generator exactly, as before.
    tensors = trainer.state_tensors()
    del tensors["generator_device"]
    resumed = FBTrainer(FBModel(OBS_DIM, ACTION_DIM, TINY), seed=99)
    resumed.load_state_tensors(tensors)
    assert torch.equal(torch.rand(4, generator=resumed.generator), torch.rand(4, generator=trainer.generator))


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "ckpt"
    make_model().save(path)
    return path


def edit_config(path, **changes):
    config = json.loads((path / "config.json").read_text())
    config.update(changes)
    (path / "config.json").write_text(json.dumps(config))


def test_wrong_kind_is_named(checkpoint):
    edit_config(checkpoint, kind="nope")
    with pytest.raises(CheckpointError, match=r"config.json: field 'kind' is 'nope'"):
        load_bfm(checkpoint)


def test_incompatible_format_version_is_named(checkpoint):
    edit_config(checkpoint, format_version=99)
    with pytest.raises(CheckpointError, match=r"config.json: field 'format_version' is 99"):
        load_bfm(checkpoint)


@pytest.mark.parametrize("field", ["kind", "obs_dim", "z_dim", "config"])
def test_missing_field_is_named(checkpoint, field):
    config = json.loads((checkpoint / "config.json").read_text())
    del config[field]
    (checkpoint / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=rf"config.json: field '{field}' missing"):
        load_bfm(checkpoint)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("obs_dim", "4", "field 'obs_dim' is '4', expected a positive int"),
        ("kind", ["fb"], "field 'kind' is \\['fb'\\], expected a str"),
        ("z_dim", 0, "field 'z_dim' is 0, expected a positive int"),
        ("config.hidden_dim", "256", "field 'config.hidden_dim' is '256', expected a int"),
    ],
)
def test_wrongly_typed_field_is_named(checkpoint, field, value, message):
    config = json.loads((checkpoint / "config.json").read_text())
    if field.startswith("config."):
        config["config"][field.split(".")[1]] = value
    else:
        config[field] = value
    (checkpoint / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=message):
        load_bfm(checkpoint)


def test_dim_mismatch_between_config_and_weights_is_named(checkpoint):
    edit_config(checkpoint, obs_dim=OBS_DIM + 1)
    with pytest.raises(CheckpointError, match=r"model.safetensors: tensor .* has shape"):
        load_bfm(checkpoint)


def test_dim_mismatch_with_env_is_named(checkpoint):
    model = load_bfm(checkpoint)
    observation_space = gym.spaces.Box(-1, 1, (24,))
    with pytest.raises(ValueError, match=r"obs_dim is 4 but the env's observations have shape \(24,\)"):
        model.check_spaces(observation_space, gym.spaces.Box(-1, 1, (ACTION_DIM,)), source=str(checkpoint))


@pytest.mark.parametrize("name", ["config.json", "model.safetensors"])
def test_missing_file_is_named(checkpoint, name):
    (checkpoint / name).unlink()
    with pytest.raises(CheckpointError, match=rf"{name}: file missing"):
        load_bfm(checkpoint)


@pytest.mark.parametrize("name", ["model.safetensors", "inference_buffer.safetensors"])
def test_truncated_file_is_named(checkpoint, name):
    data = (checkpoint / name).read_bytes()
    (checkpoint / name).write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=rf"{name}: unreadable or truncated"):
        load_bfm(checkpoint)


def test_corrupt_json_is_named(checkpoint):
    (checkpoint / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config.json: not valid JSON"):
        load_bfm(checkpoint)


def test_a_failed_save_keeps_the_old_checkpoint(checkpoint, monkeypatch):
    before = (checkpoint / "model.safetensors").read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(bfm_checkpoint, "save_torch_file", broken)
    with pytest.raises(OSError, match="disk full"):
        make_model(seed=1).save(checkpoint)
    assert (checkpoint / "model.safetensors").read_bytes() == before
    load_bfm(checkpoint)
    assert [p.name for p in checkpoint.parent.iterdir()] == ["ckpt"]  # no temp folder left behind


def test_saving_over_a_folder_keeps_the_users_files_and_refuses_to_drop_a_trainer_state(checkpoint):
    (checkpoint / "README.md").write_text("how this model was made")
    make_model(seed=1).save(checkpoint)
    assert (checkpoint / "README.md").read_text() == "how this model was made"
    assert load_bfm(checkpoint).config == make_model(seed=1).config
    # A training run's checkpoint: saving a bare model there would delete what resuming needs.
    (checkpoint / TRAINER_FILE).write_bytes(b"state of a training run")
    with pytest.raises(CheckpointError, match=f"holds {TRAINER_FILE}"):
        make_model(seed=2).save(checkpoint)
    assert (checkpoint / TRAINER_FILE).read_bytes() == b"state of a training run"


def test_a_lost_inference_buffer_is_named(checkpoint):
    assert load_bfm(checkpoint).inference_buffer is not None
    (checkpoint / "inference_buffer.safetensors").unlink()
    with pytest.raises(CheckpointError, match="inference_buffer.safetensors: file missing"):
        load_bfm(checkpoint)


def test_damage_inside_the_weights_fails_their_checksum(checkpoint):
    """Bytes changed inside the weight data leave the file readable: only the SHA-256 recorded
    at save time shows it."""
    data = bytearray((checkpoint / "model.safetensors").read_bytes())
    data[-8:] = bytes(8)
    (checkpoint / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="model.safetensors: its bytes differ from the SHA-256 recorded in config.json"):
        load_bfm(checkpoint)


def test_zero_shot_inference_names_a_model_of_another_domain(checkpoint):
    from sb3_latent.bfm import infer_task_z

    model = load_bfm(checkpoint)
    with pytest.raises(ValueError, match="trained on domain 'pointmass_maze', but the task env sb3_latent/walker-walk-v0"):
        infer_task_z(model, "sb3_latent/walker-walk-v0")


def test_a_failed_swap_puts_the_old_folder_back(checkpoint, monkeypatch):
    (checkpoint / "README.md").write_text("notes")
    real_rename = bfm_checkpoint.Path.rename

    def rename(self, target):
        if self.name.startswith(".ckpt.") and not self.name.endswith(".old"):
            raise OSError("rename failed")  # the new folder cannot take the old one's place
        return real_rename(self, target)

    monkeypatch.setattr(bfm_checkpoint.Path, "rename", rename)
    with pytest.raises(OSError, match="rename failed"):
        make_model(seed=1).save(checkpoint)
    monkeypatch.undo()
    assert (checkpoint / "README.md").read_text() == "notes"
    load_bfm(checkpoint)
    make_model(seed=1).save(checkpoint)  # and the next save keeps them
    assert (checkpoint / "README.md").read_text() == "notes"


def test_saving_onto_a_file_or_the_current_folder(tmp_path, monkeypatch):
    (tmp_path / "a_file").write_text("keep me")
    with pytest.raises(CheckpointError, match="a file is there"):
        make_model().save(tmp_path / "a_file")
    assert (tmp_path / "a_file").read_text() == "keep me"
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    make_model().save(".")
    assert load_bfm(tmp_path / "here").z_dim == TINY.z_dim


def test_not_a_folder_is_named(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint folder"):
        load_bfm(tmp_path / "missing")
    shutil.rmtree(tmp_path)


def test_bf16_mixed_precision_trains_fp32_weights(replay):
    trainer = FBTrainer(make_model(), seed=0, precision="bf16")
    history = [trainer.update(replay.sample(TINY.batch_size, trainer.generator)) for _ in range(200)]
    assert all(np.isfinite(h["fb_loss"]) for h in history)
    assert np.mean([h["fb_loss"] for h in history[-30:]]) < np.mean([h["fb_loss"] for h in history[:30]])
    assert all(p.dtype == torch.float32 for p in trainer.model.parameters())
    with pytest.raises(ValueError, match="precision 'fp16'"):
        FBTrainer(make_model(), precision="fp16")


def test_project_to_cap_moves_only_latents_outside_the_cap():
    d, min_cos = 6, 0.9
    center = torch.tensor([2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    inside = torch.tensor([1.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(project_to_cap(inside, center, min_cos), np.sqrt(d) * inside / inside.norm(), rtol=1e-6)
    outside = torch.tensor([0.1, 1.0, -1.0, 0.0, 0.0, 0.0])
    projected = project_to_cap(outside, center, min_cos)
    assert projected.norm().item() == pytest.approx(np.sqrt(d), rel=1e-6)
    assert torch.nn.functional.cosine_similarity(projected, center, dim=0).item() == pytest.approx(min_cos, abs=1e-6)
    # On the great circle through the centre and z: the part orthogonal to the centre keeps its direction.
    orthogonal = projected.clone()
    orthogonal[0] = 0.0
    np.testing.assert_allclose(
        orthogonal / orthogonal.norm(), outside * torch.tensor([0.0, 1, 1, 1, 1, 1]) / np.sqrt(2), atol=1e-6
    )


@pytest.mark.parametrize("pessimism", [0.0, 1.0])
def test_actor_pessimism_combines_the_twin_heads(pessimism):
    torch.manual_seed(0)
    model = FBModel(OBS_DIM, ACTION_DIM, dataclasses.replace(TINY, actor_pessimism=pessimism))
    trainer = FBTrainer(model)
    obs, z = torch.rand(9, OBS_DIM), model.sample_z(9)
    heads = (model.forward_net(obs, model.actor(obs, z), z) * z).sum(-1)
    expected = heads.mean(0) if pessimism == 0 else heads.min(0).values
    loss, q = trainer._actor_loss(obs, z)
    torch.testing.assert_close(q, expected.mean())
    torch.testing.assert_close(loss, -expected.mean())


def test_ensemble_layer_norm_applies_each_members_affine_parameters():
    """One layer_norm per member with its own weight and bias: the same as normalising and then
    scaling and shifting member by member, values and gradients."""
    from sb3_latent.bfm.nn import EnsembleLayerNorm

    torch.manual_seed(0)
    norm = EnsembleLayerNorm(2, 16)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    x = torch.randn(2, 8, 16, requires_grad=True)
    literal = torch.nn.functional.layer_norm(x, (16,)) * norm.weight + norm.bias
    out = norm(x)
    torch.testing.assert_close(out, literal)
    upstream = torch.randn_like(out)
    grads = torch.autograd.grad(out, (x, norm.weight, norm.bias), upstream)
    for grad, literal_grad in zip(grads, torch.autograd.grad(literal, (x, norm.weight, norm.bias), upstream), strict=True):
        torch.testing.assert_close(grad, literal_grad)


def test_q_value_takes_one_reward_vector_for_the_batch():
    model = make_model()
    obs = torch.as_tensor(random_transitions(4)[0])
    action = torch.zeros(4, ACTION_DIM)
    z = model.sample_z(1)[0]
    with pytest.raises(ValueError, match=r"reward_weights.*\(4, 8\)"):
        model.q_value(obs, action, z, torch.zeros(4, 8))


@pytest.mark.parametrize("kind", ["fb", "hilp", "psm"])
def test_wrong_shapes_are_named(kind):
    """Every interface method names the argument whose shape is wrong, instead of failing deep inside a matmul."""
    from sb3_latent.bfm.train import MODELS

    model_cls, _ = MODELS[kind]
    model = model_cls(OBS_DIM, ACTION_DIM, model_cls.config_class.preset("cpu", z_dim=8, hidden_dim=32))
    obs, action, z, w = torch.zeros(3, OBS_DIM), torch.zeros(3, ACTION_DIM), model.sample_z(1)[0], torch.zeros(8)
    cases = [
        (r"\bobs\b.*\(3, 5\)", lambda: model.act(torch.zeros(3, 5), z)),
        (r"\bobs\b.*\(4,\)", lambda: model.features(torch.zeros(4))),
        (r"\bz\b.*\(9,\)", lambda: model.act(obs, torch.zeros(9))),
        (r"\bz\b.*\(2, 8\)", lambda: model.successor_features(obs, action, torch.zeros(2, 8))),
        (r"\baction\b.*\(3, 3\)", lambda: model.q_value(obs, torch.zeros(3, 3), z, w)),
        (r"\breward\b.*\b7\b", lambda: model.reward_weights(obs, torch.zeros(7))),
        (r"\breward_weights\b.*\(3,\)", lambda: model.q_value(obs, action, z, torch.zeros(3))),
    ]
    for key, call in cases:  # the argument's name and its wrong shape
        with pytest.raises(ValueError, match=key):
            call()
    assert model.act(obs, z).shape == (3, ACTION_DIM) and model.act(obs, z.expand(3, -1)).shape == (3, ACTION_DIM)


@pytest.mark.parametrize("target_pessimism", [0.0, 1.0])
def test_fb_loss_assembly_matches_the_literal_formula(replay, target_pessimism):
    """The trainer's FB loss, rebuilt by hand from its networks on one batch: the z prior (sphere
    latents, goal rows replaced by B(g)), the target policy's smoothed action, the target
    networks' measure F'^T B' combined by target_pessimism, the data discount, and the n x n
    TD loss plus ortho_coef times the orthonormality loss, all written out literally."""
    config = dataclasses.replace(TINY, target_pessimism=target_pessimism, ortho_coef=3.0)
    trainer = FBTrainer(FBModel(OBS_DIM, ACTION_DIM, config), seed=0)
    for _ in range(5):  # targets and online networks apart
        trainer.update(replay.sample(config.batch_size, trainer.generator))
    batch = replay.sample(16, trainer.generator)
    discount = torch.linspace(0.0, 1.0, 16)  # some terminal transitions
    batch = batch._replace(discount=discount)
    noise = trainer.latent_draws(16)
    model, n = trainer.model, 16
    with torch.no_grad():
        backward = model.backward_net(batch.next_obs)
        z = torch.where(
            noise["use_goal"], project_to_sphere(backward[noise["goal_rows"]]), project_to_sphere(noise["z_prior"])
        )
        smoothing = (noise["target_noise"] * config.actor_noise).clamp(-config.actor_noise_clip, config.actor_noise_clip)
        next_action = (model.actor(batch.next_obs, z) + smoothing).clamp(-1, 1)
        heads = trainer.target_forward(batch.next_obs, next_action, z) @ trainer.target_backward(batch.next_obs).T
        target = heads.mean(0) - target_pessimism * (heads[0] - heads[1]).abs() / 2
        target = config.discount * discount.reshape(-1, 1) * target
        measure = model.forward_net(batch.obs, batch.action, z) @ backward.T  # [2, n, n]
        off = ~torch.eye(n, dtype=torch.bool)
        td = sum(0.5 * (m - target)[off].pow(2).mean() - (m.diagonal() - target.diagonal()).mean() for m in measure)
        gram = backward @ backward.T
        ortho = -gram.diagonal().mean() + 0.5 * gram[off].pow(2).mean()
        expected = td + config.ortho_coef * ortho
        loss, *_ = trainer._fb_losses(batch, **noise)
    torch.testing.assert_close(loss, expected, rtol=1e-4, atol=1e-4)


def test_weight_average_follows_the_model_after_to(replay):
    """The weight average's tensors are looked up by name: after .to(float64) (which replaces
    every tensor's storage) the average still moves towards the model."""
    trainer = FBTrainer(make_model(), seed=0)
    trainer.update(replay.sample(TINY.batch_size, trainer.generator))
    trainer.model.to(torch.float64)
    trainer.ema_model.to(torch.float64)
    with torch.no_grad():
        trainer.model.forward_net.head[0].weight.add_(1.0)
    before = trainer.ema_model.forward_net.head[0].weight.detach().clone()
    trainer.after_update()
    assert (trainer.ema_model.forward_net.head[0].weight - before).min() > 0
