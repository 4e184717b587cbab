"""Reward-free explorers, selected by name, and the env wrapper that records their episodes.

Every explorer drives a Gymnasium env for a number of steps and ignores its reward:

- ``random``: uniform random actions;
- ``hold``: a random action (uniform over the box by default) held for a random number of
  steps; cheap and, on the pointmass maze, reaching every room;
- ``rnd``: an SB3 :class:`~stable_baselines3.TD3` agent maximising a random network
  distillation intrinsic reward (:mod:`sb3_latent.data.rnd`), learning while it explores.

Wrap the env in :class:`EpisodeRecorder` to receive each finished episode in ExoRL layout.
"""

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise

from sb3_latent.data.exorl import Episode
from sb3_latent.data.rnd import RNDConfig, RNDReplayBuffer

__all__ = [
    "EXPLORERS",
    "EpisodeRecorder",
    "Explorer",
    "HoldConfig",
    "HoldExplorer",
    "RNDExplorer",
    "RNDExplorerConfig",
    "RandomExplorer",
    "make_explorer",
]


class EpisodeRecorder(gym.Wrapper):
    """
    Record every episode, with the physics state of each step, and hand it over when it ends.

    The recorded episode is in ExoRL layout (:class:`~sb3_latent.data.exorl.Episode`): row 0
    holds the reset observation and state with a zero action, zero reward and discount 1;
    row ``t`` the observation, action, reward and state after step ``t``, with discount 0 on
    termination and 1 otherwise (truncation keeps 1). An episode cut short by a reset before
    it ended is dropped, and counted in :attr:`dropped_steps`.

    :param env: an env whose ``unwrapped.get_state()`` returns the physics state
    :param on_episode: called with each finished episode
    """

    def __init__(self, env: gym.Env, on_episode: Callable[[Episode], None]) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"EpisodeRecorder needs a Box action space, got {env.action_space}")
        self.on_episode = on_episode
        self.dropped_steps = 0
        self._rows: list[tuple[np.ndarray, np.ndarray, float, float, np.ndarray]] | None = None

    def _state(self) -> np.ndarray:
        return np.asarray(self.env.unwrapped.get_state(), dtype=np.float64).copy()  # type: ignore[attr-defined]

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        if self._rows is not None:
            self.dropped_steps += len(self._rows) - 1
        obs, info = self.env.reset(**kwargs)
        zero_action = np.zeros(self.action_space.shape, dtype=np.float32)
        self._rows = [(np.array(obs, dtype=np.float32), zero_action, 0.0, 1.0, self._state())]
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._rows is None:
            raise RuntimeError("EpisodeRecorder.step() called before reset()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        discount = 0.0 if terminated else 1.0
        row = (np.array(obs, dtype=np.float32), np.array(action, dtype=np.float32), float(reward), discount, self._state())
        self._rows.append(row)
        if terminated or truncated:
            observation, actions, rewards, discounts, physics = zip(*self._rows, strict=False)
            self._rows = None
            self.on_episode(
                Episode(
                    observation=np.stack(observation),
                    action=np.stack(actions),
                    reward=np.asarray(rewards, dtype=np.float32),
                    discount=np.asarray(discounts, dtype=np.float32),
                    physics=np.stack(physics),
                )
            )
        return obs, reward, terminated, truncated, info


class Explorer(ABC):
    """
    A reward-free explorer driving one env.

    :param env: the env to explore (Box action space)
    :param seed: seed of the explorer's randomness and of the env's first reset
    """

    def __init__(self, env: gym.Env, seed: int | None = None) -> None:
        if not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"{type(self).__name__} needs a Box action space, got {env.action_space}")
        self.env = env
        self.seed = seed

    @abstractmethod
    def explore(self, total_steps: int) -> None:
        """
        Run the env for ``total_steps`` steps, resetting it whenever an episode ends.

        :param total_steps: number of env steps
        """


class _ActionExplorer(Explorer):
    """An explorer that picks each action itself, without learning."""

    def __init__(self, env: gym.Env, seed: int | None = None) -> None:
        super().__init__(env, seed)
        self.rng = np.random.default_rng(seed)
        self._needs_reset = True
        self._reset_seed = seed

    @abstractmethod
    def act(self, obs: np.ndarray) -> np.ndarray:
        """
        :param obs: the current observation
        :return: the next action, inside the action space
        """

    def new_episode(self) -> None:
        """Called after each reset, before the episode's first action."""

    def explore(self, total_steps: int) -> None:
        for _ in range(total_steps):
            if self._needs_reset:
                obs, _ = self.env.reset(seed=self._reset_seed)
                self._reset_seed = None
                self._needs_reset = False
                self.new_episode()
            obs, _, terminated, truncated, _ = self.env.step(self.act(obs))
            self._needs_reset = terminated or truncated


class RandomExplorer(_ActionExplorer):
    """Uniform random actions over the action box."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        space = self.env.action_space
        return self.rng.uniform(space.low, space.high).astype(space.dtype)  # type: ignore[attr-defined]


@dataclass
class HoldConfig:
    """
    Settings of the ``hold`` explorer.

    :param min_steps: shortest hold, in steps
    :param max_steps: longest hold, in steps (holds are uniform on ``[min_steps, max_steps]``)
    :param bang_bang: draw each action component from the box's bounds (its corners) instead
        of uniformly over the box (coverage of each: ``benchmarks/results/coverage.md``)
    """

    min_steps: int = 10
    max_steps: int = 300
    bang_bang: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(f"HoldConfig needs 1 <= min_steps <= max_steps, got {self.min_steps}, {self.max_steps}")


class HoldExplorer(_ActionExplorer):
    """
    A random action held for a random number of steps, then another; a new one at each reset.

    :param env: the env to explore
    :param seed: seed of the explorer's randomness and of the env's first reset
    :param config: hold lengths and action distribution
    """

    def __init__(self, env: gym.Env, seed: int | None = None, config: HoldConfig | None = None) -> None:
        super().__init__(env, seed)
        self.config = config or HoldConfig()
        self._action: np.ndarray | None = None
        self._steps_left = 0

    def new_episode(self) -> None:
        self._steps_left = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._steps_left == 0:
            space = self.env.action_space
            if self.config.bang_bang:
                action = np.where(self.rng.random(space.shape) < 0.5, space.low, space.high)  # type: ignore[attr-defined]
            else:
                action = self.rng.uniform(space.low, space.high)  # type: ignore[attr-defined]
            self._action = action.astype(space.dtype)
            self._steps_left = int(self.rng.integers(self.config.min_steps, self.config.max_steps + 1))
        self._steps_left -= 1
        return self._action  # type: ignore[return-value]


@dataclass
class RNDExplorerConfig:
    """
    Settings of the ``rnd`` explorer: an SB3 TD3 agent on the RND intrinsic reward.

    With a vectorised env of ``n`` copies (:func:`~sb3_latent.data.collect.collect` with
    ``n_envs``), ``train_freq`` counts steps of the whole batch, i.e. ``n`` transitions each:
    ``gradient_steps / (n * train_freq)`` updates per transition.

    :param net_arch: hidden layer widths of TD3's actor and critics
    :param learning_rate: TD3 learning rate
    :param buffer_size: replay buffer capacity, in transitions
    :param learning_starts: uniform random steps before the agent starts learning
    :param batch_size: minibatch size of TD3 and of the RND predictor
    :param gamma: discount of the intrinsic return
    :param train_freq: env steps between updates (2, as URLB's agents: twice the speed of 1)
    :param gradient_steps: gradient steps per update
    :param action_noise: standard deviation of the Gaussian exploration noise (action units)
    :param rnd: the random network distillation settings
    """

    net_arch: tuple[int, ...] = (64, 64)
    learning_rate: float = 1e-3
    buffer_size: int = 1_000_000
    learning_starts: int = 1000
    batch_size: int = 256
    gamma: float = 0.99
    train_freq: int = 2
    gradient_steps: int = 1
    action_noise: float = 0.2
    rnd: RNDConfig = field(default_factory=RNDConfig)


class RNDExplorer(Explorer):
    """
    An SB3 TD3 agent that explores by maximising the RND intrinsic reward, learning online.

    The env's reward is ignored: :class:`~sb3_latent.data.rnd.RNDReplayBuffer` replaces it in
    every sampled batch. The agent (:attr:`model`) keeps learning across calls to ``explore``.

    :param env: the env to explore
    :param seed: seed of TD3 (SB3 seeds numpy, torch and the env with it)
    :param config: TD3 and RND settings
    :param device: torch device
    """

    def __init__(
        self,
        env: gym.Env,
        seed: int | None = None,
        config: RNDExplorerConfig | None = None,
        device: str = "cpu",
    ) -> None:
        super().__init__(env, seed)
        self.config = config or RNDExplorerConfig()
        action_dim = env.action_space.shape[0]  # type: ignore[index]
        noise_scale = self.config.action_noise * (env.action_space.high - env.action_space.low) / 2  # type: ignore[attr-defined]
        self.model = TD3(
            "MlpPolicy",
            env,
            learning_rate=self.config.learning_rate,
            buffer_size=self.config.buffer_size,
            learning_starts=self.config.learning_starts,
            batch_size=self.config.batch_size,
            gamma=self.config.gamma,
            train_freq=self.config.train_freq,
            gradient_steps=self.config.gradient_steps,
            action_noise=NormalActionNoise(np.zeros(action_dim), noise_scale),
            replay_buffer_class=RNDReplayBuffer,
            replay_buffer_kwargs={"rnd_config": self.config.rnd},
            policy_kwargs={"net_arch": list(self.config.net_arch)},
            seed=seed,
            device=device,
        )

    def explore(self, total_steps: int) -> None:
        self.model.learn(total_timesteps=total_steps, reset_num_timesteps=False)


EXPLORERS: dict[str, type[Explorer]] = {
    "random": RandomExplorer,
    "hold": HoldExplorer,
    "rnd": RNDExplorer,
}


def make_explorer(name: str, env: gym.Env, seed: int | None = None, **kwargs: Any) -> Explorer:
    """
    Build an explorer by name.

    :param name: one of :data:`EXPLORERS` (``random``, ``hold``, ``rnd``)
    :param env: the env to explore
    :param seed: the explorer's seed
    :param kwargs: passed to the explorer's class (e.g. ``config=HoldConfig(...)``)
    :return: the explorer
    """
    if name not in EXPLORERS:
        raise ValueError(f"Unknown explorer {name!r}; choose one of {sorted(EXPLORERS)}")
    return EXPLORERS[name](env, seed=seed, **kwargs)
