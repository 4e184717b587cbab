"""What every BFM trainer shares: seeding, the weight average, and resumable state."""

from __future__ import annotations

import abc
import copy
import functools
import hashlib
import warnings

import torch

from sb3_latent.bfm.base import BaseBFM
from sb3_latent.bfm.buffer import OfflineReplay, TransitionBatch

TRAINER_FILE = "trainer.safetensors"


class NonFiniteTrainingError(FloatingPointError):
    """Training stopped: :attr:`BaseTrainer.max_nonfinite_in_a_row` updates in a row had a
    non-finite loss or gradient. The message names the update and the loss."""


class BaseTrainer(abc.ABC):
    """Owns the trainable copy of a BFM, its target networks and optimisers.

    Build it after moving the model to its device: the generator, the autocast device and the
    trainers' own networks (PSM's decomposition) are placed on ``model.device`` at construction.

    :param model: the model to train (trained in place).
    :param seed: seeds the trainer's own generator (latent sampling, noise, batches).
    :param compile: pass the loss functions through ``torch.compile`` (see :meth:`maybe_compile`).
    :param precision: ``"fp32"``, or ``"bf16"`` to run the loss computations under bf16
        autocast (mixed precision: fp32 weights and optimiser state, bf16 matmuls; several
        times faster on CPUs with AMX and on GPUs, at the cost of bf16 rounding in the losses).
    """

    PRECISIONS = ("fp32", "bf16")
    #: Updates in a row with a non-finite loss or gradient after which :meth:`update` raises
    #: :class:`NonFiniteTrainingError` (a diverged model, or data that breaks it).
    max_nonfinite_in_a_row = 20

    def __init__(self, model: BaseBFM, seed: int = 0, compile: bool = False, precision: str = "fp32") -> None:
        if precision not in self.PRECISIONS:
            raise ValueError(f"precision {precision!r}: expected one of {self.PRECISIONS}")
        self.compile = compile
        self.precision = precision
        self.model = model.train().requires_grad_(True)
        self.generator = torch.Generator(device=model.device).manual_seed(seed)
        self.num_updates = 0
        #: Optimiser steps skipped for a non-finite loss or gradient, by loss name.
        self.nonfinite_steps: dict[str, int] = {}
        self._nonfinite_in_a_row = 0
        self._nonfinite_this_update: tuple[str, float] | None = None
        #: The update count at which the model's weights came from an exported model
        #: (``bfm.train --init-from EXPORT``); until the next update, an export keeps the
        #: buffers estimated with those weights (FB's whitening) as they are.
        self.loaded_from_export_at: int | None = None
        self.ema_model: BaseBFM | None = None
        if model.config.weight_ema > 0:
            buffer, model.inference_buffer = model.inference_buffer, None
            self.ema_model = copy.deepcopy(model).requires_grad_(False)
            model.inference_buffer = buffer

    def maybe_compile(self, fn):
        """``fn`` as the trainer runs it: under bf16 autocast with ``precision="bf16"``, and
        through ``torch.compile`` (which fuses the element-wise work around the matmuls) with
        ``compile=True``. Keep random draws out of ``fn``."""
        if self.precision == "bf16":
            plain, device_type = fn, self.model.device.type

            def fn(*args, **kwargs):
                with torch.autocast(device_type, dtype=torch.bfloat16):
                    return plain(*args, **kwargs)

        return torch.compile(fn) if self.compile else fn

    @staticmethod
    def adam_kwargs() -> dict:
        # One fused kernel per parameter group instead of a Python loop over tensors.
        return {"fused": True}

    def latent_draws(self, n: int) -> dict[str, torch.Tensor]:
        """The random draws of one actor-critic step on latents, from the trainer's generator:
        sphere-Gaussian latents ``z_prior``, the batch rows of the goals (``goal_rows``), which
        rows take a goal latent (``use_goal``, a ``goal_prob`` share) and TD3's target noise."""
        config, g, device = self.model.config, self.generator, self.generator.device
        return {
            "z_prior": torch.randn(n, config.z_dim, generator=g, device=device),
            "goal_rows": torch.randperm(n, generator=g, device=device),
            "use_goal": torch.rand(n, 1, generator=g, device=device) < config.goal_prob,
            "target_noise": torch.randn(n, self.model.action_dim, generator=g, device=device),
        }

    def sample(self, replay: OfflineReplay) -> TransitionBatch:
        """The batch of one update: ``batch_size`` uniform transitions of ``replay``."""
        return replay.sample(self.model.config.batch_size, self.generator)

    @abc.abstractmethod
    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step; returns the losses to log. An update whose first loss (or one of
        its gradients) is not finite changes nothing and is not counted in ``num_updates``
        (:meth:`skip_update`); a later non-finite loss skips its own optimiser step."""

    def step_if_finite(self, optimizer: torch.optim.Optimizer, loss: torch.Tensor, name: str) -> bool:
        """Backward ``loss`` and step ``optimizer``, unless the loss or a gradient is NaN or
        inf: then the gradients are dropped, the weights and the optimiser state keep their
        values, the skip is counted in :attr:`nonfinite_steps` under ``name``, and ``False`` is
        returned."""
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        # One check (and one sync) for the loss and every gradient.
        if bool(torch.isfinite(torch.stack([loss.detach().float(), *torch._foreach_norm(grads)])).all()):
            optimizer.step()
            return True
        optimizer.zero_grad(set_to_none=True)
        self.nonfinite_steps[name] = self.nonfinite_steps.get(name, 0) + 1
        self._nonfinite_this_update = (name, loss.item())
        return False

    def _count_nonfinite_update(self) -> None:
        """Count an update that had a non-finite step; raise once there were too many in a row."""
        if self._nonfinite_this_update is None:
            self._nonfinite_in_a_row = 0
            return
        name, value = self._nonfinite_this_update
        self._nonfinite_this_update = None
        self._nonfinite_in_a_row += 1
        if self._nonfinite_in_a_row >= self.max_nonfinite_in_a_row:
            raise NonFiniteTrainingError(
                f"update {self.num_updates + 1}: {name} is {value} (or one of its gradients is not finite), "
                f"the {self._nonfinite_in_a_row}th update in a row with a non-finite loss or gradient: training stopped "
                "(look for outliers in the data, or lower the learning rates)"
            )

    def skip_update(self) -> dict[str, float]:
        """End an update whose first optimiser step was skipped by :meth:`step_if_finite`:
        nothing changed, ``num_updates`` stays; returns no losses."""
        self._count_nonfinite_update()
        return {}

    @abc.abstractmethod
    def target_modules(self) -> dict[str, torch.nn.Module]:
        """Target networks by name (saved for resuming)."""

    @abc.abstractmethod
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Optimisers by name (saved for resuming)."""

    def auxiliary_modules(self) -> dict[str, torch.nn.Module]:
        """Trained networks the trainer owns outside the exported model, by name (saved for
        resuming); e.g. PSM's policy-side decomposition. None by default."""
        return {}

    def after_update(self) -> None:
        """Count the update and move the weight average (with the usual warm-up of its decay)."""
        self._count_nonfinite_update()
        self.num_updates += 1
        if self.ema_model is not None:
            decay = min(self.model.config.weight_ema, (1 + self.num_updates) / (10 + self.num_updates))
            with torch.no_grad():
                torch._foreach_lerp_(*self._ema_tensors(), 1.0 - decay)

    @functools.cached_property
    def _ema_slots(self) -> list[tuple[dict, dict, str]]:
        """Where the weight average and the model keep each floating-point parameter and saved
        buffer: ``(ema module's dict, model module's dict, name)``. The dicts persist through
        ``.to()`` and ``load_state_dict`` (only their values change), and reading them is much
        cheaper than building ``state_dict()`` at every update."""
        saved = self.model.state_dict()
        slots = []
        for prefix, module in self.model.named_modules():
            ema_module = self.ema_model.get_submodule(prefix)  # type: ignore[union-attr]
            for name, tensor in module._parameters.items():
                if tensor is not None and tensor.is_floating_point():
                    slots.append((ema_module._parameters, module._parameters, name))
            for name, tensor in module._buffers.items():
                if tensor is not None and tensor.is_floating_point() and (f"{prefix}.{name}" if prefix else name) in saved:
                    slots.append((ema_module._buffers, module._buffers, name))
        return slots

    def _ema_tensors(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """(weight-average tensors, model tensors) in matching order, read from their modules at each call."""
        return [ema[name] for ema, _, name in self._ema_slots], [model[name] for _, model, name in self._ema_slots]

    def export_model(self) -> BaseBFM:
        """The frozen model to save: the weight average if one is kept, else the current weights."""
        source = self.ema_model if self.ema_model is not None else self.model
        buffer, self.model.inference_buffer = self.model.inference_buffer, None
        try:
            model = copy.deepcopy(source)
        finally:
            self.model.inference_buffer = buffer
        model.inference_buffer = buffer
        return model.eval().requires_grad_(False)

    def _saved_modules(self) -> dict[str, torch.nn.Module]:
        modules = {**self.target_modules(), **self.auxiliary_modules()}
        if self.ema_model is not None:
            modules["ema_model"] = self.ema_model
        return modules

    # -- resumable state as plain tensors (saved with safetensors, never pickled) ----------
    def state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        for name, module in self._saved_modules().items():
            tensors.update({f"{name}.{k}": v for k, v in module.state_dict().items()})
        for name, optimizer in self.optimizers().items():
            for index, state in optimizer.state_dict()["state"].items():
                tensors.update({f"{name}.{index}.{key}": torch.as_tensor(value) for key, value in state.items()})
        tensors["generator_state"] = self.generator.get_state()
        # A CPU generator's state cannot seed a CUDA one (nor the reverse): record which it is.
        tensors["generator_device"] = torch.tensor(list(self.generator.device.type.encode()), dtype=torch.uint8)
        tensors["num_updates"] = torch.tensor(self.num_updates, dtype=torch.int64)
        return tensors

    def _restore_generator(self, tensors: dict[str, torch.Tensor], source: str) -> None:
        """Set the generator to the saved state; a state saved on another kind of device (a run
        moved between CPU and GPU) re-seeds it from a hash of that state instead, with a warning:
        the run goes on, with random draws of its own. Checkpoints from before the device was
        recorded count as made on this device."""
        state = tensors["generator_state"]
        saved_device = (
            bytes(tensors["generator_device"].tolist()).decode()
            if "generator_device" in tensors
            else self.generator.device.type
        )
        if saved_device == self.generator.device.type:
            self.generator.set_state(state)
            return
        seed = int.from_bytes(hashlib.sha256(state.numpy().tobytes()).digest()[:8], "little")
        self.generator.manual_seed(seed)
        warnings.warn(
            f"{source}: its random-number state is a {saved_device} generator's and this run is on "
            f"{self.generator.device.type}: the generator is re-seeded from it, so the random draws from here on "
            "differ from those of a run left on one device",
            stacklevel=3,
        )

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], source: str = TRAINER_FILE) -> None:
        """Restore :meth:`state_tensors`; ``source`` names the file in error messages."""

        def part(prefix: str) -> dict[str, torch.Tensor]:
            return {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}

        try:
            self.model.load_state_dict(part("model"))
            for name, module in self._saved_modules().items():
                module.load_state_dict(part(name))
            for name, optimizer in self.optimizers().items():
                saved = part(name)
                state: dict[int, dict[str, torch.Tensor]] = {}
                for key, value in saved.items():
                    index, field = key.split(".", 1)
                    state.setdefault(int(index), {})[field] = value
                # Every parameter's state has the same fields (Adam: step, exp_avg, exp_avg_sq); a
                # missing one would only fail inside the first optimiser step.
                fields = set().union(*state.values())
                lacking = {index: sorted(fields - set(entry)) for index, entry in state.items() if set(entry) != fields}
                n_params = sum(len(group["params"]) for group in optimizer.param_groups)
                if lacking or (state and len(state) != n_params):
                    raise ValueError(
                        f"optimiser {name!r}: state of {len(state)} of its {n_params} parameters, lacking {lacking}"
                    )
                optimizer.load_state_dict({"state": state, "param_groups": optimizer.state_dict()["param_groups"]})
            self._restore_generator(tensors, source)
            self.num_updates = int(tensors["num_updates"])
        except (KeyError, RuntimeError, ValueError) as error:
            raise ValueError(f"{source}: trainer state does not fit this model ({error})") from error
