"""USDC: uncertainty-aware risk-sensitive ensemble distributional SAC (paper section III-A)."""

from __future__ import annotations

import copy as copy_module
import warnings
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule

from sb3_usdc.common.buffers import BootstrapReplayBuffer, DictBootstrapReplayBuffer, NStepBootstrapReplayBuffer
from sb3_usdc.common.policies import QuantileEnsemblePolicy
from sb3_usdc.common.quantiles import member_cvar
from sb3_usdc.common.uncertainty import (
    UncertaintyEstimate,
    UncertaintyEstimator,
    UncertaintyTracker,
    aleatoric_uncertainty,
    all_finite,
    epistemic_uncertainty,
)
from sb3_usdc.common.utils import check_integer, check_range
from sb3_usdc.dsac.dsac import DSAC
from sb3_usdc.usdc.policies import AttentionPolicy, CnnPolicy, MlpPolicy, MultiInputPolicy

TARGET_MODES = ("mean", "member")


class USDC(DSAC):
    """
    USDC (Yu et al.): an ensemble of ``n_critics`` distributional critics, each ``(O + rho F) / (1 + rho)`` with a
    fixed randomized prior ``F`` (E16), trained on bootstrapped subsets of the replay buffer (masks
    ``m ~ Bernoulli(p)^N`` drawn once per transition, E18) against the mean of the target ensemble (E17); the
    actor maximises the ensemble-mean CVaR_beta with entropy bonus (E19). Epistemic, aleatoric and joint
    uncertainty (E20-E22) are tracked over the last ``uncertainty_buffer_size`` collected steps, logged and
    offered to the safety filter (:meth:`uncertainty_estimator`, :meth:`predict_uncertainty`).

    When the environment is wrapped in :class:`~sb3_usdc.safety.HOCBFSafetyFilter`, the action the filter
    executed (``info["safety"]["executed_action"]``) is stored in the replay buffer instead of the policy's
    (``store_executed_action=False`` keeps the policy's action).

    :param policy: the policy model to use (``MlpPolicy``, ``MultiInputPolicy``, ``AttentionPolicy``, ...)
    :param env: the environment to learn from
    :param n_critics: ensemble size ``N`` (>= 1)
    :param n_quantiles: quantiles per member ``N_q`` (>= 1)
    :param cvar_beta: CVaR level ``beta`` in (0, 1]; 1 is risk-neutral (E15, E19)
    :param prior_scale: prior factor ``rho >= 0`` (E16); 0 removes the prior networks
    :param bootstrap_prob: ``p`` of the bootstrap masks, in (0, 1]; 1 trains every member on every transition (E18)
    :param huber_kappa: Huber threshold ``kappa > 0`` (E5-E6)
    :param uncertainty_buffer_size: ``M``, the number of collected steps the running uncertainty buffers keep (E22)
    :param target_mode: ``"mean"``: one target, the mean of the target ensemble's quantiles, for every member (E17);
        ``"member"``: each member bootstraps from its own target (keeps members more diverse)
    :param store_executed_action: store the safety filter's executed action in the replay buffer
    :param learning_rate: as SAC; and so every following parameter
    :param buffer_size: as SAC
    :param learning_starts: as SAC
    :param batch_size: as SAC
    :param tau: as SAC
    :param gamma: as SAC
    :param train_freq: as SAC
    :param gradient_steps: as SAC
    :param action_noise: as SAC
    :param replay_buffer_class: a :class:`~sb3_usdc.common.buffers.BootstrapReplayBuffer` (or NStep, or Dict)
        subclass; ``None`` picks the right one
    :param replay_buffer_kwargs: as SAC; ``n_critics`` and ``bootstrap_prob`` are set from the arguments above
    :param optimize_memory_usage: as SAC
    :param n_steps: as SAC: n-step returns (the :class:`~sb3_usdc.common.buffers.NStepBootstrapReplayBuffer`)
    :param ent_coef: as SAC
    :param target_update_interval: as SAC
    :param target_entropy: as SAC
    :param use_sde: as SAC
    :param sde_sample_freq: as SAC
    :param use_sde_at_warmup: as SAC
    :param stats_window_size: as SAC
    :param tensorboard_log: as SAC
    :param policy_kwargs: as SAC; ``n_critics``, ``n_quantiles`` and ``prior_scale`` are set from the arguments above
        unless it holds them (SAC's spelling; it wins, with a warning where the two differ). New models get the
        policy's ``new_model_kwargs`` where it leaves them unset: prior networks of ``prior_net_arch=[64, 64]``,
        and a compact attention network for ``AttentionPolicy``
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
    bootstrapped: ClassVar[bool] = True

    def __init__(
        self,
        policy: str | type[QuantileEnsemblePolicy],
        env: GymEnv | str,
        n_critics: int = 5,
        n_quantiles: int = 32,
        cvar_beta: float = 0.25,
        prior_scale: float = 1.0,
        bootstrap_prob: float = 0.8,
        huber_kappa: float = 1.0,
        uncertainty_buffer_size: int = 1000,
        target_mode: str = "mean",
        store_executed_action: bool = True,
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
        # resolved here (DSAC does it again, to the same values) because the replay buffer needs n_critics
        policy_kwargs = self._policy_kwargs_with(
            dict(policy_kwargs or {}), n_critics=n_critics, n_quantiles=n_quantiles, prior_scale=prior_scale
        )
        n_critics, n_quantiles, prior_scale = (policy_kwargs[key] for key in ("n_critics", "n_quantiles", "prior_scale"))
        check_integer("n_critics", n_critics, 1)
        check_range("cvar_beta", cvar_beta, 0.0, 1.0, low_open=True)
        check_range("prior_scale", prior_scale, 0.0, np.inf, high_open=True)
        check_range("bootstrap_prob", bootstrap_prob, 0.0, 1.0, low_open=True)
        check_integer("uncertainty_buffer_size", uncertainty_buffer_size, 1)
        if target_mode not in TARGET_MODES:
            raise ValueError(f"target_mode must be one of {TARGET_MODES}, got {target_mode!r}")
        self.cvar_beta = float(cvar_beta)
        self.prior_scale = float(prior_scale)
        self.bootstrap_prob = float(bootstrap_prob)
        self.uncertainty_buffer_size = int(uncertainty_buffer_size)
        self.target_mode = target_mode
        self.store_executed_action = store_executed_action
        self.uncertainty_tracker = UncertaintyTracker(self.uncertainty_buffer_size)
        self._live_estimator: UncertaintyEstimator | None = None  # uncertainty_estimator(copy=False), not saved
        replay_buffer_kwargs = dict(replay_buffer_kwargs or {})
        replay_buffer_kwargs.update(n_critics=n_critics, bootstrap_prob=self.bootstrap_prob)
        super().__init__(
            policy,
            env,
            n_critics=n_critics,
            n_quantiles=n_quantiles,
            huber_kappa=huber_kappa,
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

    def _setup_model(self) -> None:
        if self.replay_buffer_class is None:
            # chosen here (not by SB3) so that the masks come with every sample, as SB3 chooses its own buffers
            if isinstance(self.observation_space, spaces.Dict):
                assert self.n_steps == 1, "N-step returns are not supported for Dict observation spaces yet."
                self.replay_buffer_class = DictBootstrapReplayBuffer
            elif self.n_steps > 1:
                self.replay_buffer_class = NStepBootstrapReplayBuffer
                self.replay_buffer_kwargs.update(n_steps=self.n_steps, gamma=self.gamma)
            else:
                self.replay_buffer_class = BootstrapReplayBuffer
        with warnings.catch_warnings():
            if issubclass(self.replay_buffer_class, NStepBootstrapReplayBuffer):
                # SB3 warns that n_steps is ignored by any replay buffer class it did not choose itself
                warnings.filterwarnings("ignore", message=f"`n_steps={self.n_steps}` is ignored")
            super()._setup_model()

    # --- E17 / E19 / E18 ---------------------------------------------------------------------------------

    def _reduce_target_quantiles(self, next_quantiles: th.Tensor) -> th.Tensor:
        if self.target_mode == "mean":
            return next_quantiles.mean(dim=1, keepdim=True)  # E17: average Z-return of the N target critics
        return next_quantiles

    def _actor_value(self, quantiles: th.Tensor) -> th.Tensor:
        return member_cvar(quantiles, self.cvar_beta).mean(dim=1)  # E19: ensemble-mean CVaR_beta

    def _critic_masks(self, replay_data: ReplayBufferSamples) -> th.Tensor | None:
        return replay_data.masks  # type: ignore[attr-defined]

    def _log_batch_statistics(self, quantiles: th.Tensor) -> None:
        sigma_eu = epistemic_uncertainty(member_cvar(quantiles, self.cvar_beta)).cpu().numpy()
        sigma_au = aleatoric_uncertainty(quantiles).cpu().numpy()
        self.logger.record("train/sigma_eu", float(sigma_eu.mean()))
        self.logger.record("train/sigma_au", float(sigma_au.mean()))
        self.logger.record("train/sigma_ju", float(self.uncertainty_tracker.joint(sigma_au, sigma_eu).mean()))

    # --- uncertainty ---------------------------------------------------------------------------------------

    def uncertainty_estimator(self, copy: bool = False) -> UncertaintyEstimator:
        """
        The object the safety filter calls to evaluate candidate actions (per-member CVaR, sigma_EU/AU/JU, percentile).

        :param copy: ``False``: live view of this model (same process, e.g. ``DummyVecEnv``), the same object on every
            call while the policy, the running buffers and ``cvar_beta`` are the same (so that the evaluation of the
            executed action by the filter is the one ``_store_transition`` reuses); ``True``: a CPU snapshot of the
            policy and of the running buffers that can be pickled into ``SubprocVecEnv`` workers
        """
        if not copy:
            live = self._live_estimator
            if live is None or (live.policy, live.tracker, live.cvar_beta, live.device) != (
                self.policy,
                self.uncertainty_tracker,
                self.cvar_beta,
                self.policy.device,
            ):
                live = self._live_estimator = UncertaintyEstimator(self.policy, self.uncertainty_tracker, self.cvar_beta)
            return live
        policy = type(self.policy)(**self.policy._get_constructor_parameters())
        policy.load_state_dict(self.policy.state_dict())
        policy.set_training_mode(False)
        return UncertaintyEstimator(policy, copy_module.deepcopy(self.uncertainty_tracker), self.cvar_beta)

    def predict_uncertainty(
        self, observation: np.ndarray | dict[str, np.ndarray], actions: np.ndarray | None = None
    ) -> UncertaintyEstimate:
        """
        Per-member CVaR, sigma_EU (E20), sigma_AU (E21), sigma_JU (E22) and the percentile of sigma_JU within the
        running buffer, for a batch of observations (or one) and env-space actions (default: the deterministic policy's).

        :param observation: one observation or a batch, as :meth:`predict` takes them
        :param actions: env-space actions, one per observation; ``None`` uses ``predict(observation, deterministic=True)``
        :raises ValueError: for a NaN or inf in ``observation`` or ``actions``, actions whose last dimensions are not
            the action space's, or a number of actions other than the number of observations
        """
        if not all_finite(observation):
            raise ValueError("USDC.predict_uncertainty needs a finite observation (no NaN or inf)")
        if actions is None:
            actions, _ = self.predict(observation, deterministic=True)
        self.policy.set_training_mode(False)
        actions = np.asarray(actions, dtype=np.float32)
        shape = self.action_space.shape
        if actions.ndim not in (len(shape), len(shape) + 1) or actions.shape[actions.ndim - len(shape) :] != shape:
            raise ValueError(f"actions must have shape {shape} or (K, *{shape}) for K observations, got {actions.shape}")
        return self.uncertainty_estimator().evaluate_batch(observation, actions.reshape(-1, *shape))

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_live_estimator"]

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        if self.store_executed_action:
            buffer_action = self._executed_buffer_actions(buffer_action, infos)
        # running buffers of E22, on the action that was taken
        estimate = self.uncertainty_estimator().evaluate_batch(self._last_obs, self.policy.unscale_action(buffer_action))
        self.uncertainty_tracker.update(estimate.sigma_au, estimate.sigma_eu)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def _executed_buffer_actions(self, buffer_action: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        """Replace each env's policy action by the action its safety filter executed (scaled to [-1, 1])."""
        buffer_action = np.array(buffer_action, copy=True)
        for i, info in enumerate(infos):
            executed = info.get("safety", {}).get("executed_action")
            if executed is not None:
                buffer_action[i] = self.policy.scale_action(np.asarray(executed, dtype=np.float32))
        return buffer_action
