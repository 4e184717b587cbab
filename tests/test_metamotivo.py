"""Meta Motivo checkpoints: the loader against the reference outputs of Meta Motivo's own code
(tests/data/metamotivo/README.md), the BFM contract, the Hub and the inference buffers."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from sb3_latent.bfm import CheckpointError, bfm_fingerprint, load_bfm, load_pretrained
from sb3_latent.bfm.metamotivo import MetaMotivoConfig, MetaMotivoModel, load_inference_buffer, random_metamotivo, s1_archi
from sb3_latent.bfm.metamotivo import main as metamotivo_cli

DATA = Path(__file__).parent / "data" / "metamotivo"
VARIANTS = {
    "simple": ("model", "reference"),
    "residual": ("model_residual", "reference_residual"),
    "fb": ("model_fb", "reference_fb"),
}
ATOL = 1e-5


def _close(actual: torch.Tensor, expected: np.ndarray) -> None:
    np.testing.assert_allclose(actual.detach().cpu().numpy(), expected, atol=ATOL, rtol=0)


@pytest.fixture(params=sorted(VARIANTS))
def variant(request):
    folder, reference = VARIANTS[request.param]
    return request.param, load_bfm(DATA / folder), dict(np.load(DATA / f"{reference}.npz"))


def test_reference_outputs(variant):
    name, model, ref = variant
    assert isinstance(model, MetaMotivoModel) and model.z_dim == 8 and model.config.is_cpr == (name != "fb")
    obs, z, action = ref["obs"], ref["z"], ref["action"]
    _close(model.project_z(ref["z_raw"]), ref["z_projected"])
    _close(model.normalize_obs(obs), ref["normalized_obs"])
    _close(model.act(obs, z, deterministic=True), ref["act_mean"])
    torch.manual_seed(1234)
    _close(model.act(obs, z, deterministic=False), ref["act_sample_seed1234"])
    heads = model.forward_heads(obs, action, z)
    _close(heads, ref["forward"])
    _close(model.successor_features(obs, action, z), ref["forward"].mean(0))
    _close((heads * torch.as_tensor(z)).sum(-1), ref["q_fb_members"])
    _close(model.backward(ref["next_obs_inf"]), ref["backward_inf"])
    _close(model.infer_z(ref["next_obs_inf"], ref["reward_inf"]), ref["z_reward"][0])
    _close(model.infer_z(ref["next_obs_inf"], ref["reward_inf"], temperature=0.1), ref["z_reward_wr"][0])
    _close(model.goal_z(ref["next_obs_inf"][:1]), ref["z_goal"])
    _close(model.tracking_z(ref["next_obs_inf"][:20]), ref["z_tracking"])
    if name == "fb":
        with pytest.raises(AttributeError, match="critic"):
            model.critic(obs, action, z)
    else:
        _close(model.critic(obs, action, z), ref["critic"])
        _close(model.discriminator(obs, z), ref["discriminator"])
        _close(model.discriminator_logits(obs, z), ref["discriminator_logits"])
        _close(model.discriminator_reward(obs, z), ref["discriminator_reward"])


def test_contract(variant):
    _, model, ref = variant
    obs, action, next_obs, reward = ref["obs"], ref["action"], ref["next_obs_inf"], ref["reward_inf"]
    w_r = model.reward_weights(next_obs, reward)
    backward = torch.as_tensor(ref["backward_inf"])
    _close(w_r, (torch.as_tensor(reward) * backward).mean(0).numpy())  # regression scale: mean of r B(s')
    z = model.sample_z(3, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(z.norm(dim=-1), torch.full((3,), 8**0.5))
    q = model.q_value(obs[:3], action[:3], z, w_r)
    assert torch.allclose(q, model.successor_features(obs[:3], action[:3], z) @ w_r, atol=1e-6)
    assert model.features(obs).shape == (5, 8)
    with pytest.raises(ValueError, match="obs"):
        model.act(obs[:, :5], ref["z"])
    with pytest.raises(NotImplementedError):
        model.successor_network  # noqa: B018  (the replay-cache parts are not offered)


def test_save_load_roundtrip_and_upstream_layout(variant, tmp_path):
    _, model, ref = variant
    model.save(tmp_path / "copy")
    config = json.loads((tmp_path / "copy" / "config.json").read_text())
    assert "archi" in config and "kind" not in config  # still Meta Motivo's layout
    loaded = load_bfm(tmp_path / "copy")
    assert bfm_fingerprint(loaded) == bfm_fingerprint(model)
    _close(loaded.act(ref["obs"], ref["z"]), ref["act_mean"])
    assert MetaMotivoModel.load(tmp_path / "copy").z_dim == 8


def test_optimizer_pickle_is_never_read(tmp_path):
    folder = tmp_path / "model"
    shutil.copytree(DATA / "model", folder)
    (folder / "optimizers.pth").write_bytes(b"not a pickle: reading this file would fail")
    assert isinstance(load_bfm(folder), MetaMotivoModel)


def test_bad_folders_name_the_problem(tmp_path):
    folder = tmp_path / "model"
    shutil.copytree(DATA / "model", folder)
    config = json.loads((folder / "config.json").read_text())
    config["archi"]["z_dim"] = 9
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="shape"):
        load_bfm(folder)
    del config["archi"]["f"]
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="archi.f"):
        load_bfm(folder)
    shutil.copy(DATA / "model_fb" / "config.json", folder / "config.json")
    with pytest.raises(CheckpointError, match="unexpected"):
        load_bfm(folder)


def test_load_pretrained_from_the_hub(monkeypatch):
    import huggingface_hub

    requested = []

    def fake_download(repo_id, filename, cache_dir=None, local_files_only=False):
        requested.append(filename)
        return str(DATA / "model" / filename)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", fake_download)
    model = load_pretrained("facebook/metamotivo-S-1")
    assert isinstance(model, MetaMotivoModel) and model.config.is_cpr
    assert sorted(set(requested)) == ["config.json", "model.safetensors"]  # never the pickles


def test_load_pretrained_offline_fails_at_once_with_how_to(monkeypatch):
    import huggingface_hub

    def not_cached(*args, **kwargs):
        raise huggingface_hub.errors.LocalEntryNotFoundError("not cached")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", not_cached)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(CheckpointError, match="by hand"):
        load_pretrained("facebook/metamotivo-S-1")


def test_inference_buffer_formats(tmp_path):
    h5py = pytest.importorskip("h5py")
    rng = np.random.default_rng(0)
    arrays = {
        "observation": rng.normal(size=(10, 12)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(10, 3)).astype(np.float32),
        "next_observation": rng.normal(size=(10, 12)).astype(np.float32),
        "next_qpos": rng.normal(size=(10, 4)),
        "next_qvel": rng.normal(size=(10, 3)),
    }
    with h5py.File(tmp_path / "flat.hdf5", "w") as f:
        for key, value in arrays.items():
            f[key] = value
    with h5py.File(tmp_path / "grouped.hdf5", "w") as f:
        for key, value in arrays.items():
            (f.require_group("next") if key.startswith("next_") else f)[key.removeprefix("next_")] = value
    for name in ("flat.hdf5", "grouped.hdf5"):
        buffer = load_inference_buffer(tmp_path / name)
        np.testing.assert_array_equal(buffer.next_physics, np.concatenate([arrays["next_qpos"], arrays["next_qvel"]], axis=1))
        np.testing.assert_array_equal(buffer.next_observation, arrays["next_observation"])
    assert len(load_inference_buffer(tmp_path / "flat.hdf5", size=4)) == 4
    model = load_bfm(DATA / "model")
    model.set_inference_buffer(load_inference_buffer(tmp_path / "flat.hdf5"))
    model.save(tmp_path / "with_buffer")
    assert (tmp_path / "with_buffer" / "inference_buffer.safetensors").is_file()
    again = load_inference_buffer(tmp_path / "with_buffer" / "inference_buffer.safetensors")
    np.testing.assert_array_equal(again.action, arrays["action"])
    assert load_bfm(tmp_path / "with_buffer").inference_buffer is not None
    metamotivo_cli(
        [str(DATA / "model"), "--buffer", str(tmp_path / "grouped.hdf5"), "--buffer-size", "6", "--out", str(tmp_path / "cli")]
    )
    assert len(load_bfm(tmp_path / "cli").inference_buffer) == 6
    del arrays["next_qvel"]
    with h5py.File(tmp_path / "broken.hdf5", "w") as f:
        for key, value in arrays.items():
            f[key] = value
    with pytest.raises(CheckpointError, match="next_qvel"):
        load_inference_buffer(tmp_path / "broken.hdf5")


def test_s1_shapes_match_the_release():
    # keys_S.txt of the release: 24,522,517 numbers in all (weights and normaliser statistics).
    with torch.device("meta"):
        model = MetaMotivoModel(358, 69, MetaMotivoConfig(358, 69, s1_archi()))
    assert sum(t.numel() for t in model.state_dict().values()) == 24_522_517
    small = random_metamotivo(358, 69, s1_archi(z_dim=16, hidden_dim=64, backward_hidden_dim=32, discriminator_hidden_dim=32))
    assert small.state_dict()["_forward_map.embed_sa.0.weight"].shape == (2, 358 + 69, 64)
    assert small.act(np.zeros((2, 358)), small.sample_z(2)).shape == (2, 69)
