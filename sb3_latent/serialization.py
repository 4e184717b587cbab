"""Pickle-free SB3 zips for this package's algorithms.

SB3's ``save`` writes every attribute that JSON cannot hold (the spaces, the policy class, the
learning-rate schedule, action noise, ``train_freq``...) as a cloudpickle, and its ``load``
unpickles them: loading a zip from someone else could run their code. The algorithms here
(LoLA, ReLA, the TD3 baselines) save those attributes as plain JSON instead (:func:`encode`):
classes by import path, Box spaces and arrays by their values, small objects (schedules,
action noise) by class and attributes. Their ``load`` rebuilds them (:func:`decode`) and
passes them to SB3's as ``custom_objects``, and refuses a zip that still holds a pickled entry
(one saved by SB3's own ``save``) unless ``custom_objects`` replaces it. The ``.pth`` parts of
the zip are state dicts, which SB3 already reads with ``torch.load(weights_only=True)``.

Classes are imported only from :data:`IMPORTABLE_PACKAGES`.
"""

from __future__ import annotations

import collections
import enum
import functools
import importlib
import io
import json
import pathlib
import types
import zipfile
from typing import Any

import gymnasium as gym
import numpy as np

#: Top-level packages whose classes a zip may name (importing them runs no code from the zip).
IMPORTABLE_PACKAGES = frozenset({"sb3_latent", "stable_baselines3", "sb3_contrib", "rl_zoo3", "torch", "gymnasium", "numpy"})
TAG = "__sb3_latent__"
#: SB3's marker of a cloudpickled entry in the zip's ``data``.
PICKLED = ":serialized:"


def _is_json(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError, OverflowError):
        return False
    return True


def _class_path(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _import_class(path: str) -> Any:
    module_name, _, qualname = path.partition(":")
    if module_name.split(".")[0] not in IMPORTABLE_PACKAGES:
        raise ValueError(f"the zip names {path!r}: only classes of {sorted(IMPORTABLE_PACKAGES)} are loaded")
    obj: Any = importlib.import_module(module_name)
    for name in qualname.split("."):
        obj = getattr(obj, name)
    return obj


def encode(value: Any, key: str) -> Any:
    """``value`` as plain JSON data; ``key`` names it in the error raised for what cannot be encoded."""
    if _is_json(value):
        return value
    if isinstance(value, type):
        return {TAG: "class", "path": _class_path(value)}
    if isinstance(value, enum.Enum):
        return {TAG: "enum", "path": _class_path(type(value)), "value": value.value}
    if isinstance(value, np.ndarray):
        return {TAG: "ndarray", "dtype": str(value.dtype), "data": value.tolist()}
    if isinstance(value, gym.spaces.Box):
        return {TAG: "box", "dtype": str(value.dtype), "low": value.low.tolist(), "high": value.high.tolist()}
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # a namedtuple, e.g. SB3's TrainFreq
        return {TAG: "namedtuple", "path": _class_path(type(value)), "fields": [encode(v, key) for v in value]}
    if isinstance(value, (list, tuple)):
        return {TAG: "tuple" if isinstance(value, tuple) else "list", "items": [encode(v, key) for v in value]}
    if isinstance(value, collections.deque):  # SB3's episode-info buffers
        return {TAG: "deque", "maxlen": value.maxlen, "items": [encode(v, key) for v in value]}
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {TAG: "dict", "items": {k: encode(v, f"{key}.{k}") for k, v in value.items()}}
    if isinstance(value, (types.FunctionType, types.MethodType, types.BuiltinFunctionType, functools.partial)):
        raise ValueError(
            f"{key} is a Python function ({value!r}): saving it would need pickle. Use a float or an SB3 schedule "
            "object (stable_baselines3.common.utils.LinearSchedule) instead"
        )
    if hasattr(value, "__dict__") and type(value).__module__.split(".")[0] in IMPORTABLE_PACKAGES:
        return {TAG: "object", "path": _class_path(type(value)), "state": {k: encode(v, f"{key}.{k}") for k, v in vars(value).items()}}
    raise ValueError(f"{key}: cannot save a {type(value).__name__} without pickle")


def decode(value: Any) -> Any:
    """The inverse of :func:`encode`."""
    if isinstance(value, list):
        return [decode(v) for v in value]
    if not isinstance(value, dict):
        return value
    kind = value.get(TAG)
    if kind is None:
        return {k: decode(v) for k, v in value.items()}
    if kind == "class":
        return _import_class(value["path"])
    if kind == "enum":
        return _import_class(value["path"])(value["value"])
    if kind == "ndarray":
        return np.asarray(value["data"], dtype=value["dtype"])
    if kind == "box":
        dtype = np.dtype(value["dtype"])
        return gym.spaces.Box(np.asarray(value["low"], dtype), np.asarray(value["high"], dtype), dtype=dtype)
    if kind == "namedtuple":
        return _import_class(value["path"])(*(decode(v) for v in value["fields"]))
    if kind in ("tuple", "list"):
        items = [decode(v) for v in value["items"]]
        return tuple(items) if kind == "tuple" else items
    if kind == "deque":
        return collections.deque((decode(v) for v in value["items"]), maxlen=value["maxlen"])
    if kind == "dict":
        return {k: decode(v) for k, v in value["items"].items()}
    if kind == "object":
        cls = _import_class(value["path"])
        obj = cls.__new__(cls)
        obj.__dict__.update({k: decode(v) for k, v in value["state"].items()})
        return obj
    raise ValueError(f"unknown entry kind {kind!r}")


def _read_data(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 zip, without deserialising anything."""
    if isinstance(path, io.BufferedIOBase):
        position = path.tell()
        with zipfile.ZipFile(path) as archive:
            text = archive.read("data").decode()
        path.seek(position)
        return json.loads(text)
    path = pathlib.Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data").decode())


class PickleFreeSaveMixin:
    """``save`` / ``load`` of an SB3 algorithm without pickles in ``data`` (see the module docstring)."""

    def _excluded_save_params(self) -> list[str]:
        # Rebuilt from learning_rate by _setup_model on load.
        return [*super()._excluded_save_params(), "lr_schedule"]  # type: ignore[misc]

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save``, with the attributes it would pickle written by :func:`encode` instead."""
        # The attributes SB3's save writes to data: all but the excluded ones and the torch parts.
        skipped = (set(exclude or ()) | set(self._excluded_save_params())) - set(include or ())
        state_dicts, torch_variables = self._get_torch_save_params()  # type: ignore[attr-defined]
        skipped |= {name.split(".")[0] for name in state_dicts + torch_variables}
        originals = {key: value for key, value in vars(self).items() if key not in skipped and not _is_json(value)}
        encoded = {key: encode(value, key) for key, value in originals.items()}
        try:
            vars(self).update(encoded)
            super().save(path, exclude=exclude, include=include)  # type: ignore[misc]
        finally:
            vars(self).update(originals)

    @classmethod
    def load(cls, path: Any, env: Any = None, device: Any = "auto", custom_objects: dict[str, Any] | None = None, **kwargs: Any) -> Any:
        """SB3's ``load`` with the encoded attributes rebuilt; a zip holding a pickled entry that
        ``custom_objects`` does not replace is refused."""
        if isinstance(env, str):  # an env id, as the constructors accept
            env = gym.make(env)
        custom_objects = dict(custom_objects or {})
        data = _read_data(path)
        pickled = sorted(k for k, v in data.items() if isinstance(v, dict) and PICKLED in v and k not in custom_objects)
        if pickled:
            raise ValueError(
                f"{path}: the entries {pickled} are pickled (saved by SB3's own save or an older version); "
                "they are not unpickled here. Pass replacements as custom_objects={...}, or, if you trust the file, "
                "load it with stable_baselines3.common.base_class.BaseAlgorithm.load and save it again"
            )
        rebuilt = {k: decode(v) for k, v in data.items() if isinstance(v, dict) and TAG in v and k not in custom_objects}
        return super().load(path, env=env, device=device, custom_objects={**rebuilt, **custom_objects}, **kwargs)  # type: ignore[misc]
