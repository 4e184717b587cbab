"""Pickle-free zips: LoLA, ReLA and the TD3 baselines save no pickle and load none."""

from __future__ import annotations

import base64
import collections
import json
import sys
import zipfile

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.utils import LinearSchedule

from sb3_latent import LoLA, ReLA
from sb3_latent.serialization import PICKLED, decode, encode

ENV_ID = "sb3_latent/pointmass_maze-reach_top_left-v0"
LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
FAST = dict(batch_size=32, seed=0)
# Tiny LoLA updates: 2 start states x 2 latents x 10 steps = 40 env steps.
TINY = {"n_trajectories": 4, "n_latents_per_state": 2, "lookahead_horizon": 10}


def zip_data(path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


def with_data_entry(source, target, key: str, value) -> None:
    """Copy the SB3 zip ``source`` to ``target`` with ``data[key]`` set to ``value`` (a tampered file)."""
    with zipfile.ZipFile(source) as archive:
        parts = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(parts["data"])
    data[key] = value
    parts["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in parts.items():
            archive.writestr(name, content)


def has_pickle(value) -> bool:
    if isinstance(value, dict):
        return PICKLED in value or any(has_pickle(v) for v in value.values())
    return isinstance(value, list) and any(has_pickle(v) for v in value)


@pytest.fixture(scope="module")
def latent_env(tiny_fb_path):
    return gym.make(LATENT, bfm=tiny_fb_path)


def test_lola_and_rela_zips_hold_no_pickle_and_round_trip(latent_env, tmp_path, make_tiny_fb):
    lola = LoLA(
        "BFMPolicy",
        latent_env,
        seed=0,
        learning_rate=LinearSchedule(0.1, 0.01, 0.5),
        policy_kwargs={"optimizer_class": torch.optim.SGD},
        **TINY,
    )
    lola.learn(40)
    lola.save(tmp_path / "lola.zip")
    rela = ReLA("BFMPolicy", ENV_ID, bfm=make_tiny_fb(), action_noise=NormalActionNoise(np.zeros(2), 0.3 * np.ones(2)), **FAST)
    rela.learn(40)
    rela.save(tmp_path / "rela.zip")
    for name in ("lola", "rela"):
        assert not has_pickle(zip_data(tmp_path / f"{name}.zip")), name

    loaded = LoLA.load(tmp_path / "lola.zip", env=latent_env)
    assert loaded.policy.optimizer_class is torch.optim.SGD and loaded.observation_space == lola.observation_space
    assert loaded.lr_schedule(0.25) == pytest.approx(lola.lr_schedule(0.25))
    obs = latent_env.observation_space.sample()
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], lola.predict(obs, deterministic=True)[0])
    loaded_rela = ReLA.load(tmp_path / "rela.zip", bfm=rela.bfm)
    np.testing.assert_array_equal(loaded_rela.action_noise._sigma, rela.action_noise._sigma)
    assert loaded_rela.train_freq == rela.train_freq and loaded_rela.replay_buffer_class is rela.replay_buffer_class


def test_a_pickled_entry_is_refused_not_run(latent_env, tmp_path):
    """A zip whose data holds a cloudpickle (SB3's own save writes them) is refused, and its
    payload is never executed; custom_objects can stand in for the entry."""
    model = LoLA("BFMPolicy", latent_env, seed=0, **TINY)
    BaseAlgorithm.save(model, tmp_path / "sb3.zip")  # SB3's save: pickles the spaces, the policy class...
    with pytest.raises(ValueError, match="pickled"):
        LoLA.load(tmp_path / "sb3.zip", env=latent_env)

    model.save(tmp_path / "ours.zip")
    marker = tmp_path / "ran"
    payload = base64.b64encode(cloudpickle.dumps(_Payload(str(marker)))).decode()
    with_data_entry(
        tmp_path / "ours.zip", tmp_path / "tampered.zip", "n_trajectories", {":type:": "<class 'int'>", PICKLED: payload}
    )
    with pytest.raises(ValueError, match="n_trajectories"):
        LoLA.load(tmp_path / "tampered.zip", env=latent_env)
    assert not marker.exists()
    assert LoLA.load(tmp_path / "tampered.zip", env=latent_env, custom_objects={"n_trajectories": 4}).n_trajectories == 4
    assert not marker.exists()


class _Payload:
    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize(
    "entry",
    [
        {"__sb3_latent__": "enum", "path": "torch:os.system", "value": "echo ran"},  # a function reached through a module
        {"__sb3_latent__": "namedtuple", "path": "torch:os.system", "fields": ["echo ran"]},
        {"__sb3_latent__": "class", "path": "numpy.f2py.__main__:x"},  # an import that runs a script
        {"__sb3_latent__": "class", "path": "torch.nn:Module"},  # a class named by another path than its own
        {"__sb3_latent__": "object", "path": "torch.nn.modules.linear:Linear", "state": {}},  # not a rebuildable object
        {"__sb3_latent__": "enum", "path": "stable_baselines3.common.policies:BasePolicy", "value": 1},
    ],
)
def test_a_zip_cannot_name_a_function_or_an_arbitrary_object(latent_env, tmp_path, entry):
    model = LoLA("BFMPolicy", latent_env, seed=0, **TINY)
    model.save(tmp_path / "ours.zip")
    with_data_entry(tmp_path / "ours.zip", tmp_path / "evil.zip", "seed", entry)
    with pytest.raises(ValueError, match="the zip names"):
        LoLA.load(tmp_path / "evil.zip", env=latent_env)


def test_a_class_lookup_never_runs_a_module_hook(monkeypatch):
    """Names are looked up in the module's own namespace: a module-level __getattr__ (which may
    import or compute) is never called."""
    import types

    fake = types.ModuleType("sb3_latent.fake_module")

    def hook(name):
        raise AssertionError(f"the module hook ran for {name}")

    fake.__getattr__ = hook
    monkeypatch.setitem(sys.modules, "sb3_latent.fake_module", fake)
    with pytest.raises(ValueError, match="not a class this loader rebuilds"):
        decode({"__sb3_latent__": "class", "path": "sb3_latent.fake_module:Anything"})


def test_numpy_scalars_dotted_names_and_empty_arrays(latent_env, tmp_path):
    model = LoLA("BFMPolicy", latent_env, seed=0, **TINY)
    model.ep_success_buffer = collections.deque(
        [np.float32(1.0), np.bool_(False)], maxlen=100
    )  # as SB3 stores info["is_success"]
    model.save(tmp_path / "lola.v1.zip")
    loaded = LoLA.load(tmp_path / "lola.v1", env=latent_env)  # "name" means "name.zip", dots and all
    assert list(loaded.ep_success_buffer) == [1.0, False] and isinstance(loaded.ep_success_buffer[0], np.float32)
    empty = np.zeros((0, 4), np.float32)
    assert decode(json.loads(json.dumps(encode(empty, "x")))).shape == (0, 4)


def test_what_cannot_be_saved_without_pickle_is_named():
    with pytest.raises(ValueError, match="learning_rate is a Python function"):
        encode(lambda progress: 0.1 * progress, "learning_rate")
    with pytest.raises(ValueError, match="only classes of"):
        decode({"__sb3_latent__": "class", "path": "os:system"})

    class Local(torch.nn.Module):
        pass

    with pytest.raises(ValueError, match="activation_fn: .* cannot be saved without pickle"):
        encode(Local, "activation_fn")
    space = gym.spaces.Box(np.array([-1.0, -np.inf], np.float32), np.array([2.0, np.inf], np.float32))
    assert decode(json.loads(json.dumps(encode(space, "space")))) == space
