"""The rl-zoo3 CLI with our algorithms: YAML files, training, replay and optuna."""

import inspect
import subprocess
import sys

import pytest
import yaml

from sb3_latent.lola import LoLA
from sb3_latent.zoo import LATENT_ACTION_ALGOS, ZOO_HYPERPARAMS_DIR, algorithms

LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
TASK = LATENT.replace("-latent-v0", "-v0")
ZOO_ONLY_KEYS = {"n_timesteps", "policy", "noise_type", "noise_std", "policy_kwargs"}


def zoo(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=600)


def constructor_arguments(cls: type) -> set[str]:
    """Named arguments of ``cls(...)``, following ``**kwargs`` up the class hierarchy."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        parameters = inspect.signature(vars(klass)["__init__"]).parameters
        names |= {n for n, p in parameters.items() if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
        if not any(p.kind == p.VAR_KEYWORD for p in parameters.values()):
            break
    return names


@pytest.mark.parametrize("algo", sorted(algorithms()))
def test_every_algorithm_has_a_yaml_whose_keys_it_accepts(algo):
    entries = yaml.safe_load((ZOO_HYPERPARAMS_DIR / f"{algo}.yml").read_text())
    assert "default" in entries
    key = LATENT if algo in LATENT_ACTION_ALGOS else TASK
    assert key in entries, f"{algo}.yml has no entry for {key}"
    accepted = constructor_arguments(algorithms()[algo])
    unknown = set(entries[key]) - ZOO_ONLY_KEYS - accepted
    assert not unknown, f"{algo}.yml: {unknown} are not arguments of {algorithms()[algo].__name__}"


def test_every_algorithm_has_an_optuna_sampler():
    """``-optimize`` works for every algorithm: its sampler's output (passed to the constructor)
    and its converter's output for a stored trial's params (``--trial-id``) are arguments it takes."""
    import rl_zoo3.hyperparams_opt as zoo_opt

    from sb3_latent.zoo import register_zoo

    register_zoo()
    for algo, cls in algorithms().items():
        trial = _FirstChoiceTrial()
        sampled = zoo_opt.HYPERPARAMS_SAMPLER[algo](trial, 2, 1, {"using_her_replay_buffer": False})
        for params in (sampled, zoo_opt.HYPERPARAMS_CONVERTER[algo](trial.params)):
            unknown = set(params) - ZOO_ONLY_KEYS - constructor_arguments(cls)
            assert not unknown, f"{algo}'s sampler gives {unknown}, which {cls.__name__} does not take"


def _warm_start_default(cls: type) -> int:
    """What ``cls`` collects before its first update when a YAML entry leaves it out."""
    if hasattr(cls, "default_warm_start_steps"):
        return cls.default_warm_start_steps
    for klass in cls.__mro__:
        if "__init__" in vars(klass):
            parameter = inspect.signature(vars(klass)["__init__"]).parameters.get("warm_start_steps")
            if parameter is not None and parameter.default is not inspect.Parameter.empty:
                return parameter.default
    return 0


def test_no_trial_and_no_yaml_entry_leaves_the_budget_without_updates():
    """A warm start as long as the budget means no gradient step: such a run (or optuna trial)
    would score the zero-shot policy whatever else it was given."""
    import rl_zoo3.hyperparams_opt as zoo_opt

    from sb3_latent.zoo import register_zoo

    register_zoo()
    for algo, cls in algorithms().items():
        trial = _FirstChoiceTrial()
        zoo_opt.HYPERPARAMS_SAMPLER[algo](trial, 2, 1, {"using_her_replay_buffer": False})
        entries = yaml.safe_load((ZOO_HYPERPARAMS_DIR / f"{algo}.yml").read_text())
        for env_id, entry in entries.items():
            warm_start = entry.get("warm_start_steps", entry.get("learning_starts", _warm_start_default(cls)))
            budget = entry["n_timesteps"]
            assert warm_start < budget, f"{algo}.yml, {env_id}: warm start {warm_start} >= budget {budget}"
            for key in ("warm_start_steps", "learning_starts"):
                if key in trial.choices:
                    assert max(trial.choices[key]) < entry["n_timesteps"], f"{algo}'s sampler: {key} {trial.choices[key]}"


class _FirstChoiceTrial:
    """Stands in for an optuna trial: the first choice of each categorical, the low end of each
    range; ``params`` records them, as a stored trial does."""

    def __init__(self) -> None:
        self.params: dict = {}
        #: The values each parameter could take (both ends of a range).
        self.choices: dict = {}

    def _suggest(self, name, value, choices):
        self.params[name], self.choices[name] = value, list(choices)
        return value

    def suggest_categorical(self, name, choices):
        return self._suggest(name, choices[0], choices)

    def suggest_float(self, name, low, high, log=False):
        return self._suggest(name, low, (low, high))

    def suggest_int(self, name, low, high, log=False):
        return self._suggest(name, low, (low, high))

    def set_user_attr(self, key, value):
        pass


@pytest.mark.slow
def test_train_and_enjoy_lola_through_the_zoo(tiny_fb_path, tmp_path, make_tiny_fb):
    bfm = f"bfm:'{tiny_fb_path}'"
    tiny = ["n_trajectories:4", "n_latents_per_state:2", "lookahead_horizon:10"]
    result = zoo(
        "sb3_latent.train",
        "--algo",
        "lola",
        "--env",
        LATENT,
        "-n",
        "80",
        "--eval-freq",
        "-1",
        "-f",
        "logs",
        "--env-kwargs",
        bfm,
        "-params",
        *tiny,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    run_dir = tmp_path / "logs" / "lola" / f"{LATENT.replace('/', '-')}_1"
    model = LoLA.load(run_dir / f"{LATENT.replace('/', '-')}.zip")
    assert model.lookahead_horizon == 10
    assert model.lr_schedule(1.0) == yaml.safe_load((ZOO_HYPERPARAMS_DIR / "lola.yml").read_text())["default"]["learning_rate"]
    result = zoo(
        "sb3_latent.enjoy",
        "--algo",
        "lola",
        "--env",
        LATENT,
        "-f",
        "logs",
        "-n",
        "50",
        "--no-render",
        "--env-kwargs",
        bfm,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    # Replayed on another BFM, the latent means nothing: enjoy's load gets the test env and refuses it.
    other = tmp_path / "other_bfm"
    make_tiny_fb(seed=1).save(other)
    result = zoo(
        "sb3_latent.enjoy",
        "--algo",
        "lola",
        "--env",
        LATENT,
        "-f",
        "logs",
        "-n",
        "50",
        "--no-render",
        "--env-kwargs",
        f"bfm:'{other}'",
        cwd=tmp_path,
    )
    assert result.returncode != 0 and "is not the one this model was adapted on" in result.stderr, result.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.parametrize(
    "algo, env, message",
    [
        *((algo, TASK, "searches the latent space") for algo in sorted(LATENT_ACTION_ALGOS)),
        ("rela", LATENT, "acts with env actions"),
    ],
)
def test_the_zoo_refuses_an_env_id_of_the_wrong_kind(algo, env, message, tmp_path):
    """Without the check rl-zoo3 falls back on the YAML's ``default`` entry: TD3-z would train
    plain TD3 on the env actions."""
    result = zoo("sb3_latent.train", "--algo", algo, "--env", env, "-n", "10", "-f", "logs", cwd=tmp_path)
    assert result.returncode != 0 and f"--algo {algo} {message}" in result.stderr, result.stderr[-3000:]


@pytest.mark.slow
def test_train_rela_through_the_zoo(tiny_fb_path, tmp_path):
    result = zoo(
        "sb3_latent.train",
        "--algo",
        "rela",
        "--env",
        TASK,
        "-n",
        "60",
        "--eval-freq",
        "-1",
        "-f",
        "logs",
        "-params",
        f"bfm:'{tiny_fb_path}'",
        "batch_size:16",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "logs" / "rela" / f"{TASK.replace('/', '-')}_1" / f"{TASK.replace('/', '-')}.zip").is_file()


@pytest.mark.slow
def test_optuna_sweep_with_shared_storage(tiny_fb_path, tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    result = zoo(
        "sb3_latent.train",
        "--algo",
        "lola",
        "--env",
        LATENT,
        "-n",
        "80",
        "-optimize",
        "--n-trials",
        "2",
        "--n-evaluations",
        "1",
        "--eval-episodes",
        "1",
        "--storage",
        storage,
        "--study-name",
        "lola_test",
        "--env-kwargs",
        f"bfm:'{tiny_fb_path}'",
        "-params",
        "n_trajectories:4",
        "n_latents_per_state:2",
        "-f",
        "logs",
        "--no-optim-plots",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    import optuna

    study = optuna.load_study(study_name="lola_test", storage=storage)
    assert len(study.trials) == 2
    assert set(study.trials[0].params) == {"lookahead_horizon", "reset_prob", "learning_rate"}
