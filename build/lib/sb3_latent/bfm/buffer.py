"""Offline transitions on the training device, sampled with one gather per batch."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class TransitionBatch(NamedTuple):
    """A batch of ``(s, a, s', discount)`` transitions as float32 tensors."""

    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor
    discount: torch.Tensor


class OfflineReplay:
    """Reward-free transitions for pretraining, packed into one ``[N, 2 obs + action + 1]`` tensor
    so that a batch is a single ``index_select`` (keeps the sampler off the update's hot path).
    """

    def __init__(
        self,
        observation: np.ndarray,
        action: np.ndarray,
        next_observation: np.ndarray,
        discount: np.ndarray,
        device: str | torch.device = "cpu",
    ) -> None:
        rows = {len(observation), len(action), len(next_observation), len(discount)}
        if len(rows) != 1:
            raise ValueError(
                f"transition arrays have different lengths: observation {len(observation)}, action {len(action)}, "
                f"next_observation {len(next_observation)}, discount {len(discount)}"
            )
        if len(observation) == 0:
            raise ValueError("no transitions to train on")
        self.obs_dim = observation.shape[1]
        self.action_dim = action.shape[1]
        packed = np.concatenate(
            [observation, action, next_observation, np.asarray(discount).reshape(-1, 1)], axis=1, dtype=np.float32
        )
        self.data = torch.as_tensor(packed, device=device)

    def __len__(self) -> int:
        return len(self.data)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TransitionBatch:
        rows = torch.randint(len(self.data), (batch_size,), generator=generator, device=self.data.device)
        batch = self.data.index_select(0, rows)
        o, a = self.obs_dim, self.action_dim
        return TransitionBatch(batch[:, :o], batch[:, o : o + a], batch[:, o + a : 2 * o + a], batch[:, -1])
