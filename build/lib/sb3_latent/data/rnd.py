"""Random network distillation (RND) as an intrinsic reward for SB3 off-policy algorithms.

A fixed, randomly initialised target network embeds observations; a predictor network is
trained online to match it. The prediction error is high on rarely seen observations, and is
used as a reward-free intrinsic reward (Burda et al., 2019).

The cleanest place for it in SB3 is the replay buffer: :class:`RNDReplayBuffer` replaces the
stored rewards of every sampled batch by the current intrinsic reward of its next
observations, and trains the predictor on that batch (one predictor step per gradient step of
the agent). Rewards are therefore never stale, and the environment's reward is ignored. Use
it with any SB3 off-policy algorithm::

    TD3("MlpPolicy", env, replay_buffer_class=RNDReplayBuffer,
        replay_buffer_kwargs={"rnd_config": RNDConfig()})
"""

from dataclasses import dataclass

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

__all__ = ["RND", "RNDConfig", "RNDReplayBuffer"]


@dataclass
class RNDConfig:
    """
    Random network distillation settings.

    :param net_arch: hidden layer widths of the target and predictor networks
    :param features: width of the embedding the predictor learns to match
    :param learning_rate: Adam learning rate of the predictor
    :param obs_clip: normalised observations are clipped to ``[-obs_clip, obs_clip]``
    """

    net_arch: tuple[int, ...] = (64, 64)
    features: int = 32
    learning_rate: float = 1e-4
    obs_clip: float = 5.0


def _mlp(input_dim: int, net_arch: tuple[int, ...], output_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in net_arch:
        layers += [nn.Linear(input_dim, width), nn.ReLU()]
        input_dim = width
    layers.append(nn.Linear(input_dim, output_dim))
    return nn.Sequential(*layers)


class RND(nn.Module):
    """
    A target/predictor pair whose prediction error is an intrinsic reward.

    Observations are normalised by their running mean and standard deviation; rewards are
    divided by the running standard deviation of the prediction error.

    :param obs_dim: observation width
    :param config: RND settings
    :param device: torch device
    """

    def __init__(self, obs_dim: int, config: RNDConfig, device: th.device | str = "cpu") -> None:
        super().__init__()
        self.config = config
        self.target = _mlp(obs_dim, config.net_arch, config.features).to(device)
        self.target.requires_grad_(False)
        self.predictor = _mlp(obs_dim, config.net_arch, config.features).to(device)
        self.optimizer = th.optim.Adam(self.predictor.parameters(), lr=config.learning_rate)
        self.obs_rms = RunningMeanStd(shape=(obs_dim,))
        self.error_rms = RunningMeanStd()

    def _normalize(self, obs: th.Tensor) -> th.Tensor:
        mean = th.as_tensor(self.obs_rms.mean, dtype=obs.dtype, device=obs.device)
        std = th.as_tensor(np.sqrt(self.obs_rms.var + 1e-8), dtype=obs.dtype, device=obs.device)
        return ((obs - mean) / std).clamp(-self.config.obs_clip, self.config.obs_clip)

    def prediction_error(self, obs: th.Tensor) -> th.Tensor:
        """
        :param obs: observations, ``(batch, obs_dim)``
        :return: the squared prediction error per observation, ``(batch,)`` (differentiable)
        """
        normalized = self._normalize(obs)
        return (self.predictor(normalized) - self.target(normalized)).pow(2).mean(dim=-1)

    def reward_and_update(self, obs: th.Tensor) -> th.Tensor:
        """
        Score a batch, then train the predictor on it once.

        :param obs: observations, ``(batch, obs_dim)``
        :return: normalised intrinsic rewards from before the update, ``(batch, 1)``
        """
        self.obs_rms.update(obs.detach().cpu().numpy())
        error = self.prediction_error(obs)
        self.optimizer.zero_grad()
        error.mean().backward()
        self.optimizer.step()
        error = error.detach()
        self.error_rms.update(error.cpu().numpy())
        return (error / float(np.sqrt(self.error_rms.var + 1e-8))).unsqueeze(1)


class RNDReplayBuffer(ReplayBuffer):
    """
    A replay buffer whose sampled rewards are RND intrinsic rewards of the next observations.

    Every call to ``sample`` also trains the RND predictor once on the sampled batch.
    Takes the arguments of :class:`stable_baselines3.common.buffers.ReplayBuffer`, plus:

    :param rnd_config: RND settings; default :class:`RNDConfig`
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        rnd_config: RNDConfig | None = None,
    ) -> None:
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
        )
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"RNDReplayBuffer needs a flat Box observation space, got {observation_space}")
        self.rnd = RND(observation_space.shape[0], rnd_config or RNDConfig(), device=self.device)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        samples = super()._get_samples(batch_inds, env)
        return samples._replace(rewards=self.rnd.reward_and_update(samples.next_observations))
