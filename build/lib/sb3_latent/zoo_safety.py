"""rl-zoo3 without code execution from files: what :func:`sb3_latent.zoo.register_zoo` changes.

rl-zoo3 reads a run's ``config.yml`` and ``args.yml`` with ``yaml.UnsafeLoader`` (a YAML tag
can call any Python function), ``eval``\\ s string values of ``policy_kwargs``, ``normalize``,
``monitor_kwargs`` and of every ``-params`` / ``--env-kwargs`` item, ``exec``\\ s a ``.py``
``--conf-file``, and unpickles ``vecnormalize.pkl`` (even from ``./<env id>/`` in the current
directory when no ``-i`` is given). Through this package's commands instead:

- YAML is read with a safe loader that knows only the two tags rl-zoo3 itself writes
  (``OrderedDict`` and ``tuple``); any other tag is refused with the file and line;
- a Python-looking value is parsed, not evaluated (:func:`python_value`): literals, ``dict(...)``
  and the torch classes that policy kwargs name (``nn.ReLU``, ``th.optim.Adam``);
- a ``--conf-file`` must be YAML, and hyperparameters may name wrappers and callbacks only from
  :data:`TRUSTED_MODULES`;
- VecNormalize (its statistics are a pickle) is refused: ``normalize`` in a config, and a
  ``vecnormalize.pkl`` beside the ``-i`` model; nothing is read from a folder the command did not name.
"""

from __future__ import annotations

import ast
import os
from collections import OrderedDict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import torch as th
import yaml

#: Top-level modules whose wrappers and callbacks a hyperparameter file may name.
TRUSTED_MODULES = frozenset({"gymnasium", "stable_baselines3", "sb3_contrib", "rl_zoo3", "sb3_latent"})
#: The hyperparameters that rl-zoo3 would ``eval`` when they are strings.
PYTHON_VALUED_KEYS = ("policy_kwargs", "replay_buffer_class", "replay_buffer_kwargs", "monitor_kwargs")
#: The hyperparameters that name classes to import.
IMPORTING_KEYS = ("env_wrapper", "vec_env_wrapper", "callback")
#: Module prefixes under which :func:`python_value` resolves a dotted class name.
_CLASS_NAMESPACES = {"nn": th.nn, "th.nn": th.nn, "torch.nn": th.nn, "th.optim": th.optim, "torch.optim": th.optim}


class SafeZooLoader(yaml.SafeLoader):
    """YAML's safe loader plus the two tags that rl-zoo3 writes in a run's ``config.yml`` and
    ``args.yml``: ``!!python/object/apply:collections.OrderedDict`` (a list of key, value pairs)
    and ``!!python/tuple``. Any other Python tag stays refused."""


def _ordered_dict(loader: SafeZooLoader, node: yaml.Node) -> OrderedDict:
    if not isinstance(node, yaml.SequenceNode):
        raise yaml.constructor.ConstructorError(None, None, "an OrderedDict written as a list of pairs", node.start_mark)
    args = loader.construct_sequence(node, deep=True)
    if len(args) != 1 or not all(isinstance(pair, list) and len(pair) == 2 for pair in args[0]):
        raise yaml.constructor.ConstructorError(None, None, "an OrderedDict written as a list of pairs", node.start_mark)
    return OrderedDict((key, value) for key, value in args[0])


SafeZooLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _ordered_dict)
SafeZooLoader.add_constructor(
    "tag:yaml.org,2002:python/tuple", lambda loader, node: tuple(loader.construct_sequence(node, deep=True))
)


def load_yaml(stream: Any) -> Any:
    """The YAML document of ``stream`` (a path or an open file) through :class:`SafeZooLoader`;
    a file that does not parse, or holds another tag, is a ``ValueError`` naming it and the line."""
    name = getattr(stream, "name", stream)
    try:
        if isinstance(stream, (str, os.PathLike)):
            with open(stream) as f:
                return yaml.load(f, Loader=SafeZooLoader)  # noqa: S506 (a safe loader)
        return yaml.load(stream, Loader=SafeZooLoader)  # noqa: S506 (a safe loader)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        where = f"{name}, line {mark.line + 1}" if mark is not None else str(name)
        problem = error.problem or error.context or type(error).__name__
        if isinstance(error, yaml.constructor.ConstructorError) and "constructor for the tag" in problem:
            problem += " (only plain YAML is read: a Python tag could run code)"
        raise ValueError(f"{where}: {problem}") from None
    except yaml.YAMLError as error:
        raise ValueError(f"{name}: not valid YAML ({error})") from None


def _literal(node: ast.AST, text: str, where: str) -> Any:
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, (ast.List, ast.Tuple, ast.Set)):
        items = [_literal(item, text, where) for item in node.elts]
        return {ast.List: list, ast.Tuple: tuple, ast.Set: set}[type(node)](items)
    if isinstance(node, ast.Dict) and None not in node.keys:
        return {_literal(k, text, where): _literal(v, text, where) for k, v in zip(node.keys, node.values, strict=True)}
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        value = _literal(node.operand, text, where)
        if isinstance(value, (int, float, complex)) and not isinstance(value, bool):
            return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        if all(keyword.arg is not None for keyword in node.keywords):
            return {keyword.arg: _literal(keyword.value, text, where) for keyword in node.keywords}
    if isinstance(node, ast.Attribute):
        name = ast.unparse(node)
        module, _, attr = name.rpartition(".")
        cls = getattr(_CLASS_NAMESPACES.get(module), attr, None)
        if isinstance(cls, type) and issubclass(cls, (th.nn.Module, th.optim.Optimizer)):
            return cls
    raise ValueError(
        f"{where}: {text!r} is not a plain value: it is parsed, not run, so only literals, lists, dicts, dict(key=...) "
        f"and torch classes (nn.ReLU, th.optim.Adam) are accepted; {ast.unparse(node)!r} is none of them "
        "(a string needs quotes: key:\"'text'\")"
    )


def python_value(text: str, where: str) -> Any:
    """The value that ``text`` writes in Python syntax, parsed without running anything: what
    rl-zoo3 would ``eval``. ``where`` names the file and key (or the argument) in errors."""
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise ValueError(f"{where}: {text!r} is not a Python value ({error.msg})") from None
    return _literal(tree.body, text, where)


def _refuse_normalize(value: Any, where: str) -> None:
    if value:
        raise ValueError(
            f"{where}: normalize={value!r}: VecNormalize stores its statistics as a pickle, which this package neither "
            "writes nor reads (unpickling runs code); remove 'normalize' (the BFM latent and task envs need none)"
        )


def check_hyperparams(hyperparams: dict[str, Any], where: str) -> dict[str, Any]:
    """``hyperparams`` with the strings rl-zoo3 would ``eval`` parsed by :func:`python_value`;
    refuses ``normalize`` and wrappers or callbacks from outside :data:`TRUSTED_MODULES`."""
    hyperparams = dict(hyperparams)
    _refuse_normalize(hyperparams.get("normalize"), where)
    hyperparams.pop("normalize", None)
    for key in PYTHON_VALUED_KEYS:
        if isinstance(hyperparams.get(key), str):
            hyperparams[key] = python_value(hyperparams[key], f"{where}: {key}")
    for key in IMPORTING_KEYS:
        names = hyperparams.get(key)
        for entry in names if isinstance(names, list) else [names]:
            name = next(iter(entry)) if isinstance(entry, dict) else entry
            if name is not None and (not isinstance(name, str) or name.split(".")[0] not in TRUSTED_MODULES):
                raise ValueError(
                    f"{where}: {key}: {name!r} is not a class of {', '.join(sorted(TRUSTED_MODULES))}; importing another "
                    "module from a hyperparameter file could run its code (register your own wrapper in a package and "
                    "pass it with --gym-packages, or wrap the env in Python)"
                )
    return hyperparams


def get_saved_hyperparams(
    stats_path: str, norm_reward: bool = False, test_mode: bool = False
) -> tuple[dict[str, Any], str | None]:
    """rl-zoo3's ``get_saved_hyperparams`` (the ``config.yml`` of a run folder) through
    :func:`load_yaml`, with ``normalize`` refused (see :func:`check_hyperparams`)."""
    if not os.path.isdir(stats_path):
        return {}, None
    config = Path(stats_path) / "config.yml"
    hyperparams = load_yaml(config) if config.is_file() else {}
    if not isinstance(hyperparams, dict):
        raise ValueError(f"{config}: expected a mapping of hyperparameters, got {type(hyperparams).__name__}")
    hyperparams = check_hyperparams(hyperparams, str(config))
    return {**hyperparams, "normalize": False}, stats_path


def _store_dict_call(self: Any, parser: Any, namespace: Any, values: list[str], option_string: str | None = None) -> None:
    """``-params``, ``--env-kwargs`` and the like: ``key:value`` items parsed by :func:`python_value`."""
    arguments = {}
    for item in values:
        key, separator, text = item.partition(":")
        if not separator:
            raise ValueError(f"{option_string} {item!r}: expected key:value")
        arguments[key] = python_value(text, f"{option_string} {item}")
    setattr(namespace, self.dest, arguments)


def harden_zoo() -> None:
    """Apply the module docstring's rules to rl-zoo3 (idempotent)."""
    import rl_zoo3
    import rl_zoo3.enjoy as zoo_enjoy
    import rl_zoo3.utils as zoo_utils
    from rl_zoo3.exp_manager import ExperimentManager

    if getattr(ExperimentManager, "_sb3_latent_hardened", False):
        return
    # What rl-zoo3's enjoy and utils modules call yaml for: every loader they name is the safe one.
    safe_yaml = SimpleNamespace(
        load=lambda stream, Loader=None: load_yaml(stream),
        safe_load=load_yaml,
        dump=yaml.dump,
        UnsafeLoader=SafeZooLoader,
        FullLoader=SafeZooLoader,
        SafeLoader=SafeZooLoader,
    )
    zoo_enjoy.yaml = zoo_utils.yaml = safe_yaml  # type: ignore[assignment]
    rl_zoo3.get_saved_hyperparams = zoo_enjoy.get_saved_hyperparams = zoo_utils.get_saved_hyperparams = get_saved_hyperparams
    zoo_utils.StoreDict.__call__ = _store_dict_call  # type: ignore[method-assign]

    read_hyperparameters = ExperimentManager.read_hyperparameters
    preprocess = ExperimentManager._preprocess_hyperparams

    def read_yaml_only(self: ExperimentManager) -> tuple[dict[str, Any], dict[str, Any]]:
        if not str(self.config).endswith((".yml", ".yaml")):
            raise ValueError(
                f"--conf-file {self.config}: only YAML files (.yml, .yaml) are read; rl-zoo3 would run a .py file or "
                "import a module"
            )
        if not os.path.isfile(self.config):
            raise ValueError(f"--conf-file {self.config}: no such file")
        load_yaml(self.config)  # its errors, named, before rl-zoo3's own safe_load
        return read_hyperparameters(self)

    def preprocess_parsed(self: ExperimentManager, hyperparams: dict[str, Any]) -> Any:
        return preprocess(self, check_hyperparams(hyperparams, f"{self.config} ({self.env_name.gym_id})"))

    def no_normalize(self: ExperimentManager, env: Any, eval_env: bool) -> Any:
        if self.trained_agent:
            stats = Path(self.trained_agent).parent / self.env_name / "vecnormalize.pkl"
            if stats.exists():
                raise ValueError(
                    f"{stats}: VecNormalize statistics beside the -i model are a pickle, which is not read (unpickling "
                    "runs code); move it away to continue from the model without them"
                )
        return env

    ExperimentManager.read_hyperparameters = read_yaml_only  # type: ignore[method-assign]
    ExperimentManager._preprocess_hyperparams = preprocess_parsed  # type: ignore[method-assign]
    ExperimentManager._maybe_normalize = no_normalize  # type: ignore[method-assign]
    ExperimentManager._sb3_latent_hardened = True  # type: ignore[attr-defined]
