"""rl-zoo3 integration: our algorithms in the zoo's tables, optuna samplers, default configs.

``python -m sb3_latent.train`` and ``python -m sb3_latent.enjoy`` are ``rl_zoo3 train`` and
``rl_zoo3 enjoy`` with these additions; ``train`` also gets ``zoo_hyperparams/<algo>.yml`` as
its default ``--conf-file`` (``enjoy`` reads the config saved with the run). Every other flag
is the zoo's. Every algorithm has an optuna sampler for ``-optimize``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any, NoReturn
from unittest import mock

import numpy as np
import optuna
import rl_zoo3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

from sb3_latent.baselines import TD3Z, ReLAa, TD3Init, TD3WarmStart, TD3WarmStartResidual
from sb3_latent.cli import command_name, exit_on_bad_input, split_debug_flag
from sb3_latent.lola import LoLA
from sb3_latent.rela import ReLA
from sb3_latent.zoo_safety import check_hyperparams, harden_zoo, load_yaml

#: Where the YAML files live: the repository's top-level ``zoo_hyperparams/``, linked into the
#: package as ``sb3_latent/zoo_hyperparams`` (a wheel holds a copy).
ZOO_HYPERPARAMS_DIR = Path(__file__).resolve().parent / "zoo_hyperparams"


def sample_lola_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """LoLA's sweep (paper Appendix "Hyperparameters": lookahead 50/100/250, reset
    probability 0/0.2/0.5, learning rate 0.05/0.1; plus the prototype's faster 0.15)."""
    return {
        "lookahead_horizon": trial.suggest_categorical("lookahead_horizon", [50, 100, 250]),
        "reset_prob": trial.suggest_categorical("reset_prob", [0.0, 0.2, 0.5]),
        "learning_rate": trial.suggest_categorical("learning_rate", [0.05, 0.1, 0.15]),
    }


def sample_off_policy_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """The sweep of ReLA and the action-space TD3 baselines (paper: UTD 1/4/8, actor update every
    1/4 steps). The paper also swept ReLA's warm start (0/5000 steps); it is not swept here: at
    the YAML files' budget of 5 episodes (``n_timesteps: 5000``) a 5000-step warm start leaves no
    update, so such a trial would only score the zero-shot policy. For a longer ``-n`` add
    ``-params warm_start_steps:5000`` to a second study. The warm-start baselines keep their own
    warm start: it is what tells them apart."""
    return {
        "gradient_steps": trial.suggest_categorical("gradient_steps", [1, 4, 8]),
        "policy_delay": trial.suggest_categorical("policy_delay", [1, 4]),
    }


def zoo_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """The entry of ``zoo_hyperparams/<algo>.yml`` for ``env_id`` (else its ``default``), read as
    the CLI reads it (:func:`~sb3_latent.zoo_safety.load_yaml`, strings rl-zoo3 would ``eval``
    parsed as Python literals, wrappers and callbacks checked).

    :param algo: one of :func:`algorithms`
    :param env_id: the env the entry is for
    :return: the hyperparameters, ``n_timesteps`` and ``noise_type`` included
    """
    path = ZOO_HYPERPARAMS_DIR / f"{algo}.yml"
    entries = load_yaml(path)
    if not isinstance(entries, dict) or (env_id not in entries and "default" not in entries):
        raise ValueError(f"{path}: no entry for {env_id!r} and no 'default'")
    return check_hyperparams(entries.get(env_id, entries.get("default")), f"{path}, {env_id}")


def action_noise(hyperparams: dict[str, Any], n_actions: int) -> dict[str, Any]:
    """``hyperparams`` with ``noise_type`` and ``noise_std`` turned into the ``action_noise`` of
    SB3, as rl-zoo3 does (``normal`` and ``ornstein-uhlenbeck``).

    :param hyperparams: a zoo entry (:func:`zoo_hyperparams`)
    :param n_actions: the size of the actions the noise is added to
    :return: the entry without ``noise_type`` and ``noise_std``, with ``action_noise`` where it had a noise
    """
    hyperparams = dict(hyperparams)
    noise_type, noise_std = hyperparams.pop("noise_type", None), hyperparams.pop("noise_std", 0.0)
    if noise_type is None:
        return hyperparams
    mean, std = np.zeros(n_actions), noise_std * np.ones(n_actions)
    if "normal" in noise_type:
        hyperparams["action_noise"] = NormalActionNoise(mean, std)
    elif "ornstein-uhlenbeck" in noise_type:
        hyperparams["action_noise"] = OrnsteinUhlenbeckActionNoise(mean, std)
    else:
        raise ValueError(f"noise_type {noise_type!r}: expected 'normal' or 'ornstein-uhlenbeck', as rl-zoo3")
    return hyperparams


def _identity(params: dict[str, Any]) -> dict[str, Any]:
    return dict(params)


def algorithms() -> dict[str, type[BaseAlgorithm]]:
    """Our zoo algorithm names (paper Table 1 / Table 5) and their classes."""
    return {
        "lola": LoLA,
        "rela": ReLA,
        "rela_a": ReLAa,
        "td3_init": TD3Init,
        "td3_warm_start": TD3WarmStart,
        "td3_warm_start_residual": TD3WarmStartResidual,
        # TD3-z: SB3's TD3 on a latent env; its YAML sets the 2x1024 networks.
        "td3_z": TD3Z,
    }


#: Algorithms whose actions are latents: they run on latent envs
#: (``sb3_latent/<domain>-<task>-latent-v0``). The others act on the task env
#: (``sb3_latent/<domain>-<task>-v0``) with env actions and take the BFM as ``bfm=``
#: (default: the domain's shipped model).
LATENT_ACTION_ALGOS = frozenset({"lola", "td3_z"})

SAMPLERS: dict[str, Callable[..., dict[str, Any]]] = {
    "lola": sample_lola_params,
    "rela": sample_off_policy_params,
    "rela_a": sample_off_policy_params,
    "td3_warm_start_residual": sample_off_policy_params,
    "td3_init": sample_off_policy_params,
    "td3_warm_start": sample_off_policy_params,
}


def register_zoo() -> None:
    """Add our algorithms to rl-zoo3's tables (our envs are registered by importing the package,
    which importing this module does first), and make rl-zoo3 run no code from the files it reads
    (:mod:`sb3_latent.zoo_safety`); idempotent."""
    import rl_zoo3.hyperparams_opt as zoo_opt
    from rl_zoo3.utils import ALGOS

    harden_zoo()
    ALGOS.update(algorithms())
    for name, sampler in SAMPLERS.items():
        zoo_opt.HYPERPARAMS_SAMPLER[name] = sampler
        zoo_opt.HYPERPARAMS_CONVERTER[name] = _identity
    # TD3-z is SB3's TD3 on a latent env: the zoo's own TD3 sweep.
    zoo_opt.HYPERPARAMS_SAMPLER["td3_z"] = zoo_opt.HYPERPARAMS_SAMPLER["td3"]
    zoo_opt.HYPERPARAMS_CONVERTER["td3_z"] = zoo_opt.HYPERPARAMS_CONVERTER["td3"]


def _flag_value(argv: list[str], flag: str) -> str | None:
    """The value of ``--flag VALUE`` or ``--flag=VALUE`` in ``argv`` (the last one given), or None."""
    value = None
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
    return value


def _check_env_kind(argv: list[str]) -> None:
    """Refuse an env id of the wrong kind for the algorithm. A latent-action algorithm (LoLA,
    TD3-z) given a task id: rl-zoo3 would fall back on the YAML's ``default`` entry and, for
    TD3-z, train plain TD3 on the env actions. An env-action algorithm given a latent id: the
    zoo wraps it in a VecEnv, which those algorithms refuse with a less direct message."""
    algo, env = _flag_value(argv, "--algo"), _flag_value(argv, "--env")
    if algo not in algorithms() or any(arg in ("-h", "--help") for arg in argv):
        return
    if env is None:  # rl-zoo3 would fall back on CartPole-v1
        kind = "-latent-v0" if algo in LATENT_ACTION_ALGOS else "-v0"
        raise SystemExit(f"--algo {algo} needs --env: an id 'sb3_latent/<domain>-<task>{kind}'")
    latent_id = env.endswith("-latent-v0")
    if algo in LATENT_ACTION_ALGOS and not latent_id:
        raise SystemExit(
            f"--algo {algo} searches the latent space: it runs on a latent env 'sb3_latent/<domain>-<task>-latent-v0', "
            f"got --env {env}"
        )
    if algo not in LATENT_ACTION_ALGOS and latent_id:
        raise SystemExit(
            f"--algo {algo} acts with env actions: it runs on the task env 'sb3_latent/<domain>-<task>-v0' "
            f"(its BFM: -params bfm:\"'<checkpoint or shipped name>'\", default the domain's shipped model), got --env {env}"
        )


def _raised_in_rl_zoo3(traceback: TracebackType) -> bool:
    """Whether the innermost frame of ``traceback`` is rl-zoo3's code."""
    while traceback.tb_next is not None:
        traceback = traceback.tb_next
    return Path(traceback.tb_frame.f_code.co_filename).resolve().is_relative_to(Path(rl_zoo3.__file__).resolve().parent)


def _one_line_error(parser: argparse.ArgumentParser, message: str) -> NoReturn:
    """rl-zoo3's parser on a bad argument: the message alone (argparse prints the 25-line usage first)."""
    raise SystemExit(f"{message} (see --help)")


def _with_default_config(argv: list[str]) -> list[str]:
    """Add ``--conf-file zoo_hyperparams/<algo>.yml`` unless the command names one."""
    if any(arg in ("-conf", "--conf-file") or arg.startswith("--conf-file=") for arg in argv):
        return argv
    algo = _flag_value(argv, "--algo")
    if algo not in algorithms():
        return argv
    config = ZOO_HYPERPARAMS_DIR / f"{algo}.yml"
    if not config.is_file():
        raise SystemExit(f"{config} not found: this installation of sb3-latent lacks zoo_hyperparams/; pass --conf-file <yml>")
    return [*argv, "--conf-file", str(config)]


def run_zoo_script(script: Callable[[], None], default_config: bool = True) -> None:
    """Run an rl-zoo3 entry point (``train``, with our default ``--conf-file``, or ``enjoy``)
    with our additions; bad input ends in one line and exit status 2 unless ``--debug`` is
    given (:mod:`sb3_latent.cli`)."""
    register_zoo()
    argv, debug = split_debug_flag(sys.argv[1:])

    def run() -> None:
        _check_env_kind(argv)
        sys.argv = [sys.argv[0], *(_with_default_config(argv) if default_config else argv)]
        with mock.patch.object(argparse.ArgumentParser, "error", _one_line_error):
            try:
                script()
            except AssertionError as error:  # rl-zoo3 checks its input with asserts (a missing folder or model)
                if error.__traceback__ is None or not _raised_in_rl_zoo3(error.__traceback__):
                    raise
                raise SystemExit(str(error) or "rl-zoo3 refused the arguments") from error

    exit_on_bad_input(run, command_name(), debug)
