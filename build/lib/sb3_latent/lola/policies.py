"""LoLA's policy: a Gaussian over the latent space of a BFM, independent of the observation."""

from __future__ import annotations

import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_latent.bfm.nn import project_to_sphere

#: The largest ``|log sigma|`` taken: sigma from 2e-9 to 5e8 (exp(100) is inf in float32, every sample non-finite).
MAX_ABS_LOG_STD = 20.0


class LatentGaussianPolicy(BasePolicy):
    """pi_{mu, sigma} = N(mu, diag(sigma^2)) over raw latents z (paper Section 3.2).

    The Gaussian is defined on the raw vector; a sample is projected onto the sqrt(d) sphere
    before it drives pi_z. Actions are latents in the :class:`~sb3_latent.latent_env.BFMLatentEnv`
    action box: ``project(z) / sqrt(d)`` (unit norm, so inside [-1, 1]^d and mapped back to
    ``project(z)`` by the env). The BFM is not part of the policy (nor of its ``state_dict``):
    the policy holds only ``mu`` and ``log_std``.

    :param observation_space: the latent env's observation space (ignored by the policy).
    :param action_space: the latent env's action space, ``Box(-1, 1, (d,))``.
    :param lr_schedule: learning rate schedule (its value at progress 1 sets the initial rate).
    :param log_std_init: initial log sigma, the same for every dimension.
    :param learn_std: whether log sigma is trained alongside mu (paper appendix) or fixed (Section 3.2).
    :param optimizer_class: the optimizer of mu (and log sigma), e.g. ``th.optim.Adam`` or ``th.optim.SGD``.
    :param optimizer_kwargs: extra optimizer arguments.
    :param normalize_images: SB3's flag, kept so that :meth:`save` / :meth:`load` of the policy
        alone round-trip (the observations here are never images).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        log_std_init: float = math.log(0.5),
        learn_std: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"LatentGaussianPolicy needs a 1-d Box action space (a latent env's), got {action_space}")
        if not isinstance(log_std_init, int | float) or not abs(log_std_init) <= MAX_ABS_LOG_STD:  # refuses NaN too
            raise ValueError(
                f"LatentGaussianPolicy: log_std_init={log_std_init!r}: expected a number in "
                f"[-{MAX_ABS_LOG_STD:g}, {MAX_ABS_LOG_STD:g}] (sigma = exp(log_std_init))"
            )
        self.log_std_init = log_std_init
        self.learn_std = learn_std
        self.z_dim = action_space.shape[0]
        # Set by the algorithm (z_r, or a random latent); until then the origin.
        self.mu = nn.Parameter(th.zeros(self.z_dim))
        self.log_std = nn.Parameter(th.full((self.z_dim,), float(log_std_init)), requires_grad=learn_std)
        parameters = [self.mu, self.log_std] if learn_std else [self.mu]
        self.optimizer = self.optimizer_class(parameters, lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            log_std_init=self.log_std_init,
            learn_std=self.learn_std,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,  # not needed to load the policy alone
        )
        return data

    @property
    def std(self) -> th.Tensor:
        """sigma, shape ``[d]``."""
        return self.log_std.exp()

    @th.no_grad()
    def set_mean(self, z: th.Tensor) -> None:
        """Set mu to ``z`` projected onto the sqrt(d) sphere."""
        self.mu.copy_(project_to_sphere(th.as_tensor(z, dtype=th.float32, device=self.device).reshape(self.z_dim)))

    @th.no_grad()
    def sample_latents(self, *shape: int) -> th.Tensor:
        """Raw latents z ~ N(mu, sigma^2), shape ``[*shape, d]`` (not projected)."""
        return self.mu + self.std * th.randn(*shape, self.z_dim, device=self.device)

    def to_action(self, z: th.Tensor) -> th.Tensor:
        """Latents as latent-env actions: ``project(z) / sqrt(d)``."""
        return project_to_sphere(z) / math.sqrt(self.z_dim)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """mu (deterministic) or a sample, as an action, once per observation of the batch."""
        n = len(observation)
        z = self.mu.expand(n, -1) if deterministic else self.sample_latents(n)
        return self.to_action(z)
