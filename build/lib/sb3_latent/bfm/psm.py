"""Proto successor measures (PSM, Agarwal et al. 2024): the frozen model and its trainer.

The successor measures of a codebook of random deterministic policies pi_u are fitted by one
affine decomposition M^{pi_u}(ds' | s, a) / rho(ds') ~= phi(s, a)^T varphi(s') w(u) + b(s, a, s')
(paper Section 2): the policy enters only through the weights w(u), so varphi spans the
successor measures of all of them. varphi is then frozen and used as the feature map of the
successor features and policies of :mod:`sb3_latent.bfm.sf`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import torch
from torch import nn

from sb3_latent.bfm.buffer import TransitionBatch
from sb3_latent.bfm.checkpoint import register_bfm
from sb3_latent.bfm.fb import fb_loss_terms, orthonormality_loss
from sb3_latent.bfm.nn import FeatureNetwork
from sb3_latent.bfm.sf import SFConfig, SFModel, SFTrainer


@dataclasses.dataclass
class PSMConfig(SFConfig):
    """PSM hyperparameters; :meth:`preset` gives the paper's Table 4 values or the cpu ones.
    Fields beyond :class:`~sb3_latent.bfm.sf.SFConfig`:

    :param codebook_size: number of random deterministic policies pi_u (paper: 2^16).
    :param basis_dim: length of the policy weights w(u), i.e. phi(s, a) is ``[z_dim, basis_dim]``.
    :param lr_basis: Adam learning rate of phi(s, a), the bias and the codebook weights w.
    :param ortho_coef: weight of varphi's orthonormality loss.
    """

    feature_steps: int = 10_000
    joint_features: bool = False
    codebook_size: int = 1024
    basis_dim: int = 50
    lr_basis: float = 1e-3
    ortho_coef: float = 1.0

    @classmethod
    def preset(cls, name: str, domain: str | None = None, **overrides: Any) -> PSMConfig:
        """``cpu``: the small model that trains on 2 cores; ``paper``: Table 4 for ``domain``."""
        if name == "cpu":
            config = cls()
        elif name == "paper":
            pointmass = domain == "pointmass_maze"
            z_dim = 100 if domain in ("pointmass_maze", "walker") else 50
            config = cls(
                z_dim=z_dim,
                basis_dim=z_dim,
                hidden_dim=1024,
                embedding_dim=512,
                feature_hidden_dim=256,
                discount=0.99 if pointmass else 0.98,
                batch_size=1024,
                lr_sf=1e-4,
                lr_basis=1e-4,
                lr_features=1e-6 if pointmass else 1e-4,
                lr_actor=1e-6 if pointmass else 1e-4,
                tau=0.01,
                feature_tau=0.01,
                codebook_size=2**16,
                feature_steps=400_000,
                weight_ema=0.0,
            )
        else:
            raise ValueError(f"unknown PSM preset {name!r}, expected one of {cls.PRESETS}")
        return dataclasses.replace(config, **overrides)


@register_bfm
class PSMModel(SFModel):
    """The frozen PSM model: the l2-normalised features varphi (Table 4, "B normalization"),
    twin successor features psi of varphi, and the actor pi(s, z)."""

    kind = "psm"
    config_class = PSMConfig
    normalize_features = True


_MASK32 = 0xFFFFFFFF


def _hash32(x: torch.Tensor) -> torch.Tensor:
    """An integer mixing function on 32-bit values held in int64 (xor-shift-multiply rounds,
    the multiplier below 2^31 so that no product overflows int64)."""
    x = x & _MASK32
    x = ((x >> 16) ^ x) * 0x45D9F3B & _MASK32
    x = ((x >> 16) ^ x) * 0x45D9F3B & _MASK32
    return (x >> 16) ^ x


def codebook_action(obs: torch.Tensor, seeds: torch.Tensor, action_dim: int) -> torch.Tensor:
    """The codebook policy pi_u(s) for each row's seed u: a random linear-tanh policy
    tanh(W_u s + c_u), deterministic in (s, u).

    The entries of W_u (scaled by 1/sqrt(obs_dim)) and c_u are uniform with unit variance,
    drawn by hashing (u, entry index), so no table of 2^16 policies is ever stored. A
    per-state uniform draw (PSM's tabular definition) would, on continuous states where no
    state repeats, make every pi_u behave like the same uniform random policy; a smooth
    random map of the state keeps the policies distinct and consistent across nearby states.

    :param obs: ``[n, obs_dim]``.
    :param seeds: ``[n]`` integer codebook indices.
    :return: actions in (-1, 1), ``[n, action_dim]``.
    """
    n, obs_dim = obs.shape
    entries = torch.arange(action_dim * (obs_dim + 1), device=obs.device)
    bits = _hash32(_hash32(seeds.long()).unsqueeze(-1) + entries)
    # The top 24 bits are exact in float32; centred and scaled to unit variance.
    params = ((bits >> 8).float() / 2**24 * 2.0 - 1.0) * math.sqrt(3.0)
    weight = params[:, : action_dim * obs_dim].view(n, action_dim, obs_dim) / math.sqrt(obs_dim)
    bias = params[:, action_dim * obs_dim :]
    return torch.tanh(torch.einsum("nao,no->na", weight, obs) + bias)


class AffineDecomposition(nn.Module):
    """F(s, a, u) = phi(s, a) w(u) + beta(s, a): the policy side of the decomposition.

    With varphi(s') on the other side, F^T varphi = phi(s, a)^T varphi(s') w(u) + b(s, a, s')
    where the bias b = beta(s, a)^T varphi(s') is factored through the same varphi, so that
    the whole decomposition stays one matmul over the batch of measure samples s'_j.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: PSMConfig) -> None:
        super().__init__()
        self.z_dim, self.basis_dim = config.z_dim, config.basis_dim
        self.basis_net = FeatureNetwork(
            obs_dim + action_dim, config.z_dim * (config.basis_dim + 1), config.hidden_dim, num_layers=2, normalize=False
        )
        self.policy_weights = nn.Embedding(config.codebook_size, config.basis_dim)

    def forward(self, obs: torch.Tensor, action: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
        out = self.basis_net(torch.cat([obs, action], dim=-1)).view(len(obs), self.z_dim, self.basis_dim + 1)
        basis, bias = out[..., :-1], out[..., -1]
        return torch.einsum("ndk,nk->nd", basis, self.policy_weights(seeds)) + bias


class PSMTrainer(SFTrainer):
    """PSM's feature-learning phase (``feature_steps`` updates) followed by successor features
    and the actor on the frozen varphi. The latents' goal prior is FB's: z = project(varphi(g)).
    """

    model: PSMModel

    def __init__(self, model: PSMModel, seed: int = 0, compile: bool = False, precision: str = "fp32") -> None:
        # Built before the base class, whose feature optimiser takes these parameters too.
        self.decomposition = AffineDecomposition(model.obs_dim, model.action_dim, model.config).to(model.device)
        self.target_decomposition = copy.deepcopy(self.decomposition).requires_grad_(False)
        super().__init__(model, seed, compile, precision)

    def feature_param_groups(self) -> list[dict]:
        return super().feature_param_groups() + [{"params": self.decomposition.parameters(), "lr": self.model.config.lr_basis}]

    def feature_targets(self) -> list[tuple[nn.Module, nn.Module]]:
        return super().feature_targets() + [(self.target_decomposition, self.decomposition)]

    def target_modules(self) -> dict[str, nn.Module]:
        return {**super().target_modules(), "target_decomposition": self.target_decomposition}

    def auxiliary_modules(self) -> dict[str, nn.Module]:
        return {"decomposition": self.decomposition}

    def feature_noise(self, n: int) -> dict[str, torch.Tensor]:
        return {
            "seeds": torch.randint(
                self.model.config.codebook_size, (n,), generator=self.generator, device=self.generator.device
            )
        }

    def feature_losses(self, batch: TransitionBatch, seeds: torch.Tensor) -> dict[str, torch.Tensor]:
        """FB's TD loss (:func:`~sb3_latent.bfm.fb.fb_loss_terms`) on the decomposition: for a
        codebook policy u_i per transition, M_ij = F(s_i, a_i, u_i)^T varphi(s'_j) is fitted to
        the measure's Bellman target gamma Fbar(s'_i, pi_{u_i}(s'_i), u_i)^T varphibar(s'_j)
        (targets by EMA) off the diagonal, and its diagonal pushed up, plus
        ``ortho_coef`` times varphi's orthonormality loss (Table 4). The codebook policies are
        evaluated, not improved, so a single head and no min are needed.
        """
        config = self.model.config
        varphi = self.model.feature_net(batch.next_obs)
        forward = self.decomposition(batch.obs, batch.action, seeds)
        with torch.no_grad():
            next_action = codebook_action(batch.next_obs, seeds, self.model.action_dim)
            target_forward = self.target_decomposition(batch.next_obs, next_action, seeds)
            target_m = target_forward @ self.target_features(batch.next_obs).T
        offdiag, diag = fb_loss_terms(forward.unsqueeze(0), varphi, target_m, config.discount * batch.discount)
        ortho = orthonormality_loss(varphi)
        loss = offdiag + diag + config.ortho_coef * ortho
        return {
            "loss": loss,
            "psm_loss": loss.detach(),
            "psm_offdiag": offdiag.detach(),
            "psm_diag": diag.detach(),
            "ortho_loss": ortho.detach(),
        }

    def goal_latents(self, batch: TransitionBatch, next_features: torch.Tensor, goal_rows: torch.Tensor) -> torch.Tensor:
        return next_features[goal_rows]
