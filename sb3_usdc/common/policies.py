"""Ensemble quantile critic with fixed randomized priors (paper E16) and the SAC policy that uses it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim, get_flattened_obs_dim, is_image_space, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_usdc.common.attention import IntersectionAttentionExtractor
from sb3_usdc.common.ensemble import create_ensemble_mlp, sequential_forward


def flat_observation_dim(observation_space: spaces.Space) -> int:
    """Size of the flattened (preprocessed) observation, Dict spaces included."""
    if isinstance(observation_space, spaces.Dict):
        return sum(get_flattened_obs_dim(space) for space in observation_space.spaces.values())
    return get_flattened_obs_dim(observation_space)


class QuantileEnsembleCritic(BaseModel):
    """
    ``N`` distributional critics, each giving ``N_q`` quantiles of the return at the fixed midpoints, computed
    in one batched pass. Member ``n`` is ``(O_n(s, a) + rho * F_n(s, a)) / (1 + rho)`` (E16): ``O_n`` is trained,
    ``F_n`` is a fixed prior network of the same size, initialised independently per member and stored as
    buffers (never trained; saved, loaded and copied to the target critic with the ``state_dict``).

    The prior sees the flattened preprocessed observation (not the trainable features), so it is a fixed
    function of ``(s, a)`` whatever the features extractor. Gradients w.r.t. the action flow through both parts.

    :meth:`forward` is what training uses; :meth:`predict_quantiles` gives the same quantiles for inference (the
    safety filter's batch-1 calls) with less overhead.

    :param observation_space: observation space
    :param action_space: action space
    :param net_arch: hidden layer sizes of every member
    :param features_extractor: features extractor of the trainable part
    :param features_dim: its output size
    :param activation_fn: activation function
    :param normalize_images: whether to divide images by 255
    :param n_critics: ensemble size ``N``
    :param n_quantiles: quantiles per member ``N_q``
    :param prior_scale: prior factor ``rho >= 0`` (0: no prior network)
    :param share_features_extractor: whether the features extractor is the actor's (then not trained by the critic)
    :param prior_net_arch: hidden layer sizes of every prior network; ``None``: the same as ``net_arch``
    :param critic_layer_norm: layer normalisation before every hidden activation of the trainable members (not of
        the fixed priors)
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 5,
        n_quantiles: int = 32,
        prior_scale: float = 0.0,
        share_features_extractor: bool = False,
        prior_net_arch: list[int] | None = None,
        critic_layer_norm: bool = False,
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        action_dim = get_action_dim(self.action_space)
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.n_quantiles = n_quantiles
        self.prior_scale = prior_scale
        self.quantile_net = create_ensemble_mlp(
            n_critics, features_dim + action_dim, n_quantiles, net_arch, activation_fn, layer_norm=critic_layer_norm
        )
        self.prior_net = None
        if prior_scale > 0:
            prior_input = flat_observation_dim(observation_space) + action_dim
            prior_arch = net_arch if prior_net_arch is None else prior_net_arch
            self.prior_net = create_ensemble_mlp(
                n_critics, prior_input, n_quantiles, prior_arch, activation_fn, trainable=False
            )
        # the features are the flattened observation as it is (preprocess_obs of a non-image Box is a float cast, then
        # SB3's FlattenExtractor), i.e. also the prior's input: predict_quantiles computes them with two tensor ops
        space = self.observation_space
        self._flat_features = (
            type(self.features_extractor) is FlattenExtractor and isinstance(space, spaces.Box) and not is_image_space(space)
        )

    def _flat_observation(self, obs: PyTorchObs) -> th.Tensor:
        """The preprocessed observation, flattened (for a Dict space, every key's, concatenated in the space's order)."""
        preprocessed = preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images)
        if isinstance(preprocessed, dict):
            return th.cat([preprocessed[key].flatten(start_dim=1) for key in self.observation_space.spaces], dim=1)
        return preprocessed.flatten(start_dim=1)

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        :param obs: a batch of observations
        :param actions: a batch of (scaled) actions, shape (B, action_dim)
        :return: quantiles, shape (B, n_critics, n_quantiles)
        """
        return self._ensemble_quantiles(*self._features(obs), actions, nn.Module.__call__)

    def actor_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        :meth:`forward` for the actor's loss, which trains the actor only (through ``actions``): the features are
        computed without autograd (no graph of the features extractor is recorded, none would be used), the ensemble
        with it. The same quantiles, and the same gradients with respect to ``actions``.

        :param obs: a batch of observations
        :param actions: a batch of (scaled) actions, shape (B, action_dim)
        :return: quantiles, shape (B, n_critics, n_quantiles)
        """
        with th.no_grad():
            features, flat_obs = self._features(obs)
        return self._ensemble_quantiles(features, flat_obs, actions, nn.Module.__call__)

    @th.inference_mode()
    def predict_quantiles(
        self, obs: PyTorchObs | None, actions: th.Tensor, features: tuple[th.Tensor, th.Tensor | None] | None = None
    ) -> th.Tensor:
        """
        :meth:`forward` for inference, without autograd: the same operations on the same live parameters and buffers
        (equal results), with the ensemble MLPs run layer by layer without module dispatch
        (:func:`~sb3_usdc.common.ensemble.sequential_forward`) and, for a ``FlattenExtractor`` on a non-image Box
        observation, the features (which are then also the prior's input) computed directly. Other features
        extractors (Dict observations, attention) run as in :meth:`forward`.

        :param obs: a batch of observations (unused where ``features`` is given)
        :param actions: a batch of (scaled) actions, shape (B, action_dim)
        :param features: :meth:`predict_features` of ``obs``, computed before with the same parameters; None computes
            them here
        :return: quantiles, shape (B, n_critics, n_quantiles) (an inference tensor)
        """
        if features is None:
            features = self.predict_features(obs)
        return self._ensemble_quantiles(*features, actions, sequential_forward)

    @th.inference_mode()
    def predict_features(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor | None]:
        """
        The inputs of the ensemble for :meth:`predict_quantiles`: the features of the trainable part and the prior's
        input observation (None without priors). Pass them back as ``features`` to evaluate more actions in the same
        observations without running the features extractor again (the same quantiles).

        :param obs: a batch of observations
        :return: (features, flattened observation), each an inference tensor
        """
        if self._flat_features:
            features = flat_obs = obs.float().flatten(start_dim=1)
            return features, flat_obs
        return self._features(obs)

    def _features(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor | None]:
        """
        The features of the trainable part, and the prior's input observation (None without priors).

        Under ``no_grad`` (the target critic, :meth:`actor_forward`) no graph of the features extractor is recorded:
        SB3's ``ContinuousCritic`` enables autograd for it whatever the caller's mode, and the graph is never used.
        """
        # Learn the features extractor using the policy loss only when it is shared (as SB3's ContinuousCritic)
        with th.set_grad_enabled(th.is_grad_enabled() and not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return features, None if self.prior_net is None else self._flat_observation(obs)

    def _ensemble_quantiles(
        self,
        features: th.Tensor,
        flat_obs: th.Tensor | None,
        actions: th.Tensor,
        apply: Callable[[nn.Sequential, th.Tensor], th.Tensor],
    ) -> th.Tensor:
        """
        The ensemble on (features, actions), mixed with the priors on (flattened observation, actions) (E16).

        :param features: output of the features extractor, shape (B, features_dim)
        :param flat_obs: flattened preprocessed observation, shape (B, obs_dim); None without priors; where it is
            ``features`` itself, both networks get the same input tensor
        :param actions: shape (B, action_dim)
        :param apply: how an ensemble MLP is applied to its input (``nn.Module.__call__`` or ``sequential_forward``)
        :return: quantiles, shape (B, n_critics, n_quantiles)
        """
        inputs = th.cat([features, actions], dim=1).unsqueeze(0).expand(self.n_critics, -1, -1)
        quantiles = apply(self.quantile_net, inputs)
        if self.prior_net is not None:
            if flat_obs is not features:
                inputs = th.cat([flat_obs, actions], dim=1).unsqueeze(0).expand(self.n_critics, -1, -1)
            prior = apply(self.prior_net, inputs)
            quantiles = (quantiles + self.prior_scale * prior) / (1.0 + self.prior_scale)  # E16
        return quantiles.transpose(0, 1)


class QuantileEnsemblePolicy(SACPolicy):
    """
    SAC policy (squashed Gaussian actor) with a :class:`QuantileEnsembleCritic`.

    Takes every :class:`~stable_baselines3.sac.policies.SACPolicy` parameter, plus the ones below. Without
    ``optimizer_kwargs``, Adam runs as ``Adam(fused=True)``: the same update in one kernel for all parameter tensors
    (three times faster than the per-tensor loop on CPU for the attention networks' 40 tensors).

    :param n_critics: ensemble size ``N``
    :param n_quantiles: quantiles per member ``N_q``
    :param prior_scale: prior factor ``rho >= 0`` (E16)
    :param prior_net_arch: hidden layer sizes of the fixed prior networks (the paper does not fix them); ``None``: the
        critic's ``net_arch`` (the only layout before this parameter existed, so older saved models load unchanged)
    :param critic_layer_norm: layer normalisation before every hidden activation of the critics' trainable members
        (not in the paper; the critics of RLPD, which learns from demonstrations mixed 50/50 into every batch)
    """

    critic: QuantileEnsembleCritic  # type: ignore[assignment]
    critic_target: QuantileEnsembleCritic  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        n_quantiles: int = 32,
        prior_scale: float = 0.0,
        share_features_extractor: bool = False,
        prior_net_arch: list[int] | None = None,
        critic_layer_norm: bool = False,
    ):
        if optimizer_kwargs is None and optimizer_class is th.optim.Adam:
            optimizer_kwargs = dict(fused=True)
        # read by make_critic(), which SACPolicy.__init__ calls through _build()
        self.n_quantiles = n_quantiles
        self.prior_scale = prior_scale
        self.prior_net_arch = prior_net_arch
        self.critic_layer_norm = critic_layer_norm
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    #: hidden sizes of the fixed prior networks of new models (E16 leaves them open): a quarter of the default width
    #: costs a tenth of the prior's time and separates unfamiliar inputs by sigma_EU as well (benchmarks/RESULTS.md)
    new_model_prior_net_arch: ClassVar[list[int]] = [64, 64]

    @classmethod
    def new_model_kwargs(cls, policy_kwargs: dict[str, Any]) -> dict[str, Any]:
        """
        ``policy_kwargs`` completed with the sizes new models get where they differ from this class's defaults (which
        stay those of models saved before, so that these load unchanged): DSAC and USDC call this when they are
        created, and the result is saved with the model. Here: ``prior_net_arch`` (:attr:`new_model_prior_net_arch`).

        :param policy_kwargs: the user's policy kwargs (not modified); whatever they set is kept
        :return: a new dict
        """
        return {"prior_net_arch": list(cls.new_model_prior_net_arch), **policy_kwargs}

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> QuantileEnsembleCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return QuantileEnsembleCritic(
            **critic_kwargs,
            n_quantiles=self.n_quantiles,
            prior_scale=self.prior_scale,
            prior_net_arch=self.prior_net_arch,
            critic_layer_norm=self.critic_layer_norm,
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            n_quantiles=self.n_quantiles,
            prior_scale=self.prior_scale,
            share_features_extractor=self.share_features_extractor,
            prior_net_arch=self.prior_net_arch,
            critic_layer_norm=self.critic_layer_norm,
        )
        return data


class MultiInputQuantileEnsemblePolicy(QuantileEnsemblePolicy):
    """:class:`QuantileEnsemblePolicy` for Dict observation spaces (SB3's ``CombinedExtractor`` by default)."""

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class CnnQuantileEnsemblePolicy(QuantileEnsemblePolicy):
    """:class:`QuantileEnsemblePolicy` for image observations (SB3's ``NatureCNN`` by default, as SAC's ``CnnPolicy``)."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class AttentionQuantileEnsemblePolicy(QuantileEnsemblePolicy):
    """
    :class:`QuantileEnsemblePolicy` with the 2-hop attention features extractor of the paper (IV-C, Fig. 3) for
    the flat intersection observation (:class:`~sb3_usdc.common.attention.IntersectionAttentionExtractor`).

    The paper gives no sizes. New DSAC / USDC models get :attr:`compact_kwargs` (see :meth:`new_model_kwargs`);
    the class defaults (``embed_dim=64``, ``n_heads=4``, ``features_dim=128``, ``net_arch=[256, 256]``, no layer
    normalisation) are the layout of models saved before, which therefore load unchanged. The compact layout keeps
    the head size (16) and halves everything else: a USDC gradient step (5 members x 32 quantiles, batch 256) takes
    about half the time. It normalises the extractor's output layer and the critics' hidden layers (``layer_norm``,
    ``critic_layer_norm``): without them the attention critics learn the intersection far more slowly than an MLP's
    (``docs/results/levers/README.md``, "LayerNorm").
    """

    #: extractor (embedding size, attention heads, feature size, layer norm), heads of actor and critics and the
    #: critics' layer norm of new models
    compact_kwargs: ClassVar[dict[str, Any]] = dict(
        net_arch=[128, 128],
        critic_layer_norm=True,
        features_extractor_kwargs=dict(embed_dim=32, n_heads=2, features_dim=64, layer_norm=True),
    )

    @classmethod
    def new_model_kwargs(cls, policy_kwargs: dict[str, Any]) -> dict[str, Any]:
        """:meth:`QuantileEnsemblePolicy.new_model_kwargs`, plus :attr:`compact_kwargs` for the paper's extractor."""
        policy_kwargs = super().new_model_kwargs(policy_kwargs)
        policy_kwargs.setdefault("net_arch", list(cls.compact_kwargs["net_arch"]))
        policy_kwargs.setdefault("critic_layer_norm", cls.compact_kwargs["critic_layer_norm"])
        if policy_kwargs.get("features_extractor_class", IntersectionAttentionExtractor) is IntersectionAttentionExtractor:
            policy_kwargs["features_extractor_kwargs"] = {
                **cls.compact_kwargs["features_extractor_kwargs"],
                **(policy_kwargs.get("features_extractor_kwargs") or {}),
            }
        return policy_kwargs

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = IntersectionAttentionExtractor,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )
