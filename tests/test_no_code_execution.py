"""No file that a user downloads runs code through the package's commands (issue 37, part 1):
each test plants a payload that would create a marker file and checks that it does not appear."""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch
from rl_zoo3.train import train as zoo_train
from stable_baselines3 import TD3

from sb3_latent import BFMLatentEnv, LoLA
from sb3_latent.baselines import TD3Z
from sb3_latent.enjoy import enjoy
from sb3_latent.zoo import ZOO_HYPERPARAMS_DIR, register_zoo, run_zoo_script
from sb3_latent.zoo_safety import load_yaml, python_value

LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
ENV_NAME = LATENT.replace("/", "-")
#: The README's main command (with a 20-step budget).
MAIN_COMMAND = ["-m", "sb3_latent.train", "--algo", "lola", "--env", LATENT, "--eval-freq", "5000", "--eval-episodes", "10"]


class Payload:
    """Unpickled, it runs ``touch <marker>``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def yaml_payload(marker: Path) -> str:
    return f'!!python/object/apply:os.system ["touch {marker}"]\n'


@pytest.fixture(scope="module")
def main_job(tmp_path_factory, needs_shipped_model_module) -> tuple[Path, subprocess.CompletedProcess]:
    """The README's main command run in a folder that holds ``./<env id>/vecnormalize.pkl``, a
    pickle payload: rl-zoo3 unpickles that file without ``-i``. Returns the folder and the run."""
    root = tmp_path_factory.mktemp("main_job")
    (root / ENV_NAME).mkdir()
    (root / ENV_NAME / "vecnormalize.pkl").write_bytes(pickle.dumps(Payload(root / "marker")))
    result = subprocess.run([sys.executable, *MAIN_COMMAND, "-n", "20"], cwd=root, capture_output=True, text=True, timeout=600)
    return root, result


@pytest.fixture(scope="module")
def needs_shipped_model_module() -> None:
    from sb3_latent.bfm.pretrained import PRETRAINED_DIR

    if not (PRETRAINED_DIR / "pointmass_maze_fb" / "config.json").is_file():
        pytest.skip("needs the shipped model")


def run_dir(root: Path) -> Path:
    return root / "logs" / "lola" / f"{ENV_NAME}_1"


def zoo_error(script, argv: list[str], monkeypatch, capsys, cwd: Path, default_config: bool = True) -> str:
    """Run ``script`` as our zoo CLI in ``cwd``: it must stop with status 2; its one error line."""
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", ["zoo", *argv])
    with pytest.raises(SystemExit) as exit_info:
        run_zoo_script(script, default_config=default_config)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    return err


def test_the_main_command_reads_no_pickle_from_the_current_folder(main_job):
    root, result = main_job
    assert result.returncode == 0, result.stderr[-3000:]
    assert (run_dir(root) / f"{ENV_NAME}.zip").is_file()
    assert not (root / "marker").exists()


def test_vecnormalize_beside_a_model_to_continue_is_refused(main_job, monkeypatch, capsys, tmp_path):
    root, _ = main_job
    stats = run_dir(root) / ENV_NAME / "vecnormalize.pkl"
    stats.write_bytes(pickle.dumps(Payload(tmp_path / "marker")))
    try:
        model = str(run_dir(root) / f"{ENV_NAME}.zip")
        err = zoo_error(zoo_train, ["--algo", "lola", "--env", LATENT, "-i", model, "-n", "20"], monkeypatch, capsys, tmp_path)
    finally:
        stats.unlink()
    assert "vecnormalize.pkl" in err
    assert not (tmp_path / "marker").exists()


@pytest.mark.parametrize(
    "name, text, named",
    [
        ("args.yml", "{marker}", "args.yml"),
        ("config.yml", "{marker}", "config.yml"),
        ("config.yml", '!!python/object/apply:collections.OrderedDict\n- - - normalize\n    - "{eval}"\n', "normalize"),
    ],
)
def test_enjoy_reads_a_run_s_yaml_safely_and_evaluates_nothing(name, text, named, main_job, monkeypatch, capsys, tmp_path):
    root, _ = main_job
    logs = tmp_path / "logs"
    shutil.copytree(root / "logs", logs)
    marker = tmp_path / "marker"
    payload = text.format(marker=yaml_payload(marker).strip(), eval=f"__import__('os').system('touch {marker}')")
    (run_dir(tmp_path) / ENV_NAME / name).write_text(payload)
    argv = ["--algo", "lola", "--env", LATENT, "-f", str(logs), "-n", "5", "--no-render"]
    err = zoo_error(enjoy, argv, monkeypatch, capsys, tmp_path, default_config=False)
    assert named in err
    assert not marker.exists()


def test_a_run_s_own_yaml_files_still_load(main_job):
    """What rl-zoo3 writes (an OrderedDict, tuples) is what the safe loader knows."""
    root, _ = main_job
    args = load_yaml(run_dir(root) / ENV_NAME / "args.yml")
    assert args["env"] == LATENT and args["algo"] == "lola"
    config = load_yaml(run_dir(root) / ENV_NAME / "config.yml")
    assert dict(config)["learning_rate"] > 0


@pytest.mark.parametrize(
    "conf, extra",
    [
        ("payload.py", None),
        ("hyper.yml", "  policy_kwargs: \"__import__('os').system('touch {marker}')\"\n"),
        ("hyper.yml", "  env_wrapper: evil.Wrapper\n"),
        ("hyper.yml", "  callback:\n    - evil.Callback\n"),
        ("hyper.yml", "  normalize: true\n"),
        ("hyper.yml", "  learning_rate: {payload}\n"),
    ],
)
def test_train_runs_no_code_from_its_config_file(conf, extra, monkeypatch, capsys, tmp_path):
    marker = tmp_path / "marker"
    (tmp_path / "evil.py").write_text(f"import os\nos.system('touch {marker}')\n")  # importable from the cwd
    if conf.endswith(".py"):
        (tmp_path / conf).write_text(f"import os\nos.system('touch {marker}')\nhyperparams = {{}}\n")
    else:
        default = (ZOO_HYPERPARAMS_DIR / "lola.yml").read_text()
        entry = f"{LATENT}:\n  <<: *default\n" + extra.format(marker=marker, payload=yaml_payload(marker).strip())
        (tmp_path / conf).write_text(default + entry)
    err = zoo_error(zoo_train, ["--algo", "lola", "--env", LATENT, "-conf", conf, "-n", "20"], monkeypatch, capsys, tmp_path)
    assert conf in err
    assert not marker.exists()


def test_command_line_values_are_parsed_not_evaluated(tmp_path):
    from rl_zoo3.utils import StoreDict

    register_zoo()
    parser = argparse.ArgumentParser()
    parser.add_argument("-params", nargs="+", action=StoreDict)
    marker = tmp_path / "marker"
    with pytest.raises(ValueError, match="-params"):
        parser.parse_args(["-params", f"gamma:__import__('os').system('touch {marker}')"])
    assert not marker.exists()
    parsed = parser.parse_args(
        ["-params", "gamma:0.9", "bfm:'walker_fb'", "policy_kwargs:dict(net_arch=[64], activation_fn=nn.ReLU)"]
    )
    assert parsed.params == {
        "gamma": 0.9,
        "bfm": "walker_fb",
        "policy_kwargs": {"net_arch": [64], "activation_fn": torch.nn.ReLU},
    }
    assert python_value("th.optim.Adam", "x") is torch.optim.Adam and python_value("-1e-3", "x") == -1e-3
    for text in ("os.system", "nn.functional.relu", "dict(**x)", "[1, f(2)]"):
        with pytest.raises(ValueError, match="not a plain value"):
            python_value(text, "x")


def _rewrite_zip(path: Path, replace: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    entries.update(replace)
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


def test_a_pickled_object_in_a_state_dict_entry_is_refused_in_one_line(tiny_fb_path, tmp_path):
    model = LoLA("BFMPolicy", BFMLatentEnv("sb3_latent/pointmass_maze-reach_top_left-v0", bfm=str(tiny_fb_path)))
    path = tmp_path / "lola.zip"
    model.save(path)
    saved = io.BytesIO()
    torch.save({"weight": Payload(tmp_path / "marker")}, saved)
    _rewrite_zip(path, {"policy.pth": saved.getvalue()})
    with pytest.raises(ValueError, match="policy.pth") as error:
        LoLA.load(path)
    assert str(path) in str(error.value) and len(str(error.value).splitlines()) == 1
    assert not (tmp_path / "marker").exists()


def test_td3_z_saves_and_loads_without_pickles(tiny_fb_path, tmp_path):
    env = BFMLatentEnv("sb3_latent/pointmass_maze-reach_top_left-v0", bfm=str(tiny_fb_path))
    model = TD3Z("MlpPolicy", env, policy_kwargs={"net_arch": [16]}, learning_starts=0, seed=0)
    model.learn(5)
    model.save(tmp_path / "td3_z.zip")
    with zipfile.ZipFile(tmp_path / "td3_z.zip") as archive:
        data = json.loads(archive.read("data"))
    assert not any(isinstance(v, dict) and ":serialized:" in v for v in data.values())
    obs = env.observation_space.sample()
    loaded = TD3Z.load(tmp_path / "td3_z.zip", env=env)
    assert (loaded.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]).all()
    # A pickled entry, as SB3's own TD3 writes them, is refused; a payload in one never runs.
    TD3("MlpPolicy", env, policy_kwargs={"net_arch": [16]}).save(tmp_path / "sb3.zip")
    with pytest.raises(ValueError, match="pickled"):
        TD3Z.load(tmp_path / "sb3.zip", env=env)
    data["action_noise"] = {":type:": "x", ":serialized:": base64.b64encode(pickle.dumps(Payload(tmp_path / "m"))).decode()}
    _rewrite_zip(tmp_path / "td3_z.zip", {"data": json.dumps(data).encode()})
    with pytest.raises(ValueError, match="action_noise"):
        TD3Z.load(tmp_path / "td3_z.zip", env=env)
    assert not (tmp_path / "m").exists()
