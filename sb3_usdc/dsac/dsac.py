"""Distributional Soft Actor-Critic (DSAC, Ma et al. 2020) on fixed quantiles: the paper's DSAC baseline and the
base class of USDC."""

from __future__ import annotations

import io
import pathlib
import warnings
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule
from stable_baselines3.sac import SAC

from sb3_usdc.common.buffers import BootstrapMasksMixin
from sb3_usdc.common.policies import QuantileEnsemblePolicy
from sb3_usdc.common.quantiles import masked_quantile_huber_loss
from sb3_usdc.common.utils import check_integer, check_range
from sb3_usdc.dsac.policies import AttentionPolicy, CnnPolicy, MlpPolicy, MultiInputPolicy
from sb3_usdc.safety.callbacks import check_filter_estimators

SelfDSAC = TypeVar("SelfDSAC", bound="DSAC")


def polyak_update(params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
    """
    SB3's ``polyak_update`` (``target = (1 - tau) * target + tau * param``) in two ``torch._foreach_*`` calls instead of
    two operations per tensor from Python: the same element-wise operations, the same numbers.

    :param params: parameters to use to update the target parameters
    :param target_params: parameters to update
    :param tau: the soft update coefficient, in [0, 1]
    """
    with th.no_grad():
        targets = [target.data for target in target_params]
        sources = [param.data for param in params]
        if len(targets) != len(sources):
            raise ValueError(f"polyak_update: {len(sources)} parameters for {len(targets)} target parameters")
        if targets:
            th._foreach_mul_(targets, 1 - tau)
            th._foreach_add_(targets, sources, alpha=tau)


class DSAC(SAC):
    """
    Distributional SAC with ``n_critics`` quantile critics (``n_quantiles`` fixed quantile fractions each),
    trained with the pairwise quantile-Huber loss (paper E3-E6). The target takes the element-wise minimum over
    the target critics' quantiles, the actor maximises the minimum over critics of the mean return (E7):
    risk-neutral. Entropy tuning, target networks and every other SAC hyper-parameter work as in
    :class:`~stable_baselines3.sac.SAC`.

    :param policy: the policy model to use (``MlpPolicy``, ``MultiInputPolicy``, ``AttentionPolicy``, ...)
    :param env: the environment to learn from
    :param n_critics: number of quantile critics (>= 1)
    :param n_quantiles: quantiles per critic ``N_q`` (>= 1)
    :param huber_kappa: Huber threshold ``kappa > 0`` (E5-E6)
    :param learning_rate: as SAC
    :param buffer_size: as SAC
    :param learning_starts: as SAC
    :param batch_size: as SAC
    :param tau: as SAC
    :param gamma: as SAC
    :param train_freq: as SAC
    :param gradient_steps: as SAC
    :param action_noise: as SAC
    :param replay_buffer_class: as SAC
    :param replay_buffer_kwargs: as SAC
    :param optimize_memory_usage: as SAC
    :param n_steps: as SAC
    :param ent_coef: as SAC
    :param target_update_interval: as SAC
    :param target_entropy: as SAC
    :param use_sde: as SAC
    :param sde_sample_freq: as SAC
    :param use_sde_at_warmup: as SAC
    :param stats_window_size: as SAC
    :param tensorboard_log: as SAC
    :param policy_kwargs: as SAC; ``n_critics`` and ``n_quantiles`` are set from the arguments above unless it holds
        them (SAC's and TQC's spelling; it wins, with a warning where the two differ). New models get the sizes of
        the policy's ``new_model_kwargs`` where it leaves them unset (``AttentionPolicy``: a compact attention
        network)
    :param verbose: as SAC
    :param seed: as SAC
    :param device: as SAC
    :param _init_setup_model: as SAC
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
        "AttentionPolicy": AttentionPolicy,
    }
    policy: QuantileEnsemblePolicy  # type: ignore[assignment]
    #: whether the critics train on bootstrapped subsets (USDC): a model saved with the other kind is refused on load
    bootstrapped: ClassVar[bool] = False

    def __init__(
        self,
        policy: str | type[QuantileEnsemblePolicy],
        env: GymEnv | str,
        n_critics: int = 2,
        n_quantiles: int = 32,
        huber_kappa: float = 1.0,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        policy_kwargs = self._policy_kwargs_with(dict(policy_kwargs or {}), n_critics=n_critics, n_quantiles=n_quantiles)
        check_integer("n_critics", policy_kwargs["n_critics"], 1)
        check_integer("n_quantiles", policy_kwargs["n_quantiles"], 1)
        check_range("huber_kappa", huber_kappa, 0.0, np.inf, low_open=True)
        self.n_critics = int(policy_kwargs["n_critics"])
        self.n_quantiles = int(policy_kwargs["n_quantiles"])
        self.huber_kappa = float(huber_kappa)
        policy_class = self.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy
        if isinstance(policy_class, type) and issubclass(policy_class, QuantileEnsemblePolicy):
            policy_kwargs = policy_class.new_model_kwargs(policy_kwargs)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    @staticmethod
    def _policy_kwargs_with(policy_kwargs: dict[str, Any], **values: Any) -> dict[str, Any]:
        """
        Put the algorithm's critic hyper-parameters into ``policy_kwargs`` where it does not hold them already: a value
        it holds (SAC's spelling ``policy_kwargs=dict(n_critics=...)``) wins, with a warning where the two differ.
        """
        for key, value in values.items():
            if key in policy_kwargs and policy_kwargs[key] != value:
                warnings.warn(f"policy_kwargs['{key}']={policy_kwargs[key]!r} overrides {key}={value!r}", stacklevel=3)
            policy_kwargs.setdefault(key, value)
        return policy_kwargs

    def _setup_model(self) -> None:
        # a model saved by USDC has a replay buffer with bootstrap masks and prior networks (USDC always sets
        # prior_scale); a model saved by DSAC or SAC has neither. load() replaces policy_kwargs and the buffer class
        # with the saved ones before calling this, so the wrong class is refused before the networks are built.
        masked = self.replay_buffer_class is not None and issubclass(self.replay_buffer_class, BootstrapMasksMixin)
        if self.bootstrapped and not masked and self.replay_buffer_class is not None:
            raise ValueError(
                f"{type(self).__name__} needs a replay buffer with bootstrap masks (BootstrapReplayBuffer, "
                f"NStepBootstrapReplayBuffer or DictBootstrapReplayBuffer), got {self.replay_buffer_class.__name__}: "
                "a model saved by DSAC or SAC loads with DSAC.load or SAC.load"
            )
        if not self.bootstrapped and masked and "prior_scale" in self.policy_kwargs:
            raise ValueError("this is a model saved by USDC (bootstrap masks, prior networks): load it with USDC.load")
        super()._setup_model()
        if not isinstance(self.policy, QuantileEnsemblePolicy):
            raise ValueError(f"{type(self).__name__} needs a QuantileEnsemblePolicy, got {type(self.policy).__name__}")

    # --- the parts DSAC and USDC differ in -------------------------------------------------------------

    def _reduce_target_quantiles(self, next_quantiles: th.Tensor) -> th.Tensor:
        """
        Target return distribution from the target critics' quantiles (B, N, N_q): the element-wise minimum.

        :return: shape (B, 1, N_q) (one target for every critic) or (B, N, N_q) (one per critic)
        """
        return next_quantiles.min(dim=1, keepdim=True).values

    def _actor_value(self, quantiles: th.Tensor) -> th.Tensor:
        """Value the actor maximises from the critics' quantiles (B, N, N_q): min over critics of the mean (E7)."""
        return quantiles.mean(dim=-1).min(dim=1).values

    def _critic_masks(self, replay_data: ReplayBufferSamples) -> th.Tensor | None:
        """Per-sample, per-critic loss masks (B, N), or ``None`` for all ones."""
        return None

    def _log_batch_statistics(self, quantiles: th.Tensor) -> None:
        """Hook to log statistics of the critics on the actor's actions (B, N, N_q); nothing for DSAC."""

    # --- one gradient step --------------------------------------------------------------------------------

    def _entropy_coefficient(self, log_prob: th.Tensor) -> tuple[th.Tensor, float | None]:
        """Current alpha and, when it is learned, one optimisation step of it (as SAC)."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return self.ent_coef_tensor, None
        ent_coef = th.exp(self.log_ent_coef.detach())
        assert isinstance(self.target_entropy, float)
        ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
        self.ent_coef_optimizer.zero_grad()
        ent_coef_loss.backward()
        self.ent_coef_optimizer.step()
        return ent_coef, ent_coef_loss.item()

    def _target_quantiles(self, replay_data: ReplayBufferSamples, ent_coef: th.Tensor) -> th.Tensor:
        """``r + gamma * (1 - done) * (Z'(s', a') - alpha log pi(a'|s'))`` with ``a' ~ pi(s')`` (E3, E17)."""
        # n-step buffers give gamma^n per sample, shape (B, 1): (B, 1, 1) against the (B, N | 1, N_q) quantiles
        discounts = replay_data.discounts.unsqueeze(-1) if replay_data.discounts is not None else self.gamma
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
            next_quantiles = self._reduce_target_quantiles(self.critic_target(replay_data.next_observations, next_actions))
            next_quantiles = next_quantiles - ent_coef * next_log_prob.reshape(-1, 1, 1)
            return replay_data.rewards.unsqueeze(-1) + (1 - replay_data.dones.unsqueeze(-1)) * discounts * next_quantiles

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        ent_coef_losses, ent_coefs, actor_losses, critic_losses = [], [], [], []
        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            if self.use_sde:
                self.actor.reset_noise()

            actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
            log_prob = log_prob.reshape(-1, 1)
            ent_coef, ent_coef_loss = self._entropy_coefficient(log_prob)
            ent_coefs.append(ent_coef.item())
            if ent_coef_loss is not None:
                ent_coef_losses.append(ent_coef_loss)

            # Critic: pairwise quantile-Huber loss against the target distribution (E4, E18)
            target_quantiles = self._target_quantiles(replay_data, ent_coef)
            current_quantiles = self.critic(replay_data.observations, replay_data.actions)
            critic_loss = masked_quantile_huber_loss(
                current_quantiles, target_quantiles, self._critic_masks(replay_data), self.huber_kappa
            )
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # Actor: maximise the critics' value of the policy's action, with entropy bonus (E7, E19)
            quantiles_pi = self.critic.actor_forward(replay_data.observations, actions_pi)
            actor_loss = (ent_coef * log_prob.squeeze(-1) - self._actor_value(quantiles_pi)).mean()
            actor_losses.append(actor_loss.item())
            if gradient_step == gradient_steps - 1:
                self._log_batch_statistics(quantiles_pi.detach())
            self.actor.optimizer.zero_grad()
            # gradients for the actor only: skips the critic's weight gradients that SAC computes and throws away
            actor_loss.backward(inputs=list(self.actor.parameters()))
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        As SB3's; a model whose critics train on bootstrapped subsets (USDC) refuses a buffer without the bootstrap
        masks (E18), e.g. one saved by SAC or DSAC, and keeps its own.

        :raises ValueError: for such a buffer
        """
        own = self.replay_buffer
        super().load_replay_buffer(path, truncate_last_traj)
        if self.bootstrapped and getattr(self.replay_buffer, "masks", None) is None:
            loaded, self.replay_buffer = type(self.replay_buffer).__name__, own
            raise ValueError(
                f"{type(self).__name__} needs a replay buffer with bootstrap masks (BootstrapReplayBuffer, "
                f"NStepBootstrapReplayBuffer or DictBootstrapReplayBuffer), got a {loaded} (saved by SAC or DSAC?)"
            )

    def learn(  # type: ignore[override]
        self: SelfDSAC,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDSAC:
        # a filter in mode "usdc" without an estimator would fail in its SubprocVecEnv worker, out of sight
        check_filter_estimators(self, self.env, callback)
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name or type(self).__name__,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
