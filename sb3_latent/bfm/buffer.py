"""Offline transitions on the training device, sampled with one gather per batch."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class TransitionBatch(NamedTuple):
    """A batch of ``(s, a, s', discount)`` transitions as float32 tensors; ``future_obs``, where
    asked for (:meth:`OfflineReplay.sample`), is a later state of each transition's trajectory."""

    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor
    discount: torch.Tensor
    future_obs: torch.Tensor | None = None


class OfflineReplay:
    """Reward-free transitions for pretraining, packed into one ``[N, 2 obs + action + 1]`` tensor
    so that a batch is a single ``index_select`` (keeps the sampler off the update's hot path).

    :param steps_left: for each row, the transitions after it in its episode (rows of an episode
        consecutive, as :func:`~sb3_latent.data.exorl.load_transitions` gives them); needed for
        future-state goals (``sample(..., future_discount=...)``)
    """

    def __init__(
        self,
        observation: np.ndarray,
        action: np.ndarray,
        next_observation: np.ndarray,
        discount: np.ndarray,
        device: str | torch.device = "cpu",
        steps_left: np.ndarray | None = None,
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
        self.steps_left = None
        if steps_left is not None:
            steps_left = np.asarray(steps_left)
            rows = np.arange(len(steps_left))
            if steps_left.shape != (len(observation),) or (steps_left < 0).any() or (rows + steps_left >= len(rows)).any():
                raise ValueError(
                    f"steps_left must hold, for each of the {len(observation)} rows, the transitions after it in its "
                    "episode (>= 0, within the rows)"
                )
            self.steps_left = torch.as_tensor(steps_left, dtype=torch.int64, device=device)

    def __len__(self) -> int:
        return len(self.data)

    def sample(
        self, batch_size: int, generator: torch.Generator | None = None, future_discount: float | None = None
    ) -> TransitionBatch:
        """``batch_size`` transitions drawn uniformly.

        :param future_discount: also draw, for each transition, a later state of its trajectory:
            the next state of the transition ``k - 1`` rows on, ``k >= 1`` geometric with success
            probability ``1 - future_discount`` and cut at the episode's end (HILP's goals, Park et
            al. 2024: ``k = 1`` is the transition's own next state)
        """
        device = self.data.device
        rows = torch.randint(len(self.data), (batch_size,), generator=generator, device=device)
        batch = self.data.index_select(0, rows)
        o, a = self.obs_dim, self.action_dim
        future_obs = None
        if future_discount is not None:
            if self.steps_left is None:
                raise ValueError("future-state goals need the episodes' order: build the replay with steps_left")
            offset = torch.empty(batch_size, device=device).geometric_(1.0 - future_discount, generator=generator)
            ahead = torch.minimum(offset.long() - 1, self.steps_left[rows])
            future_obs = self.data[rows + ahead, o + a : 2 * o + a]
        return TransitionBatch(batch[:, :o], batch[:, o : o + a], batch[:, o + a : 2 * o + a], batch[:, -1], future_obs)
