"""Hilbert foundation policies (HILP, Park et al. 2024): the frozen model and its trainer.

Features phi: S -> R^d are learned so that V(s, g) = -||phi(s) - phi(g)|| is the optimal
goal-conditioned value of reaching g from s (temporal distance in a Hilbert space), then the
successor features of phi and their policies as in :mod:`sb3_latent.bfm.sf`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from sb3_latent.bfm.buffer import OfflineReplay, TransitionBatch
from sb3_latent.bfm.checkpoint import register_bfm
from sb3_latent.bfm.sf import SFConfig, SFModel, SFTrainer


@dataclasses.dataclass
class HILPConfig(SFConfig):
    """HILP hyperparameters; :meth:`preset` gives the paper's Table 4 values or the cpu ones.
    Fields beyond :class:`~sb3_latent.bfm.sf.SFConfig`:

    :param expectile: expectile of the value loss (paper: 0.5, a plain squared loss; above 0.5
        it approaches the optimal rather than the data policy's goal-reaching value).
    :param feature_discount: discount of the goal-conditioned value (paper: 0.98).
    :param future_goal_prob: probability that a transition's goal is a later state of its own
        trajectory, ``k >= 1`` steps on with ``k`` geometric in ``feature_discount`` (Park et al.
        2024: 0.625).
    :param next_goal_prob: probability that the goal is the transition's own next state; the
        other goals (Park et al.: 0.375) are next states of random transitions of the batch.
    """

    feature_tau: float = 0.005
    expectile: float = 0.5
    feature_discount: float = 0.98
    future_goal_prob: float = 0.625
    next_goal_prob: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.future_goal_prob + self.next_goal_prob > 1:
            raise ValueError(
                f"HILPConfig: future_goal_prob {self.future_goal_prob} + next_goal_prob {self.next_goal_prob} > 1: "
                "the rest is the share of random goals"
            )

    @classmethod
    def preset(cls, name: str, domain: str | None = None, **overrides: Any) -> HILPConfig:
        """``cpu``: the small model that trains on 2 cores; ``paper``: Table 4 for ``domain``."""
        if name == "cpu":
            config = cls()
        elif name == "paper":
            pointmass = domain == "pointmass_maze"
            config = cls(
                z_dim=100 if pointmass else 50,
                hidden_dim=1024,
                embedding_dim=512,
                feature_hidden_dim=1024,
                discount=0.99 if pointmass else 0.98,
                batch_size=1024,
                lr_sf=1e-4,
                lr_features=1e-5 if domain == "walker" else 1e-4,
                lr_actor=1e-4,
                tau=0.01,
                feature_tau=0.005,
                weight_ema=0.0,
            )
        else:
            raise ValueError(f"unknown HILP preset {name!r}, expected one of {cls.PRESETS}")
        return dataclasses.replace(config, **overrides)


@register_bfm
class HILPModel(SFModel):
    """The frozen HILP model: Hilbert features phi (not normalised: their distances are the
    temporal distances), twin successor features psi of phi, and the actor pi(s, z)."""

    kind = "hilp"
    config_class = HILPConfig
    normalize_features = False


def hilbert_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """||x - y|| along the last axis, floored at 1e-3 so that its gradient stays finite at x = y."""
    return (x - y).pow(2).sum(-1).clamp_min(1e-6).sqrt()


def expectile_loss(diff: torch.Tensor, advantage: torch.Tensor, expectile: float) -> torch.Tensor:
    """IQL's asymmetric squared loss |tau - 1(advantage < 0)| diff^2 (Kostrikov et al. 2022)."""
    weight = torch.where(advantage < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


class HILPTrainer(SFTrainer):
    """HILP's feature loss on top of the shared successor-feature trainer.

    Features and successor features train together on every update (HILP's joint schedule);
    the goal prior of the latents is HILP's own: z = project(phi(g) - phi(s)), the direction
    that leads from s towards g in feature space.
    """

    model: HILPModel

    def sample(self, replay: OfflineReplay) -> TransitionBatch:
        """A batch with a later state of each transition's trajectory (its future goal)."""
        config = self.model.config
        future_discount = config.feature_discount if config.future_goal_prob > 0 else None
        return replay.sample(config.batch_size, self.generator, future_discount=future_discount)

    def feature_noise(self, n: int) -> dict[str, torch.Tensor]:
        g, device = self.generator, self.generator.device
        return {
            "goal_rows": torch.randint(n, (n,), generator=g, device=device),
            "goal_draw": torch.rand(n, 1, generator=g, device=device),
        }

    def feature_losses(
        self, batch: TransitionBatch, goal_rows: torch.Tensor, goal_draw: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The Hilbert-representation value loss of Park et al. (2024), IQL-style:

        E[ l^tau( -1(s != g) + gamma_f 1(s != g) Vbar(s', g) - V(s, g) ) ] with
        V(s, g) = -||phi(s) - phi(g)||, Vbar the same with the target phi (EMA), and the
        expectile weight |tau - 1(A < 0)| set by the target advantage
        A = -1(s != g) + gamma_f Vbar(s', g) - Vbar(s, g).

        Goals, as the reference samples them: with probability ``future_goal_prob`` a later
        state of the transition's own trajectory (``batch.future_obs``, geometric in the feature
        discount: the distances along the data's own paths), with ``next_goal_prob`` its next
        state s', else the next state of a random transition of the batch (``goal_rows``:
        distances between unrelated states, by bootstrapping through Vbar(s', g)). Goals equal to
        s are not drawn: V(s, s) = 0 holds by construction, so they would carry no gradient.
        """
        config = self.model.config
        n = len(batch.obs)
        goal = batch.next_obs[goal_rows]
        if config.next_goal_prob > 0:
            goal = torch.where(goal_draw < config.future_goal_prob + config.next_goal_prob, batch.next_obs, goal)
        if config.future_goal_prob > 0:
            if batch.future_obs is None:
                raise ValueError("HILP's future-state goals need a batch from HILPTrainer.sample (the episodes' order)")
            goal = torch.where(goal_draw < config.future_goal_prob, batch.future_obs, goal)
        not_reached = (batch.obs != goal).any(-1).float()
        with torch.no_grad():
            target_obs, target_next, target_goal = self.target_features(torch.cat([batch.obs, batch.next_obs, goal])).split(n)
            target = -not_reached * (
                1.0 + config.feature_discount * batch.discount * hilbert_distance(target_next, target_goal)
            )
            advantage = target + hilbert_distance(target_obs, target_goal)
        phi_obs, phi_goal = self.model.feature_net(torch.cat([batch.obs, goal])).split(n)
        value = -hilbert_distance(phi_obs, phi_goal)
        loss = expectile_loss(target - value, advantage, config.expectile)
        return {"loss": loss, "hilp_value_loss": loss.detach(), "hilp_value": value.detach().mean()}

    def goal_latents(self, batch: TransitionBatch, next_features: torch.Tensor, goal_rows: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return next_features[goal_rows] - self.model.feature_net(batch.obs)
