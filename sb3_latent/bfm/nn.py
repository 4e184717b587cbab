"""Network blocks shared by the BFMs.

Every "twin" network (FB's two F heads, the successor-feature critics of HILP and PSM) is an
ensemble whose members are evaluated with one batched matmul (:class:`EnsembleLinear`), so a
pair of heads costs one kernel call instead of two.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


def project_to_sphere(x: torch.Tensor) -> torch.Tensor:
    """Map vectors onto the sphere of radius sqrt(d) (the BFM latent space)."""
    return math.sqrt(x.shape[-1]) * F.normalize(x, dim=-1)


def prior_latents(use_goal: torch.Tensor, goal_latents: torch.Tensor, z_prior: torch.Tensor) -> torch.Tensor:
    """The training latents of a BFM's actor and successor measure: the projected goal latent
    where ``use_goal``, else the projected sphere-Gaussian draw (the z prior of paper Section 2).

    :param use_goal: ``[n, 1]`` bools
    :param goal_latents: ``[n, d]`` unprojected goal latents (FB: B(g); HILP: phi(g) - phi(s))
    :param z_prior: ``[n, d]`` standard Gaussian draws
    :return: ``[n, d]`` on the sqrt(d) sphere
    """
    return torch.where(use_goal, project_to_sphere(goal_latents), project_to_sphere(z_prior))


def smoothed_target_action(action: torch.Tensor, noise: torch.Tensor, std: float, clip: float) -> torch.Tensor:
    """TD3's target-policy smoothing: ``action`` plus ``std`` times the standard Gaussian ``noise``,
    the noise clipped to [-clip, clip] and the sum to the action box [-1, 1]."""
    return (action + (noise * std).clamp(-clip, clip)).clamp(-1.0, 1.0)


#: The norm below which a latent has no direction to project onto the sphere (``F.normalize``'s eps).
MIN_LATENT_NORM = 1e-12


def check_latents(z: torch.Tensor, name: str = "z") -> torch.Tensor:
    """
    Refuse latents that :func:`project_to_sphere` cannot map to a point of the sphere: a
    non-finite entry, or a norm below :data:`MIN_LATENT_NORM` (the zero vector would run
    ``pi_0``, off the sphere).

    :param z: ``[d]`` or ``[n, d]``
    :param name: what to call it in the error
    :return: ``z``
    """
    rows = z.reshape(-1, z.shape[-1])
    bad = ~torch.isfinite(rows).all(dim=-1)
    if bad.any():
        raise ValueError(f"{name} holds non-finite entries (row(s) {torch.nonzero(bad).flatten().tolist()})")
    small = rows.norm(dim=-1) < MIN_LATENT_NORM
    if small.any():
        raise ValueError(
            f"{name} has norm below {MIN_LATENT_NORM:g} (row(s) {torch.nonzero(small).flatten().tolist()}): "
            "no direction to project onto the latent sphere"
        )
    return z


def project_to_cap(z: torch.Tensor, center: torch.Tensor, min_cos: float) -> torch.Tensor:
    """The point of the sqrt(d) sphere closest to ``z`` whose cosine similarity to ``center`` is
    at least ``min_cos``: ``z`` projected onto the sphere if it is inside that cap, else the
    cap's boundary point on the great circle through ``center`` and ``z``.

    :param z: ``[d]`` (any norm).
    :param center: ``[d]`` the cap's centre (any norm).
    :param min_cos: the smallest cosine allowed, in [-1, 1].
    :return: ``[d]`` on the sqrt(d) sphere.
    """
    direction, center = F.normalize(z, dim=-1), F.normalize(center, dim=-1)
    cos = torch.dot(direction, center)
    if cos >= min_cos:
        return project_to_sphere(direction)
    # The unit vector orthogonal to the centre in the plane of (centre, z).
    tangent = F.normalize(direction - cos * center, dim=-1)
    return project_to_sphere(min_cos * center + math.sqrt(1.0 - min_cos**2) * tangent)


class EnsembleLinear(nn.Module):
    """``n`` independent linear layers applied to ``[n, batch, in]`` (or broadcast ``[batch, in]``) inputs."""

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        # Same initialisation as nn.Linear, member by member.
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.expand(self.weight.shape[0], *x.shape)
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """Layer norm with separate affine parameters per ensemble member."""

    def __init__(self, n: int, features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, features))
        self.bias = nn.Parameter(torch.zeros(n, 1, features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # One layer_norm per member, with its affine parameters applied inside the kernel: less
        # memory traffic than normalising all members at once and then scaling and shifting in
        # two more passes (measured faster, forward and backward, at the cpu presets' sizes).
        features = x.shape[-1:]
        members = zip(x, self.weight, self.bias, strict=True)
        return torch.stack([F.layer_norm(member, features, weight[0], bias[0]) for member, weight, bias in members])


def _input_block(n: int | None, in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    """The paper's first block: linear -> layer norm -> tanh (standardises the raw inputs) ->
    linear -> ReLU."""
    if n is None:
        return nn.Sequential(
            nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh(), nn.Linear(hidden_dim, out_dim), nn.ReLU()
        )
    return nn.Sequential(
        EnsembleLinear(n, in_dim, hidden_dim),
        EnsembleLayerNorm(n, hidden_dim),
        nn.Tanh(),
        EnsembleLinear(n, hidden_dim, out_dim),
        nn.ReLU(),
    )


class ForwardNetwork(nn.Module):
    """Twin two-tower map ``(s, a, z) -> R^d`` (FB's F; HILP/PSM's successor features psi).

    Paper appendix, "FB architecture": ``(s, a)`` and ``(s, z)`` are embedded separately by one
    hidden layer each, concatenated, and passed through a head with one hidden layer.
    The output has shape ``[num_heads, batch, d]``.
    """

    def __init__(
        self, obs_dim: int, action_dim: int, z_dim: int, hidden_dim: int, embedding_dim: int, num_heads: int = 2
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.embed_sa = _input_block(num_heads, obs_dim + action_dim, hidden_dim, embedding_dim)
        self.embed_sz = _input_block(num_heads, obs_dim + z_dim, hidden_dim, embedding_dim)
        self.head = nn.Sequential(
            EnsembleLinear(num_heads, 2 * embedding_dim, hidden_dim), nn.ReLU(), EnsembleLinear(num_heads, hidden_dim, z_dim)
        )

    def forward(self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.head(self.embed(obs, action, z))

    def value(self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor, reward_weights: torch.Tensor) -> torch.Tensor:
        """``forward(obs, action, z) @ reward_weights``, shape ``[num_heads, batch, 1]``, with the
        output layer contracted with ``reward_weights`` first (:meth:`value_output`)."""
        hidden = self.head[1](self.head[0](self.embed(obs, action, z)))
        return self.value_output(hidden, reward_weights)

    def embed(self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The two towers' embeddings side by side, the head's input: ``[num_heads, batch, 2 * embedding]``."""
        sa = self.embed_sa(torch.cat([obs, action], dim=-1))
        sz = self.embed_sz(torch.cat([obs, project_to_sphere(z)], dim=-1))
        return torch.cat([sa, sz], dim=-1)

    def value_output(self, hidden: torch.Tensor, reward_weights: torch.Tensor) -> torch.Tensor:
        """The output layer applied to the head's ``hidden`` activations, followed by the dot
        product with ``w``: (h W + b)^T w = h (W w) + b^T w.
        The same number (up to rounding) as ``head[2](hidden) @ w``, but the [hidden, d] matmul
        becomes a [hidden, 1] one, forward and backward (ReLA's base critic, LoLA's bootstrap)."""
        last = self.head[2]
        w = reward_weights.reshape(-1, 1)
        return torch.baddbmm(last.bias @ w, hidden, last.weight @ w)


class ActorNetwork(nn.Module):
    """Latent-conditioned deterministic policy ``pi(s, z) in [-1, 1]^A`` (paper appendix, policy network)."""

    def __init__(self, obs_dim: int, action_dim: int, z_dim: int, hidden_dim: int, embedding_dim: int) -> None:
        super().__init__()
        self.embed_s = _input_block(None, obs_dim, hidden_dim, embedding_dim)
        self.embed_sz = _input_block(None, obs_dim + z_dim, hidden_dim, embedding_dim)
        self.head = nn.Sequential(nn.Linear(2 * embedding_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, action_dim))

    def forward(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        z = project_to_sphere(z)
        h = torch.cat([self.embed_s(obs), self.embed_sz(torch.cat([obs, z], dim=-1))], dim=-1)
        return torch.tanh(self.head(h))


class FeatureNetwork(nn.Module):
    """State embedding ``s -> R^d`` with hidden layers of ``hidden_dim`` (FB's B, HILP's and PSM's phi).

    :param normalize: project the output onto the sqrt(d) sphere (FB's "l2" B normalisation).
    """

    def __init__(self, obs_dim: int, out_dim: int, hidden_dim: int, num_layers: int = 2, normalize: bool = True) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Linear(obs_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh()]
        for _ in range(num_layers - 1):
            layers += [nn.Linear(hidden_dim, hidden_dim), nn.ReLU()]
        layers.append(nn.Linear(hidden_dim, out_dim))
        self.net = nn.Sequential(*layers)
        self.normalize = normalize

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(obs)
        return project_to_sphere(out) if self.normalize else out


class SoftUpdate:
    """Polyak averaging ``target <- (1 - tau) target + tau source`` of module pairs, in one fused
    call. The parameter lists are gathered once (``parameters()`` walks the module tree at every
    call); the parameters themselves are updated in place by training, Polyak averaging and
    ``load_state_dict``, so the lists stay valid.

    :param pairs: ``(target, source)`` modules with the same architecture.
    """

    def __init__(self, *pairs: tuple[nn.Module, nn.Module]) -> None:
        self.targets = [p for target, _ in pairs for p in target.parameters()]
        self.sources = [p for _, source in pairs for p in source.parameters()]

    def __call__(self, tau: float) -> None:
        with torch.no_grad():
            torch._foreach_lerp_(self.targets, self.sources, tau)
