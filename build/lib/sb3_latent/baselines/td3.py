"""The action-space and latent-space TD3 baselines of paper Table 1 / Table 5.

- :class:`TD3Init` -- TD3 (I): SB3's TD3 whose actor starts as pi_{z_r} (a copy of the BFM
  actor, z_r fixed as an input buffer, every weight trainable), critic from scratch (2x1024).
- :class:`TD3WarmStart` -- TD3-warm-start (I), i.e. WSRL: TD3 (I) whose first 5000 steps are
  collected by the frozen zero-shot policy before any update.
- :class:`ReLAa` -- ReLA-a: ReLA's critic (frozen psi^T w_r + residual), the actor's weights
  trained instead of z.
- :class:`TD3WarmStartResidual` -- TD3-warm-start (I, R): ReLA-a with the 5000-step warm start.
- :class:`TD3Z` and :func:`make_td3_z` -- TD3-z: SB3's TD3 on the latent env (actor and critic
  from scratch), saved and loaded without pickles.

Like :class:`~sb3_latent.rela.ReLA`, all act on the task env with env actions (the replay
buffer holds executed env actions), take ``bfm`` the same way and save without the BFM's weights.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_latent.arguments import check_argument_types
from sb3_latent.baselines.policies import ZeroShotTD3Policy
from sb3_latent.bfm.base import BaseBFM
from sb3_latent.common.adaptation import BFMAdaptationMixin, BFMArg, CheckedTD3Mixin, split_env
from sb3_latent.common.policies import SCRATCH_CRITIC_ARCH
from sb3_latent.rela import ReLA

#: The paper's warm start length (appendix, "Hyperparameters").
PAPER_WARM_START_STEPS = 5000


class TD3Init(BFMAdaptationMixin, TD3):
    """TD3 (I): SB3's TD3 (its ``train()`` unchanged, target actor included) whose actor and
    target actor start as the zero-shot policy pi_{z_r} with all weights trainable; the critic
    (2x1024 by default, ``policy_kwargs={"net_arch": ...}``) is trained from scratch.

    :param policy: ``"BFMPolicy"`` (:class:`~sb3_latent.baselines.policies.ZeroShotTD3Policy`).
    :param env: task env / id / VecEnv, or a BFMLatentEnv / latent id (its task env is used).
    :param bfm: the frozen BFM (model, checkpoint folder, shipped model's name, or None for the
        latent env's or the default shipped one).
    :param warm_start_steps: steps collected by the frozen initial policy before any update
        (WSRL); replaces SB3's uniform-random ``learning_starts``.
    :param z_init: ``"zero_shot"`` (I: z = z_r) or ``"random"`` (the BFM actor at a random latent).
    :param gamma: discount; default the BFM's.
    :param kwargs: the other arguments of :class:`~stable_baselines3.TD3` (``learning_rate``
        defaults to the paper's 1e-4), except ``learning_starts``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"BFMPolicy": ZeroShotTD3Policy}
    policy: ZeroShotTD3Policy
    default_warm_start_steps: ClassVar[int] = 0

    def __init__(
        self,
        policy: str | type[ZeroShotTD3Policy],
        env: GymEnv | str | None,
        bfm: BFMArg = None,
        learning_rate: float | Schedule = 1e-4,
        warm_start_steps: int | None = None,
        gamma: float | None = None,
        action_noise: ActionNoise | None = None,
        z_init: str = "zero_shot",
        policy_kwargs: dict[str, Any] | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ):
        if "learning_starts" in kwargs:
            raise TypeError(
                "learning_starts is replaced by warm_start_steps (collected by the zero-shot policy, not uniformly)"
            )
        warm_start_steps = self.default_warm_start_steps if warm_start_steps is None else warm_start_steps
        # The TD3 arguments a YAML file or -params most often sets (SB3 checks none of their types).
        ints = {
            name: kwargs[name] for name in ("buffer_size", "batch_size", "gradient_steps", "policy_delay") if name in kwargs
        }
        check_argument_types(type(self).__name__, ints=ints)
        env, _, latent = split_env(env)
        self._prepare(env if _init_setup_model else None, bfm, latent, z_init, warm_start_steps)
        if gamma is None and isinstance(self.bfm, BaseBFM):
            gamma = float(self.bfm.config.discount)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            learning_starts=warm_start_steps,
            gamma=gamma,  # type: ignore[arg-type]  (None only while loading: the saved value replaces it)
            action_noise=action_noise,
            policy_kwargs={"net_arch": list(SCRATCH_CRITIC_ARCH), **(policy_kwargs or {})},
            _init_setup_model=_init_setup_model,
            **kwargs,
        )

    def _init_policy(self, bfm: BaseBFM, z_r: th.Tensor, w_r: th.Tensor, z_init: th.Tensor) -> None:
        self.policy.init_adaptation(bfm, z_r, z_init)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        super().train(gradient_steps, batch_size)
        self._record_adaptation()


class TD3WarmStart(TD3Init):
    """TD3-warm-start (I), i.e. WSRL: :class:`TD3Init` with ``warm_start_steps=5000`` by default."""

    default_warm_start_steps: ClassVar[int] = PAPER_WARM_START_STEPS


class ReLAa(ReLA):
    """ReLA-a: :class:`~sb3_latent.rela.ReLA` with ``adapt="actor"``: the residual critic of
    ReLA, and the actor step trains all weights of a copy of the BFM actor (search space "a")
    instead of z. ``residual_critic=False`` / ``z_init="random"`` give its no-R / no-I rows."""

    def __init__(self, policy: str | type[BasePolicy], env: GymEnv | str | None, adapt: str = "actor", **kwargs: Any):
        if adapt != "actor":
            raise ValueError(f"ReLAa adapts the actor's weights (adapt='actor'), got adapt={adapt!r}: use ReLA for adapt='z'")
        super().__init__(policy, env, adapt=adapt, **kwargs)


class TD3WarmStartResidual(ReLAa):
    """TD3-warm-start (I, R): ReLA-a (actor weights + residual critic) with a 5000-step warm start
    by default. The targets use the current actor (ReLA's Algorithm 1), not a target actor."""

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str | None,
        warm_start_steps: int = PAPER_WARM_START_STEPS,
        **kwargs: Any,
    ):
        super().__init__(policy, env, warm_start_steps=warm_start_steps, **kwargs)


class TD3Z(CheckedTD3Mixin, TD3):
    """TD3-z: SB3's TD3, unchanged, on a latent env; its zip and replay buffer hold no pickle
    (:mod:`sb3_latent.serialization`), so a downloaded TD3-z model loads without running code,
    and its hyperparameters are checked as ReLA's (:class:`~sb3_latent.common.adaptation.CheckedTD3Mixin`)."""


def make_td3_z(
    env: GymEnv | str, learning_rate: float = 1e-4, policy_kwargs: dict[str, Any] | None = None, **kwargs: Any
) -> TD3Z:
    """TD3-z: plain SB3 TD3 searching the latent space through the latent env (paper Section 4.3).

    Actor and critic are SB3 MLPs from scratch (2x1024, paper appendix), i.e. no zero-shot
    init and no residual critic; the actor's output, in Box(-1, 1, (d,)), is the latent that
    the env maps onto the sphere and runs pi_z with. Equivalent to
    ``TD3Z("MlpPolicy", "sb3_latent/<domain>-<task>-latent-v0", policy_kwargs={"net_arch": [1024, 1024]})``.

    :param env: a BFMLatentEnv or a latent id ``sb3_latent/<domain>-<task>-latent-v0``.
    :param learning_rate: Adam learning rate (paper: 1e-4).
    :param policy_kwargs: TD3 policy kwargs (default ``net_arch=[1024, 1024]``).
    :param kwargs: the other arguments of :class:`~stable_baselines3.TD3`.
    """
    if isinstance(env, str) and not env.endswith("-latent-v0"):
        raise ValueError(f"TD3-z runs on a latent env: expected an id 'sb3_latent/<domain>-<task>-latent-v0', got {env!r}")
    return TD3Z(
        "MlpPolicy",
        env,
        learning_rate=learning_rate,
        policy_kwargs={"net_arch": list(SCRATCH_CRITIC_ARCH), **(policy_kwargs or {})},
        **kwargs,
    )
