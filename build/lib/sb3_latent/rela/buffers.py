"""ReLA's replay buffer: it stores, once per transition, what the frozen BFM gives of it.

ReLA's updates evaluate the frozen BFM at replayed transitions, and with the BFM, z_r and w_r
frozen part of that work is the same at every update that samples the transition:

- the base term of the critic (paper eq. (3)), psi(s, a, z_r)^T w_r of the stored (s, a);
- at the next state s': the z-independent part of pi_z(s') (the observation's share of the
  actor's first layers) and the action-independent part of psi(s', ., z_r) (its (s, z)
  tower), see :mod:`sb3_latent.rela.state_parts`. An update then only runs the
  z-dependent rest of pi_z(s') and the action-dependent rest of psi(s', pi_z(s'), z_r).

:class:`BaseValueReplayBuffer` computes both in batched forwards over the transitions added
since the cache was last filled, when a sample first draws one of them (with one update per
env step, every few steps rather than at every step), and returns them with the samples.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

#: ``(observations [N, obs_dim], actions [N, action_dim]) -> base values [N, 1]`` (no gradient needed).
BaseValueFn = Callable[[th.Tensor, th.Tensor], th.Tensor]
#: ``next observations [N, obs_dim] -> {name: [N, ...]}``: the state-only parts to store.
NextStatePartsFn = Callable[[th.Tensor], dict[str, th.Tensor]]


class BaseValueReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` plus ``base_values`` ``[batch, 1]``, psi(s, a, z_r)^T w_r
    of the sampled (s, a), and ``next_state_parts``, the stored parts of the sampled s' by
    name; each is ``None`` when the buffer has no function attached for it."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None = None
    base_values: th.Tensor | None = None
    next_state_parts: dict[str, th.Tensor] | None = None


class BaseValueReplayBuffer(ReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.ReplayBuffer` that caches what the
    frozen BFM gives of every stored transition (see the module docstring).

    The cache is filled lazily: :meth:`add` only counts the new rows, and the first
    :meth:`sample` that draws one of them evaluates all rows added since in batched calls of
    the functions given to :meth:`set_cache_fns`. Without functions (e.g. a buffer just loaded) samples carry
    ``None``; attaching them marks every stored row for recomputation, so a buffer saved with
    one task's z_r / w_r is never read with another's values.

    Memory: the next-state parts take ``(2 + heads) * hidden`` floats per transition (4 KB at
    the cpu preset, 16 KB at the paper's width 1024), in arrays that grow with the
    transitions stored (up to ``buffer_size`` rows). With
    ``optimize_memory_usage`` (next states not stored) or ``cache_next_state_parts=False``
    they are not cached and are recomputed at every update (same maths).

    Takes the arguments of SB3's ``ReplayBuffer``, plus ``cache_next_state_parts``. Random
    draws are those of SB3's buffer, in the same order, so seeded runs sample the same
    transitions.
    """

    #: Rows per batched evaluation when filling the cache (bounds the forward's memory).
    CHUNK = 4096

    def __init__(self, *args: Any, cache_next_state_parts: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.cache_next_state_parts = cache_next_state_parts and not self.optimize_memory_usage
        self.base_values = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.next_state_parts: dict[str, np.ndarray] = {}
        self._n_pending = 0
        self._base_value_fn: BaseValueFn | None = None
        self._next_state_parts_fn: NextStatePartsFn | None = None

    def set_cache_fns(self, base_value_fn: BaseValueFn | None, next_state_parts_fn: NextStatePartsFn | None = None) -> None:
        """Attach (or, with ``None``, detach) the functions whose values are cached; every
        stored row is (re)computed at the next sample."""
        self._base_value_fn = base_value_fn
        self._next_state_parts_fn = next_state_parts_fn if self.cache_next_state_parts else None
        self.next_state_parts = {}
        self._n_pending = self.size()

    def add(self, *args: Any, **kwargs: Any) -> None:
        super().add(*args, **kwargs)
        self._n_pending = min(self._n_pending + 1, self.buffer_size)

    def _flat(self, array: np.ndarray, rows: np.ndarray) -> th.Tensor:
        """Rows of a stored array flattened over the envs, as a tensor."""
        return self.to_torch(array[rows].reshape(len(rows) * self.n_envs, *array.shape[2:]))

    @th.no_grad()
    def update_cache(self) -> None:
        """Evaluate the cached values of every row added since the last call (no-op without functions)."""
        if self._n_pending == 0 or (self._base_value_fn is None and self._next_state_parts_fn is None):
            return
        rows = (self.pos - self._n_pending + np.arange(self._n_pending)) % self.buffer_size
        per_chunk = max(1, self.CHUNK // self.n_envs)
        for start in range(0, len(rows), per_chunk):
            chunk = rows[start : start + per_chunk]
            if self._base_value_fn is not None:
                values = self._base_value_fn(self._flat(self.observations, chunk), self._flat(self.actions, chunk))
                self.base_values[chunk] = values.reshape(len(chunk), self.n_envs).cpu().numpy()
            if self._next_state_parts_fn is not None:
                for name, part in self._next_state_parts_fn(self._flat(self.next_observations, chunk)).items():
                    part = part.reshape(len(chunk), self.n_envs, *part.shape[1:]).cpu().numpy()
                    self._part_array(name, part, int(chunk.max()) + 1)[chunk] = part
        self._n_pending = 0

    def _part_array(self, name: str, part: np.ndarray, rows: int) -> np.ndarray:
        """The stored array of part ``name``, grown (by doubling, up to ``buffer_size``) to hold
        at least ``rows`` rows: its memory follows the transitions stored, not the buffer size."""
        array = self.next_state_parts.get(name)
        if array is None or len(array) < rows:
            capacity = min(self.buffer_size, max(rows, 1024, 2 * (0 if array is None else len(array))))
            grown = np.zeros((capacity, *part.shape[1:]), dtype=np.float32)
            if array is not None:
                grown[: len(array)] = array
            self.next_state_parts[name] = array = grown
        return array

    def _any_pending(self, rows: np.ndarray) -> bool:
        """Whether any of ``rows`` was added since the cache was last filled."""
        return bool(((self.pos - 1 - rows) % self.buffer_size < self._n_pending).any())

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> BaseValueReplayBufferSamples:  # type: ignore[override]
        # The cache is filled only when a sample needs a row it lacks: the new rows then go
        # through in one batch, instead of one forward per env step.
        if self._n_pending and self._any_pending(batch_inds):
            self.update_cache()
        # SB3's ReplayBuffer._get_samples (same random draw), plus the cached values.
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        if self.optimize_memory_usage:
            next_obs = self._normalize_obs(self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :], env)
        else:
            next_obs = self._normalize_obs(self.next_observations[batch_inds, env_indices, :], env)
        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            next_obs,
            # Only dones that are not due to timeouts.
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
        )
        # Every array here is a fresh copy (fancy indexing): the tensors may share its memory.
        base_values = None
        if self._base_value_fn is not None:
            base_values = self.to_torch(self.base_values[batch_inds, env_indices].reshape(-1, 1), copy=False)
        next_state_parts = None
        if self._next_state_parts_fn is not None:
            parts = self.next_state_parts.items()
            next_state_parts = {name: self.to_torch(part[batch_inds, env_indices], copy=False) for name, part in parts}
        return BaseValueReplayBufferSamples(
            *(self.to_torch(array, copy=False) for array in data), base_values=base_values, next_state_parts=next_state_parts
        )

    def constructor_kwargs(self) -> dict[str, Any]:
        """The arguments beyond SB3's that rebuild this buffer (for ReLA's ``.npz`` replay-buffer files)."""
        return {"cache_next_state_parts": self.cache_next_state_parts}
