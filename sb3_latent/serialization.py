"""Pickle-free SB3 zips for this package's algorithms.

SB3's ``save`` writes every attribute that JSON cannot hold (the spaces, the policy class, the
learning-rate schedule, action noise, ``train_freq``...) as a cloudpickle, and its ``load``
unpickles them: loading a zip from someone else could run their code. The algorithms here
(LoLA, ReLA, the TD3 baselines) save those attributes as plain JSON instead (:func:`encode`):
classes by import path, Box spaces, arrays and numpy scalars by their values, and a few kinds
of small SB3 objects (schedules, action noise) by class and attributes. Their ``load``
rebuilds them (:func:`decode`) and passes them to SB3's as ``custom_objects``, and refuses a
zip that still holds a pickled entry (one saved by SB3's own ``save``) unless
``custom_objects`` replaces it. The ``.pth`` parts of the zip must be state dicts of
tensors (read with ``torch.load(weights_only=True)``); one holding a pickled object is refused.

What a zip can make ``load`` do is bounded by what it can name:

- a class only from a module already imported (or :data:`EXTRA_MODULES`) of
  :data:`IMPORTABLE_PACKAGES`, named by its own ``__module__`` and ``__qualname__``, and a
  subclass of one of :func:`_class_bases` (policies, buffers, optimisers, torch modules,
  enums, namedtuples, numpy scalar types) or a class of rebuildable objects: never a function, never an import that runs a
  module's ``__main__``;
- an object (built without ``__init__``, its attributes set from the zip) only of an SB3
  action-noise or schedule class, of rl-zoo3's schedules, or of a :class:`PlainState` class.
"""

from __future__ import annotations

import collections
import enum
import functools
import io
import json
import pathlib
import pickle
import sys
import types
import zipfile
from typing import Any

import gymnasium as gym
import numpy as np
import torch

#: Top-level packages whose classes a zip may name.
IMPORTABLE_PACKAGES = frozenset({"sb3_latent", "stable_baselines3", "sb3_contrib", "rl_zoo3", "torch", "gymnasium", "numpy"})
#: Modules a zip may cause to be imported when they are not imported yet (rl-zoo3's schedules).
EXTRA_MODULES = frozenset({"rl_zoo3.utils"})
TAG = "__sb3_latent__"
#: SB3's marker of a cloudpickled entry in the zip's ``data``.
PICKLED = ":serialized:"


def _is_json(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError, OverflowError):
        return False
    return True


@functools.cache
def _class_bases() -> tuple[type, ...]:
    """What a class named in a zip must derive from (or be one of :func:`_is_object_class`'s)."""
    from stable_baselines3.common.buffers import BaseBuffer
    from stable_baselines3.common.policies import BasePolicy

    return (BasePolicy, BaseBuffer, torch.optim.Optimizer, torch.nn.Module, enum.Enum, tuple, np.generic)


class PlainState:
    """Base of this package's small objects that a zip holds by their attributes, plain data only
    (numbers, strings, lists, dicts, None), rebuilt on load without ``__init__`` (ReLA's remedies)."""


@functools.cache
def _object_classes() -> tuple[type, ...]:
    """The classes whose instances are saved by attributes: SB3's action noises and schedules, and :class:`PlainState`."""
    from stable_baselines3.common import utils
    from stable_baselines3.common.noise import ActionNoise

    schedules = tuple(
        getattr(utils, name) for name in ("FloatSchedule", "ConstantSchedule", "LinearSchedule") if hasattr(utils, name)
    )
    return (ActionNoise, *schedules, PlainState)


def _is_object_class(cls: type) -> bool:
    # rl-zoo3's "lin_0.001"-style schedules are small classes of its utils module.
    return issubclass(cls, _object_classes()) or (cls.__module__ == "rl_zoo3.utils" and cls.__name__.endswith("Schedule"))


def _class_path(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _import_class(path: str) -> type:
    """The class ``module:qualname``, within the bounds in the module docstring."""
    module_name, _, qualname = path.partition(":")
    if module_name.split(".")[0] not in IMPORTABLE_PACKAGES or "__main__" in module_name.split("."):
        raise ValueError(f"the zip names {path!r}: only classes of {sorted(IMPORTABLE_PACKAGES)} are loaded")
    module = sys.modules.get(module_name)
    if module is None and module_name in EXTRA_MODULES:
        import importlib

        module = importlib.import_module(module_name)
    if module is None:
        raise ValueError(
            f"the zip names {path!r}, from a module that is not imported: import it first, or pass custom_objects"
        )
    obj: Any = module
    for name in qualname.split("."):
        # vars(), not getattr: a module's __getattr__ hook could import or run something.
        obj = vars(obj).get(name) if hasattr(obj, "__dict__") else None
    if not (isinstance(obj, type) and _class_path(obj) == path and (issubclass(obj, _class_bases()) or _is_object_class(obj))):
        raise ValueError(f"the zip names {path!r}, which is not a class this loader rebuilds")
    return obj


def encode(value: Any, key: str) -> Any:
    """``value`` as plain JSON data; ``key`` names it in the error raised for what cannot be encoded."""
    if _is_json(value):
        return value
    if isinstance(value, type):
        try:
            _import_class(_class_path(value))
        except ValueError as error:
            raise ValueError(
                f"{key}: {value!r} cannot be saved without pickle ({error}); pass it as custom_objects on load"
            ) from error
        return {TAG: "class", "path": _class_path(value)}
    if isinstance(value, enum.Enum):
        return {TAG: "enum", "path": _class_path(type(value)), "value": encode(value.value, key)}
    if isinstance(value, np.generic):
        return {TAG: "scalar", "dtype": str(value.dtype), "value": value.item()}
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise ValueError(f"{key}: an object array cannot be saved without pickle")
        return {TAG: "ndarray", "dtype": str(value.dtype), "shape": list(value.shape), "data": value.ravel().tolist()}
    if isinstance(value, gym.spaces.Box):
        return {TAG: "box", "dtype": str(value.dtype), "low": encode(value.low, key), "high": encode(value.high, key)}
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
    if _is_object_class(type(value)):
        return {
            TAG: "object",
            "path": _class_path(type(value)),
            "state": {k: encode(v, f"{key}.{k}") for k, v in vars(value).items()},
        }
    raise ValueError(f"{key}: cannot save a {type(value).__name__} without pickle")


def decode(value: Any) -> Any:  # noqa: C901 (one branch per encoded type)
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
        cls = _import_class(value["path"])
        if not issubclass(cls, enum.Enum):
            raise ValueError(f"the zip names {value['path']!r} as an enum")
        return cls(decode(value["value"]))
    if kind == "scalar":
        return np.dtype(value["dtype"]).type(value["value"])
    if kind == "ndarray":
        return np.asarray(value["data"], dtype=value["dtype"]).reshape(value["shape"])
    if kind == "box":
        dtype = np.dtype(value["dtype"])
        return gym.spaces.Box(decode(value["low"]).astype(dtype), decode(value["high"]).astype(dtype), dtype=dtype)
    if kind == "namedtuple":
        cls = _import_class(value["path"])
        if not (issubclass(cls, tuple) and hasattr(cls, "_fields")):
            raise ValueError(f"the zip names {value['path']!r} as a namedtuple")
        return cls(*(decode(v) for v in value["fields"]))
    if kind in ("tuple", "list"):
        items = [decode(v) for v in value["items"]]
        return tuple(items) if kind == "tuple" else items
    if kind == "deque":
        return collections.deque((decode(v) for v in value["items"]), maxlen=value["maxlen"])
    if kind == "dict":
        return {k: decode(v) for k, v in value["items"].items()}
    if kind == "object":
        cls = _import_class(value["path"])
        if not _is_object_class(cls):
            raise ValueError(f"the zip names {value['path']!r} as an object to rebuild")
        obj = cls.__new__(cls)
        obj.__dict__.update({k: decode(v) for k, v in value["state"].items()})
        return obj
    raise ValueError(f"unknown entry kind {kind!r}")


def _check_state_dicts(archive: zipfile.ZipFile, path: Any) -> None:
    """Refuse a ``.pth`` entry that is not a plain state dict (tensors, numbers, strings): SB3
    reads them with ``torch.load(weights_only=True)``, which refuses pickled objects with a long
    traceback; this names the zip and the entry in one line."""
    for name in archive.namelist():
        if name.endswith(".pth"):
            try:
                torch.load(io.BytesIO(archive.read(name)), map_location="cpu", weights_only=True)
            except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile) as error:
                first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
                raise ValueError(
                    f"{path}: the entry {name!r} is not a plain state dict of tensors and is not loaded (a pickled "
                    f"object could run code): {first}"
                ) from None


def _read_data(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 zip, without deserialising anything, after checking its
    ``.pth`` entries (:func:`_check_state_dicts`); a file that is no such zip (truncated,
    another kind of file, no ``data`` entry) is a ``ValueError`` naming it."""
    position = path.tell() if isinstance(path, io.BufferedIOBase) else None
    if not isinstance(path, io.BufferedIOBase):
        path = pathlib.Path(path)
        if not path.exists() and pathlib.Path(f"{path}.zip").exists():  # as SB3 does: "model" means "model.zip"
            path = pathlib.Path(f"{path}.zip")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data").decode())
            _check_state_dicts(archive, path)
    except (zipfile.BadZipFile, KeyError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a model zip saved by this package (truncated, or another file): {error!r}") from error
    if position is not None:
        path.seek(position)  # type: ignore[union-attr]
    if not isinstance(data, dict):
        raise ValueError(f"{path}: its 'data' entry is not a JSON object")
    return data


def check_finite_policy(model: Any, where: str) -> None:
    """Raise a ``ValueError`` naming the first floating-point tensor of ``model.policy`` that
    holds a NaN or an infinity; ``where`` says which file it was to be saved to or loaded from."""
    for name, tensor in model.policy.state_dict().items():
        if tensor.is_floating_point() and not bool(tensor.isfinite().all()):
            raise ValueError(f"{where}: policy tensor {name!r} holds non-finite values (NaN or inf)")


class PickleFreeSaveMixin:
    """``save`` / ``load`` of an SB3 algorithm without pickles in ``data`` (see the module
    docstring). A policy with a non-finite weight is neither saved nor loaded."""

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
        for key, value in encoded.items():
            if not _is_json(value):  # SB3 would pickle it: never
                raise ValueError(f"{key}: cannot save {value!r} without pickle")
        check_finite_policy(self, f"{path} (not saved: an earlier file there is kept)")
        try:
            vars(self).update(encoded)
            super().save(path, exclude=exclude, include=include)  # type: ignore[misc]
        finally:
            vars(self).update(originals)

    @classmethod
    def load(
        cls, path: Any, env: Any = None, device: Any = "auto", custom_objects: dict[str, Any] | None = None, **kwargs: Any
    ) -> Any:
        """SB3's ``load`` with the encoded attributes rebuilt; a zip holding a pickled entry that
        ``custom_objects`` does not replace is refused."""
        if isinstance(env, str):  # an env id, as the constructors accept
            env = gym.make(env)
        custom_objects = dict(custom_objects or {})
        data = _read_data(path)
        pickled = sorted(k for k, v in data.items() if isinstance(v, dict) and PICKLED in v and k not in custom_objects)
        if pickled:
            raise ValueError(
                f"{path}: the entries {pickled} are pickled (saved by SB3's own save or an earlier version of this "
                "package); they are not unpickled here. Pass replacements as custom_objects={...}, or, if you trust the "
                f"file, load it once with stable_baselines3.common.base_class.BaseAlgorithm.load.__func__({cls.__name__}, "
                "path, ...) "
                "and save it again"
            )
        rebuilt = {k: decode(v) for k, v in data.items() if isinstance(v, dict) and TAG in v and k not in custom_objects}
        policy_class, policies = rebuilt.get("policy_class"), tuple(getattr(cls, "policy_aliases", {}).values())
        if isinstance(policy_class, type) and policies and not issubclass(policy_class, policies):
            # SB3 would fail later on a missing key, or on an unrelated check.
            raise ValueError(
                f"{path}: saved with the policy {_class_path(policy_class)}, which {cls.__name__} does not use "
                f"({', '.join(_class_path(p) for p in policies)}): load it with the algorithm that saved it"
            )
        try:
            custom_objects = {**rebuilt, **custom_objects}
            model = super().load(path, env=env, device=device, custom_objects=custom_objects, **kwargs)  # type: ignore[misc]
        except (zipfile.BadZipFile, EOFError) as error:  # a damaged entry inside a readable zip
            raise ValueError(f"{path}: a damaged entry in the zip ({error!r})") from error
        check_finite_policy(model, str(path))
        return model


#: The arrays of an SB3 ReplayBuffer that hold its transitions.
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def save_replay_buffer(buffer: Any, path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """An SB3 ``ReplayBuffer`` (or subclass) as an ``.npz``: its filled rows and a JSON header
    (class, sizes, write position, constructor flags); no pickle. A ``str`` or ``Path`` without
    a suffix gets ``.npz``, as ``numpy.savez`` does."""
    rows = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {name: getattr(buffer, name)[:rows] for name in REPLAY_ARRAYS if getattr(buffer, name, None) is not None}
    if buffer.optimize_memory_usage and not buffer.full:
        # The last transition's next observation sits in observations[pos].
        arrays["observations"] = buffer.observations[: min(rows + 1, buffer.buffer_size)]
    header = {
        "class": _class_path(type(buffer)),
        "buffer_size": buffer.buffer_size,  # per env, as SB3 stores it
        "n_envs": buffer.n_envs,
        "pos": buffer.pos,
        "full": buffer.full,
        "optimize_memory_usage": buffer.optimize_memory_usage,
        "handle_timeout_termination": buffer.handle_timeout_termination,
        "kwargs": buffer.constructor_kwargs() if hasattr(buffer, "constructor_kwargs") else {},
    }
    contents = {"header": np.array(json.dumps(header)), **arrays}
    if isinstance(path, (str, pathlib.Path)) and pathlib.Path(path).suffix:
        # Exactly the path given (numpy would add .npz to e.g. CheckpointCallback's "....pkl").
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            np.savez(f, **contents)
    else:
        if isinstance(path, (str, pathlib.Path)):
            pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **contents)


def _check_replay_contents(header: Any, arrays: dict[str, np.ndarray], path: Any) -> None:
    """Refuse a replay-buffer header whose sizes and write position disagree with its arrays
    (a buffer that loads and then fails, or samples unwritten rows, in ``learn``), and any
    non-finite or non-numeric transition value."""
    fields = {"class": str, "buffer_size": int, "n_envs": int, "pos": int, "full": bool}
    fields.update(optimize_memory_usage=bool, handle_timeout_termination=bool, kwargs=dict)
    if not isinstance(header, dict):
        raise ValueError(f"{path}: the replay buffer's header is a {type(header).__name__}, not a JSON object")
    for key, kind in fields.items():
        value = header.get(key)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ValueError(f"{path}: header field {key!r} is {value!r}, expected a {kind.__name__}")
    size, pos = header["buffer_size"], header["pos"]
    if size < 1 or header["n_envs"] < 1:
        raise ValueError(f"{path}: header buffer_size={size}, n_envs={header['n_envs']}: expected >= 1")
    if not 0 <= pos < size:
        raise ValueError(f"{path}: header pos={pos} is outside the buffer's {size} rows")
    rows = size if header["full"] else pos
    for name, array in arrays.items():
        extra = 1 if name == "observations" and header["optimize_memory_usage"] and not header["full"] else 0
        if array.ndim == 0 or len(array) not in (rows, min(rows + extra, size)):
            raise ValueError(
                f"{path}: array {name!r} has {array.shape[0] if array.ndim else 0} rows, but the header "
                f"(pos={pos}, full={header['full']}) says {rows} are filled"
            )
        if not np.issubdtype(array.dtype, np.number) and array.dtype != np.bool_:
            raise ValueError(f"{path}: array {name!r} holds {array.dtype}, not numbers")
        bad = ~np.isfinite(array) if np.issubdtype(array.dtype, np.floating) else None
        if bad is not None and bad.any():
            where = tuple(np.argwhere(bad)[0])
            raise ValueError(f"{path}: array {name!r} holds a non-finite value ({array[where]}) at row {where[0]}")


def load_replay_buffer(
    path: str | pathlib.Path | io.BufferedIOBase, observation_space: Any, action_space: Any, device: Any, n_envs: int
) -> Any:
    """The inverse of :func:`save_replay_buffer`, checked against the model's spaces; read with
    ``allow_pickle=False``, so an SB3 pickle (``.pkl``) is refused with a clear error."""
    from stable_baselines3.common.buffers import ReplayBuffer

    if isinstance(path, (str, pathlib.Path)) and not pathlib.Path(path).exists() and pathlib.Path(f"{path}.npz").exists():
        path = pathlib.Path(f"{path}.npz")
    try:
        with np.load(path, allow_pickle=False) as npz:
            header = json.loads(str(npz["header"]))
            arrays = {name: npz[name] for name in npz.files if name != "header"}
    except (ValueError, OSError, KeyError) as error:
        raise ValueError(
            f"{path}: not a replay buffer saved by this package (an .npz with a header; SB3's pickles are not read): {error}"
        ) from error
    _check_replay_contents(header, arrays, path)
    cls = _import_class(header["class"])
    if not issubclass(cls, ReplayBuffer):
        raise ValueError(f"{path}: {header['class']} is not a ReplayBuffer")
    if header["n_envs"] != n_envs:
        raise ValueError(f"{path}: the buffer holds transitions of {header['n_envs']} envs, but this model steps {n_envs}")
    buffer = cls(
        header["buffer_size"] * header["n_envs"],
        observation_space,
        action_space,
        device=device,
        n_envs=header["n_envs"],
        optimize_memory_usage=header["optimize_memory_usage"],
        handle_timeout_termination=header["handle_timeout_termination"],
        **header["kwargs"],
    )
    for name, array in arrays.items():
        target = getattr(buffer, name, None)
        if name not in REPLAY_ARRAYS or target is None or array.shape[1:] != target.shape[1:] or len(array) > len(target):
            expected = None if target is None else f"[<= {len(target)}, {', '.join(map(str, target.shape[1:]))}]"
            raise ValueError(f"{path}: array {name!r} has shape {array.shape}, expected {expected} for this model's spaces")
        target[: len(array)] = array
    buffer.pos, buffer.full = header["pos"], header["full"]
    return buffer


class PickleFreeOffPolicyMixin(PickleFreeSaveMixin):
    """:class:`PickleFreeSaveMixin` for SB3's off-policy algorithms (TD3 and its subclasses): the
    replay buffer is saved and loaded as an ``.npz`` (:func:`save_replay_buffer`), not a pickle."""

    def _excluded_save_params(self) -> list[str]:
        # SB3's TD3 gathers the actor's and critic's "running_" buffers (batch-norm statistics,
        # e.g. a Meta Motivo actor's frozen normaliser) into lists that _setup_model rebuilds.
        batch_norm_lists = [f"{net}_batch_norm_stats{suffix}" for net in ("actor", "critic") for suffix in ("", "_target")]
        return [*super()._excluded_save_params(), *batch_norm_lists]

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """The replay buffer as an ``.npz`` (arrays and a JSON header), not SB3's pickle."""
        assert self.replay_buffer is not None, "The replay buffer is not defined"  # type: ignore[attr-defined]
        save_replay_buffer(self.replay_buffer, path)  # type: ignore[attr-defined]

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Load a buffer written by :meth:`save_replay_buffer` (``truncate_last_traj`` concerns
        SB3's HER buffers only, which these algorithms do not use)."""
        self.replay_buffer = load_replay_buffer(path, self.observation_space, self.action_space, self.device, self.n_envs)  # type: ignore[attr-defined]
