"""``python -m sb3_latent.enjoy --algo lola --env ... -f logs/``: rl-zoo3's replay CLI with our
algorithms and envs (see :mod:`sb3_latent.zoo`).

rl-zoo3's ``enjoy`` loads the model without an env and then steps its own test env. A latent
test env (LoLA, TD3-z) holds its own frozen BFM, which may not be the one the model was adapted
on; so our algorithms are loaded *with* the test env, and LoLA's ``load`` then checks that BFM
against the fingerprint saved with the model and refuses another one. (ReLA and the TD3
baselines act on the task env and reload their BFM from the checkpoint recorded in the zip,
with the same check, env or not.)
"""

from __future__ import annotations

from typing import Any

import rl_zoo3.enjoy as zoo_enjoy

from sb3_latent.zoo import algorithms, run_zoo_script


def enjoy() -> None:
    """rl-zoo3's ``enjoy``, with its test env given to our algorithms' ``load``."""
    create_test_env, test_env = zoo_enjoy.create_test_env, {}

    def create_and_keep(*args: Any, **kwargs: Any):
        test_env["env"] = create_test_env(*args, **kwargs)
        return test_env["env"]

    zoo_enjoy.create_test_env = create_and_keep
    for name, cls in algorithms().items():
        zoo_enjoy.ALGOS[name] = _loading_with_env(cls, test_env)
    try:
        zoo_enjoy.enjoy()
    finally:
        zoo_enjoy.create_test_env = create_test_env
        zoo_enjoy.ALGOS.update(algorithms())


def _loading_with_env(cls: type, test_env: dict[str, Any]) -> type:
    """A subclass of ``cls`` whose ``load`` gets the test env unless given one."""

    def load(path: Any, env: Any = None, **kwargs: Any):
        return cls.load(path, env=env if env is not None else test_env.get("env"), **kwargs)

    return type(cls.__name__, (cls,), {"load": staticmethod(load)})


if __name__ == "__main__":
    run_zoo_script(enjoy, default_config=False)
