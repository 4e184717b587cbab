"""Forward-backward representations (FB): the frozen model and its trainer.

F(s, a, z)^T B(s') rho(ds') approximates the successor measure M^{pi_z}(ds' | s, a), with
pi_z(s) = argmax_a F(s, a, z)^T z (paper Section 2, eq. for FB; Touati & Ollivier 2021).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, ClassVar

import torch

from sb3_latent.bfm.base import TensorLike, check_config_values
from sb3_latent.bfm.buffer import TransitionBatch
from sb3_latent.bfm.checkpoint import register_bfm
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
class FBConfig:
    """FB hyperparameters; :meth:`preset` gives the paper's Table 4 values or the cpu ones.

    :param z_dim: latent dimension d.
    :param hidden_dim: hidden width of F and the actor (paper: 1024).
    :param embedding_dim: output width of the F/actor input towers (paper: 512).
    :param backward_hidden_dim: hidden width of B (paper: 256).
    :param backward_layers: hidden layers of B (paper: 2).
    :param discount: gamma of the successor measure.
    :param batch_size: transitions per update.
    :param lr_forward: Adam learning rate of F.
    :param lr_backward: Adam learning rate of B.
    :param lr_actor: Adam learning rate of the actor.
    :param tau: target-network Polyak rate (paper: EMA 0.99, i.e. tau 0.01).
    :param ortho_coef: weight of B's orthonormality loss.
    :param goal_prob: share of training latents replaced by B of goal states.
    :param target_pessimism: how the twin target heads combine in the TD target of F^T B:
        mean_k M'_k - target_pessimism * |M'_1 - M'_2| / 2, i.e. 1 is their minimum (TD3's
        clipped double-Q) and 0 their mean. The minimum, taken entry by entry of the n x n
        measure at every TD step, compounds into an underestimate of the far-away measure.
    :param actor_pessimism: the same combination of the twin heads' Q = F_k^T z in the actor
        loss: 1 maximises their minimum, 0 their mean (the reference FB implementation uses 0.5).
    :param actor_noise: std of TD3's target-policy smoothing noise (and of ``act(deterministic=False)``).
    :param actor_noise_clip: clip of that noise.
    :param weight_ema: decay of the exponential moving average of the weights kept as the
        exported model (0 exports the raw weights).
    """

    z_dim: int = 50
    hidden_dim: int = 256
    embedding_dim: int = 256
    backward_hidden_dim: int = 256
    backward_layers: int = 2
    discount: float = 0.99
    batch_size: int = 256
    lr_forward: float = 1e-3
    lr_backward: float = 1e-3
    lr_actor: float = 1e-3
    tau: float = 0.01
    ortho_coef: float = 1.0
    goal_prob: float = 0.5
    target_pessimism: float = 1.0
    actor_pessimism: float = 1.0
    actor_noise: float = 0.2
    actor_noise_clip: float = 0.3
    weight_ema: float = 0.999

    PRESETS: ClassVar[tuple[str, ...]] = ("cpu", "paper")

    def __post_init__(self) -> None:
        check_config_values(self)

    @classmethod
    def preset(cls, name: str, domain: str | None = None, **overrides: Any) -> FBConfig:
        """``cpu``: the small model that trains on 2 cores; ``paper``: Table 4 for ``domain``."""
        if name == "cpu":
            config = cls()
        elif name == "paper":
            pointmass = domain == "pointmass_maze"
            config = cls(
                z_dim=100 if domain in ("pointmass_maze", "walker") else 50,
                hidden_dim=1024,
                embedding_dim=512,
                backward_hidden_dim=256,
                discount=0.99 if pointmass else 0.98,
                batch_size=1024,
                lr_forward=1e-4,
                lr_backward=1e-6 if pointmass else 1e-4,
                lr_actor=1e-6 if pointmass else 1e-4,
                tau=0.01,
                weight_ema=0.0,
            )
        else:
            raise ValueError(f"unknown FB preset {name!r}, expected one of {cls.PRESETS}")
        return dataclasses.replace(config, **overrides)


@register_bfm
class FBModel(TwoTowerBFM):
    """The frozen FB model: F (twin heads), B and the actor pi(s, z).

    For the shared BFM contract: ``successor_features`` is F (mean of the twin heads);
    ``features`` is the whitened B, phi(s) = Cov(B)^{-1} B(s) over the inference buffer (paper
    Section 2), so that phi(s)^T w_r regresses r with w_r = E[r(s') B(s')].
    """

    kind = "fb"
    config_class = FBConfig

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        config: FBConfig | None = None,
        domain: str | None = None,
        preset: str | None = None,
    ):
        config = config or FBConfig()
        super().__init__(obs_dim, action_dim, config, domain=domain, preset=preset)
        self.forward_net = ForwardNetwork(obs_dim, action_dim, config.z_dim, config.hidden_dim, config.embedding_dim)
        self.backward_net = FeatureNetwork(obs_dim, config.z_dim, config.backward_hidden_dim, config.backward_layers)
        self.actor = ActorNetwork(obs_dim, action_dim, config.z_dim, config.hidden_dim, config.embedding_dim)
        self.register_buffer("backward_cov_inv", torch.eye(config.z_dim))

    @property
    def successor_network(self) -> ForwardNetwork:
        return self.forward_net

    def features(self, obs: TensorLike) -> torch.Tensor:
        return self.backward_net(self._obs(obs)) @ self.backward_cov_inv

    def reward_weights(self, next_obs: TensorLike, reward: TensorLike) -> torch.Tensor:
        backward = self.backward_net(self._obs(next_obs, "next_obs"))
        return (self._rewards(reward, len(backward)).reshape(-1, 1) * backward).mean(0)

    @torch.no_grad()
    def update_whitening(self, next_obs: TensorLike) -> None:
        """Recompute Cov(B)^{-1} over ``next_obs`` (the inference buffer's states)."""
        backward = self.backward_net(self._as_tensor(next_obs))
        cov = backward.T @ backward / len(backward)
        self.backward_cov_inv.copy_(torch.linalg.pinv(cov, hermitian=True))


def fb_loss_terms(
    forward: torch.Tensor, backward: torch.Tensor, target_m: torch.Tensor, discount: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The FB temporal-difference loss, split in its two terms (Touati & Ollivier 2021).

    With M_k = F_k(s_i, a_i, z_i)^T B(s'_j) for each head k and the (detached) target
    ``target_m``, the gamma-free combination of the target heads F'_k(s'_i, pi(s'_i), z_i)^T B'(s'_j)
    (their minimum, or mean: ``FBConfig.target_pessimism``), the loss is
    0.5 E_{i != j}[(M_k - discount_i target_m)^2] - E_i[M_k,ii - discount_i target_m,ii],
    summed over heads: other transitions' next states s'_j serve as samples of rho, and the
    diagonal pairs each (s, a) with its own s'. Its minimiser is F^T B rho = M^{pi_z}.

    M_k itself is never formed. With T = discount * target_m, the square sum over all pairs is
    sum_ij (M_ij - T_ij)^2 = <F^T F, B^T B> - 2 <F, T B> + ||T||^2 (d x d Gram matrices and
    one [n, n] x [n, d] product, shared by the heads), and the diagonal pairs are row-wise
    dot products. Same value and gradients as the n x n form, up to rounding, with about half
    its FLOPs and none of its passes over [heads, n, n] tensors. Rounding: the off-diagonal
    term is a difference of terms of the size of ||M||^2, so it keeps fewer digits than the
    n x n form when the TD residual is small against M; its logged value can then even come
    out slightly negative. ``tests/test_fb_tabular.py`` bounds the fp32 gradient error against
    float64 in that regime.

    :param forward: ``[heads, n, d]``.
    :param backward: ``[n, d]``.
    :param target_m: ``[n, n]``.
    :param discount: ``[n]``, gamma times the data's discount.
    :return: the off-diagonal and diagonal terms.
    """
    n = backward.shape[0]
    target = discount.reshape(-1, 1) * target_m
    # F^T F and B^T B are symmetric, so trace((F^T F)(B^T B)) is their elementwise product's sum.
    m_square = ((forward.transpose(-2, -1) @ forward) * (backward.T @ backward)).sum((-2, -1))
    cross = (forward * (target @ backward)).sum((-2, -1))
    diff_diag = (forward * backward).sum(-1) - target.diagonal()
    off_diagonal = (m_square - 2 * cross + target.pow(2).sum() - diff_diag.pow(2).sum(-1)) / (n * (n - 1))
    return 0.5 * off_diagonal.sum(), -diff_diag.mean(-1).sum()


def combine_twin_heads(heads: torch.Tensor, pessimism: float) -> torch.Tensor:
    """mean_k - pessimism * |head_1 - head_2| / 2 of twin heads ``[2, ...]``: their minimum for
    ``pessimism=1``, their mean for 0 (``FBConfig.target_pessimism`` and ``actor_pessimism``)."""
    if pessimism == 1:
        return torch.minimum(heads[0], heads[1])  # the same value in one pass instead of five
    combined = heads.mean(0)
    if pessimism:
        combined = combined - pessimism * (heads[0] - heads[1]).abs() / 2
    return combined


def orthonormality_loss(backward: torch.Tensor) -> torch.Tensor:
    """Half of ||E[B B^T] - I||^2 up to a constant, estimated on a batch: pushes B towards
    orthonormal features under rho. With C = B B^T (never formed): -mean_i C_ii plus half the
    mean of C_ij^2 over i != j, where sum_ij C_ij^2 = ||B^T B||^2 (a d x d Gram matrix) and
    C_ii = ||B_i||^2."""
    n = backward.shape[0]
    norms = backward.pow(2).sum(-1)
    off_diagonal = ((backward.T @ backward).pow(2).sum() - norms.pow(2).sum()) / (n * (n - 1))
    return -norms.mean() + 0.5 * off_diagonal


class FBTrainer(BaseTrainer):
    """Losses and optimisers of FB.

    One :meth:`update` is the FB step (TD loss on the off-diagonal of F^T B plus the diagonal
    term, and B's orthonormality loss) followed by the TD3-style actor step that maximises
    the twin heads' F_k(s, pi(s, z), z)^T z combined by ``actor_pessimism`` (default: their
    minimum). Forward passes are shared where the maths allows: B(s') of
    the batch gives both the measure and the goal latents; the twin heads run as one batched
    matmul; F's weight gradients are switched off during the actor step, so its backward only
    goes through F to the action.

    :param model: the model to train (in place).
    :param seed: seed of the trainer's generator.
    :param compile: run the two loss computations through ``torch.compile`` (costs about a
        minute of compilation first). The random draws stay outside the compiled functions.
    """

    model: FBModel

    def __init__(self, model: FBModel, seed: int = 0, compile: bool = False, precision: str = "fp32") -> None:
        super().__init__(model, seed, compile, precision)
        config = model.config
        self.target_forward = copy.deepcopy(model.forward_net).requires_grad_(False)
        self.target_backward = copy.deepcopy(model.backward_net).requires_grad_(False)
        self.fb_optimizer = torch.optim.Adam(
            [
                {"params": model.forward_net.parameters(), "lr": config.lr_forward},
                {"params": model.backward_net.parameters(), "lr": config.lr_backward},
            ],
            **self.adam_kwargs(),
        )
        self.actor_optimizer = torch.optim.Adam(model.actor.parameters(), lr=config.lr_actor, **self.adam_kwargs())
        self._fb_losses = self.maybe_compile(self._fb_losses_eager)
        self._actor_loss = self.maybe_compile(self._actor_loss_eager)
        self._soft_update = SoftUpdate((self.target_forward, model.forward_net), (self.target_backward, model.backward_net))

    def target_modules(self) -> dict[str, torch.nn.Module]:
        return {"target_forward": self.target_forward, "target_backward": self.target_backward}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"fb_optimizer": self.fb_optimizer, "actor_optimizer": self.actor_optimizer}

    def _fb_losses_eager(
        self,
        batch: TransitionBatch,
        z_prior: torch.Tensor,
        goal_rows: torch.Tensor,
        use_goal: torch.Tensor,
        target_noise: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        model, config = self.model, self.model.config
        backward = model.backward_net(batch.next_obs)  # [n, d], reused for the goal latents
        # The z prior: sphere-Gaussian latents, a goal_prob share replaced by B(g) of batch goals.
        z = prior_latents(use_goal, backward.detach()[goal_rows], z_prior)
        with torch.no_grad():
            next_action = smoothed_target_action(
                model.actor(batch.next_obs, z), target_noise, config.actor_noise, config.actor_noise_clip
            )
            target_forward = self.target_forward(batch.next_obs, next_action, z)  # [2, n, d]
            target_heads = torch.matmul(target_forward, self.target_backward(batch.next_obs).T)  # [2, n, n]
            target_m = combine_twin_heads(target_heads, config.target_pessimism)
        forward = model.forward_net(batch.obs, batch.action, z)  # [2, n, d]
        fb_offdiag, fb_diag = fb_loss_terms(forward, backward, target_m, config.discount * batch.discount)
        ortho_loss = orthonormality_loss(backward)
        fb_loss = fb_offdiag + fb_diag + config.ortho_coef * ortho_loss
        return fb_loss, fb_offdiag, fb_diag, ortho_loss, z

    def _actor_loss_eager(self, obs: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action = self.model.actor(obs, z)
        q = combine_twin_heads((self.model.forward_net(obs, action, z) * z).sum(-1), self.model.config.actor_pessimism)
        return -q.mean(), q.mean()

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        model, config = self.model, self.model.config
        fb_loss, fb_offdiag, fb_diag, ortho_loss, z = self._fb_losses(batch, **self.latent_draws(len(batch.obs)))
        if not self.step_if_finite(self.fb_optimizer, fb_loss, "fb_loss"):
            return self.skip_update()

        # Actor step on the freshly updated F (the order of the reference update).
        model.forward_net.requires_grad_(False)
        actor_loss, q = self._actor_loss(batch.obs, z.detach())
        self.step_if_finite(self.actor_optimizer, actor_loss, "actor_loss")
        model.forward_net.requires_grad_(True)

        self._soft_update(config.tau)
        self.after_update()
        return {
            "fb_loss": fb_loss.item(),
            "fb_offdiag": fb_offdiag.item(),
            "fb_diag": fb_diag.item(),
            "ortho_loss": ortho_loss.item(),
            "actor_loss": actor_loss.item(),
            "q": q.item(),
        }

    def export_model(self) -> FBModel:
        model = super().export_model()
        if model.inference_buffer is not None and self.loaded_from_export_at != self.num_updates:
            model.update_whitening(model.inference_buffer.next_observation)
        return model
