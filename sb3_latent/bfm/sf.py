"""Universal successor features on a learned feature map: what HILP and PSM share.

Both methods learn a feature map phi: S -> R^d with their own unsupervised loss, then the
successor features psi(s, a, z) = E[sum_t gamma^t phi(s_{t+1}) | s, a, pi_z] of the policies
pi_z(s) = argmax_a psi(s, a, z)^T z (paper Section 2, eq. (3); Borsa et al. 2019), and infer a
task by least squares of the reward on phi. The classes here implement everything but the
feature loss: a model (phi, twin psi, actor) and a trainer whose subclasses only add
:meth:`SFTrainer.feature_losses` (with its random draws, :meth:`SFTrainer.feature_noise`) and
the goal latents of their prior.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
from typing import ClassVar

import torch

from sb3_latent.bfm.base import TensorLike, check_config_values
from sb3_latent.bfm.buffer import TransitionBatch
from sb3_latent.bfm.nn import (
    ActorNetwork,
    FeatureNetwork,
    ForwardNetwork,
    SoftUpdate,
    prior_latents,
    smoothed_target_action,
)
from sb3_latent.bfm.trainer import BaseTrainer
from sb3_latent.bfm.two_tower import TwoTowerBFM


@dataclasses.dataclass
class SFConfig:
    """Hyperparameters shared by the successor-feature BFMs (HILP, PSM).

    :param z_dim: latent and feature dimension d.
    :param hidden_dim: hidden width of psi and the actor (paper: 1024).
    :param embedding_dim: output width of the psi/actor input towers (paper: 512).
    :param feature_hidden_dim: hidden width of the feature network phi.
    :param feature_layers: hidden layers of phi (paper: 2).
    :param discount: gamma of the successor features.
    :param batch_size: transitions per update.
    :param lr_sf: Adam learning rate of psi.
    :param lr_features: Adam learning rate of phi.
    :param lr_actor: Adam learning rate of the actor.
    :param tau: Polyak rate of psi's target (paper: EMA 0.99, i.e. tau 0.01).
    :param feature_tau: Polyak rate of the feature-learning targets.
    :param goal_prob: share of training latents replaced by goal latents of the method's prior.
    :param actor_noise: std of TD3's target-policy smoothing noise (and of ``act(deterministic=False)``).
    :param actor_noise_clip: clip of that noise.
    :param weight_ema: decay of the exponential moving average of the weights kept as the
        exported model (0 exports the raw weights).
    :param feature_steps: updates of a features-only phase before psi and the actor start.
    :param joint_features: keep training phi alongside psi after that phase (HILP) instead of
        freezing it (PSM).
    :param reward_ridge: ridge of the reward regression, relative to the mean eigenvalue of
        the feature covariance (keeps the solve well posed for near-collinear features).
    """

    z_dim: int = 50
    hidden_dim: int = 256
    embedding_dim: int = 256
    feature_hidden_dim: int = 256
    feature_layers: int = 2
    discount: float = 0.99
    batch_size: int = 256
    lr_sf: float = 1e-3
    lr_features: float = 1e-3
    lr_actor: float = 1e-3
    tau: float = 0.01
    feature_tau: float = 0.01
    goal_prob: float = 0.5
    actor_noise: float = 0.2
    actor_noise_clip: float = 0.3
    weight_ema: float = 0.999
    feature_steps: int = 0
    joint_features: bool = True
    reward_ridge: float = 1e-5

    PRESETS: ClassVar[tuple[str, ...]] = ("cpu", "paper")

    def __post_init__(self) -> None:
        check_config_values(self)


class SFModel(TwoTowerBFM):
    """A frozen successor-feature BFM: the feature map phi, twin successor features psi and the
    actor pi(s, z) (paper appendix: psi has FB's F architecture, the actor FB's policy one).

    ``successor_features`` is the mean of psi's twin heads; ``features`` is phi;
    ``reward_weights`` is the least-squares w_r = E[phi phi^T]^{-1} E[phi r] of paper Section 2.
    """

    config_class: ClassVar[type[SFConfig]]
    #: Project phi onto the sqrt(d) sphere (PSM's l2 normalisation) or keep it free (HILP).
    normalize_features: ClassVar[bool]

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        config: SFConfig | None = None,
        domain: str | None = None,
        preset: str | None = None,
    ):
        config = config or self.config_class()
        super().__init__(obs_dim, action_dim, config, domain=domain, preset=preset)
        self.feature_net = FeatureNetwork(
            obs_dim, config.z_dim, config.feature_hidden_dim, config.feature_layers, normalize=self.normalize_features
        )
        self.sf_net = ForwardNetwork(obs_dim, action_dim, config.z_dim, config.hidden_dim, config.embedding_dim)
        self.actor = ActorNetwork(obs_dim, action_dim, config.z_dim, config.hidden_dim, config.embedding_dim)

    @property
    def successor_network(self) -> ForwardNetwork:
        return self.sf_net

    def features(self, obs: TensorLike) -> torch.Tensor:
        return self.feature_net(self._obs(obs))

    def reward_weights(self, next_obs: TensorLike, reward: TensorLike) -> torch.Tensor:
        # Solved in float64: the covariance of learned features is often badly conditioned.
        phi = self.features(next_obs).double()
        reward = self._rewards(reward, len(phi)).double()
        cov = phi.T @ phi / len(phi)
        ridge = self.config.reward_ridge * cov.diagonal().mean().clamp_min(1e-12)
        cov = cov + ridge * torch.eye(self.z_dim, dtype=cov.dtype, device=cov.device)
        return torch.linalg.solve(cov, phi.T @ reward / len(phi)).float()


class SFTrainer(BaseTrainer):
    """Feature learning, successor features and the TD3 actor.

    One :meth:`update` is, depending on the phase (``feature_steps``, ``joint_features``), a
    step of the subclass's :meth:`feature_losses` and/or the successor-feature step: the
    Q-loss on psi and the actor step that maximises min_k psi_k(s, pi(s, z), z)^T z.

    The "Q-loss" of the paper's Table 4 is TD on the scalar Q_k = psi_k(s, a, z)^T z rather
    than on the vector psi: with y = phi(s')^T z + gamma min_k psi'_k(s', a', z)^T z (a' the
    smoothed target action of pi_z), it minimises sum_k E[(psi_k(s, a, z)^T z - y)^2], the
    Bellman equation of eq. (3) projected on z. It trains exactly what is used downstream:
    the values psi^T w_r are taken along w_r, which is parallel to the policy's z_r.

    As in :class:`~sb3_latent.bfm.fb.FBTrainer`, every random draw is made up front from the
    trainer's generator, so the loss functions can go through ``torch.compile``.

    :param model: the model to train (in place).
    :param seed: seed of the trainer's generator.
    :param compile: run the loss computations through ``torch.compile``.
    """

    model: SFModel

    def __init__(self, model: SFModel, seed: int = 0, compile: bool = False, precision: str = "fp32") -> None:
        super().__init__(model, seed, compile, precision)
        config = model.config
        self.target_sf = copy.deepcopy(model.sf_net).requires_grad_(False)
        self.target_features = copy.deepcopy(model.feature_net).requires_grad_(False)
        self.feature_optimizer = torch.optim.Adam(self.feature_param_groups(), **self.adam_kwargs())
        self.sf_optimizer = torch.optim.Adam(model.sf_net.parameters(), lr=config.lr_sf, **self.adam_kwargs())
        self.actor_optimizer = torch.optim.Adam(model.actor.parameters(), lr=config.lr_actor, **self.adam_kwargs())
        self._feature_losses = self.maybe_compile(self.feature_losses)
        self._sf_loss = self.maybe_compile(self._sf_loss_eager)
        self._actor_loss = self.maybe_compile(self._actor_loss_eager)
        self._feature_soft_update = SoftUpdate(*self.feature_targets())
        self._sf_soft_update = SoftUpdate((self.target_sf, model.sf_net))

    # -- what a feature-learning method provides ---------------------------------------------
    def feature_param_groups(self) -> list[dict]:
        """Parameter groups of the feature optimiser (extended by methods with extra networks)."""
        return [{"params": self.model.feature_net.parameters(), "lr": self.model.config.lr_features}]

    def feature_targets(self) -> list[tuple[torch.nn.Module, torch.nn.Module]]:
        """(target, online) pairs moved by ``feature_tau`` after each feature step."""
        return [(self.target_features, self.model.feature_net)]

    @abc.abstractmethod
    def feature_noise(self, n: int) -> dict[str, torch.Tensor]:
        """The random draws of one feature step for a batch of ``n``, from the trainer's generator."""

    @abc.abstractmethod
    def feature_losses(self, batch: TransitionBatch, **noise: torch.Tensor) -> dict[str, torch.Tensor]:
        """The method's feature-learning losses on a batch, given :meth:`feature_noise`; the
        entry ``"loss"`` is minimised, the others are logged."""

    @abc.abstractmethod
    def goal_latents(self, batch: TransitionBatch, next_features: torch.Tensor, goal_rows: torch.Tensor) -> torch.Tensor:
        """Unprojected latents of the method's goal prior, goals g = ``next_obs[goal_rows]``.

        :param next_features: phi(s') of the batch (detached).
        """

    # -- BaseTrainer -----------------------------------------------------------------------
    def target_modules(self) -> dict[str, torch.nn.Module]:
        return {"target_sf": self.target_sf, "target_features": self.target_features}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {
            "feature_optimizer": self.feature_optimizer,
            "sf_optimizer": self.sf_optimizer,
            "actor_optimizer": self.actor_optimizer,
        }

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        config = self.model.config
        in_feature_phase = self.num_updates < config.feature_steps
        logs: dict[str, float] = {}
        if in_feature_phase or config.joint_features:
            losses = self._feature_losses(batch, **self.feature_noise(len(batch.obs)))
            if not self.step_if_finite(self.feature_optimizer, losses["loss"], "feature_loss"):
                return self.skip_update()
            self._feature_soft_update(config.feature_tau)
            logs.update({name: value.item() for name, value in losses.items() if name != "loss"})
        if not in_feature_phase:
            sf_logs = self._sf_step(batch)
            if sf_logs is None and not logs:  # the successor-feature step was the update's only one
                return self.skip_update()
            logs.update(sf_logs or {})
        self.after_update()
        return logs

    def _sf_loss_eager(
        self,
        batch: TransitionBatch,
        z_prior: torch.Tensor,
        goal_rows: torch.Tensor,
        use_goal: torch.Tensor,
        target_noise: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        model, config = self.model, self.model.config
        with torch.no_grad():
            next_features = model.feature_net(batch.next_obs)
            # The z prior: sphere-Gaussian latents, a goal_prob share replaced by goal latents.
            z = prior_latents(use_goal, self.goal_latents(batch, next_features, goal_rows), z_prior)
            next_action = smoothed_target_action(
                model.actor(batch.next_obs, z), target_noise, config.actor_noise, config.actor_noise_clip
            )
            next_q = (self.target_sf(batch.next_obs, next_action, z) * z).sum(-1).min(0).values
            target_q = (next_features * z).sum(-1) + config.discount * batch.discount * next_q
        q = (model.sf_net(batch.obs, batch.action, z) * z).sum(-1)  # [2, n]
        return (q - target_q).pow(2).mean(-1).sum(), z

    def _actor_loss_eager(self, obs: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = (self.model.sf_net(obs, self.model.actor(obs, z), z) * z).sum(-1).min(0).values
        return -q.mean(), q.mean()

    def _sf_step(self, batch: TransitionBatch) -> dict[str, float] | None:
        """The successor-feature and actor steps; ``None`` if the Q-loss was not finite (then
        neither psi nor the actor moved)."""
        model, config = self.model, self.model.config
        sf_loss, z = self._sf_loss(batch, **self.latent_draws(len(batch.obs)))
        if not self.step_if_finite(self.sf_optimizer, sf_loss, "sf_loss"):
            return None

        # Actor step on the freshly updated psi, whose weight gradients are switched off.
        model.sf_net.requires_grad_(False)
        actor_loss, q = self._actor_loss(batch.obs, z)
        self.step_if_finite(self.actor_optimizer, actor_loss, "actor_loss")
        model.sf_net.requires_grad_(True)

        self._sf_soft_update(config.tau)
        return {"sf_loss": sf_loss.item(), "actor_loss": actor_loss.item(), "q": q.item()}
