"""Replay buffers: one bootstrap mask per transition and ensemble member (paper E18), and demonstrations beside the
agent's own experience (:class:`MixedReplayBuffer`, used by ``sb3_usdc.common.demonstrations``)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize


class BootstrapReplayBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    masks: th.Tensor  # (batch, n_critics), m_n ~ Bernoulli(p)
    discounts: th.Tensor | None = None


class DictBootstrapReplayBufferSamples(NamedTuple):
    observations: TensorDict
    actions: th.Tensor
    next_observations: TensorDict
    dones: th.Tensor
    rewards: th.Tensor
    masks: th.Tensor
    discounts: th.Tensor | None = None


class BootstrapMasksMixin:
    """
    Draws ``m ~ Bernoulli(p)^N`` once per transition when it is added and returns it with every sample.

    The masks live in ``self.masks`` (buffer_size, n_envs, n_critics), so they are saved and loaded with the
    buffer (``save_replay_buffer`` / ``load_replay_buffer``). Sampling reuses SB3's ``_get_samples``: the
    environment indices SB3 draws are reproduced by drawing them first from the same global numpy state. A sample
    carries the mask of the transition it starts with (with n-step returns too). Keyword arguments other than the
    two below go to the SB3 buffer (``n_steps`` and ``gamma`` of ``NStepReplayBuffer``).
    """

    buffer_size: int
    n_envs: int
    pos: int
    to_torch: Any
    samples_class: type

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_critics: int = 5,
        bootstrap_prob: float = 0.8,
        **kwargs: Any,
    ):
        super().__init__(  # type: ignore[call-arg]
            buffer_size,
            observation_space,
            action_space,
            device,
            n_envs,
            optimize_memory_usage,
            handle_timeout_termination,
            **kwargs,
        )
        if n_critics < 1:
            raise ValueError(f"n_critics must be >= 1, got {n_critics}")
        if not 0.0 < bootstrap_prob <= 1.0:
            raise ValueError(f"bootstrap_prob must be in (0, 1], got {bootstrap_prob}")
        self.n_critics = n_critics
        self.bootstrap_prob = bootstrap_prob
        # zeros, not ones: untouched pages of a large buffer are never committed (rl-zoo3 enjoy loads the full size)
        self.masks = np.zeros((self.buffer_size, self.n_envs, n_critics), dtype=np.float32)

    def add(self, *args: Any, **kwargs: Any) -> None:
        # a fresh mask for the slot the parent's add() is about to fill
        self.masks[self.pos] = np.random.random_sample((self.n_envs, self.n_critics)) < self.bootstrap_prob
        super().add(*args, **kwargs)  # type: ignore[misc]

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None):  # type: ignore[no-untyped-def]
        state = np.random.get_state()
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        np.random.set_state(state)  # the parent's _get_samples draws the very same env indices
        masks = self.to_torch(self.masks[batch_inds, env_indices])
        samples = super()._get_samples(batch_inds, env)  # type: ignore[misc]
        return self.samples_class(*samples[:5], masks=masks, discounts=samples.discounts)


class BootstrapReplayBuffer(BootstrapMasksMixin, ReplayBuffer):
    """
    SB3 ``ReplayBuffer`` with per-member bootstrap masks (E18).

    :param buffer_size: max number of transitions
    :param observation_space: observation space
    :param action_space: action space
    :param device: torch device of the samples
    :param n_envs: number of parallel environments
    :param optimize_memory_usage: SB3's memory-efficient variant
    :param handle_timeout_termination: treat timeouts as non-terminal
    :param n_critics: ensemble size ``N`` (one mask per member)
    :param bootstrap_prob: ``p`` of ``m_n ~ Bernoulli(p)``, in (0, 1]; 1 disables bootstrapping
    """

    samples_class = BootstrapReplayBufferSamples


class DictBootstrapReplayBuffer(BootstrapMasksMixin, DictReplayBuffer):
    """
    SB3 ``DictReplayBuffer`` with per-member bootstrap masks (E18); parameters as :class:`BootstrapReplayBuffer`.
    """

    samples_class = DictBootstrapReplayBufferSamples


class NStepBootstrapReplayBuffer(BootstrapMasksMixin, NStepReplayBuffer):
    """
    SB3 ``NStepReplayBuffer`` (n-step returns, ``discounts`` in every sample) with per-member bootstrap masks (E18);
    parameters as :class:`BootstrapReplayBuffer`, plus ``n_steps`` and ``gamma``.
    """

    samples_class = BootstrapReplayBufferSamples


def concatenate_samples(first: NamedTuple, second: NamedTuple) -> NamedTuple:
    """
    One batch of two sample batches of the same buffer class, field by field (``None`` fields stay ``None``).

    :param first: samples of a replay buffer (tensors, or dicts of tensors for dict observations)
    :param second: samples of the same class
    """

    def join(a: Any, b: Any) -> Any:
        if a is None and b is None:
            return None
        if isinstance(a, dict):
            return {key: th.cat([a[key], b[key]]) for key in a}
        return th.cat([a, b])

    if type(first) is not type(second):
        raise TypeError(f"cannot join samples of {type(first).__name__} and {type(second).__name__}")
    return type(first)(*(join(a, b) for a, b in zip(first, second, strict=True)))


class MixedReplayBuffer(ReplayBuffer):
    """
    The agent's replay buffer with a fixed buffer of demonstrations beside it: ``sample(n)`` returns
    ``round(demo_fraction * n)`` demonstration transitions after ``n - round(demo_fraction * n)`` of the agent's own.

    Everything else (``add``, ``size``, ``pos``, ``full``, ``device``, ...) is the agent's buffer's: reading and setting
    attributes goes through to it, so SB3's training loop, ``save_replay_buffer`` and ``load_replay_buffer`` work
    unchanged (the pickle holds both buffers).

    :param online: the model's own replay buffer
    :param demonstrations: a buffer of the same class holding the demonstrations
    :param demo_fraction: share of every batch drawn from ``demonstrations``, in [0, 1)
    """

    _own_attributes = ("online", "demonstrations", "demo_fraction")

    def __init__(self, online: ReplayBuffer, demonstrations: ReplayBuffer, demo_fraction: float = 0.5) -> None:
        # no ReplayBuffer.__init__: this object stores nothing itself
        if type(online) is not type(demonstrations):
            raise TypeError(
                f"demonstrations must be a {type(online).__name__} like the agent's buffer, "
                f"got {type(demonstrations).__name__}"
            )
        if not 0.0 <= demo_fraction < 1.0:
            raise ValueError(f"demo_fraction must be in [0, 1), got {demo_fraction!r}")
        if demonstrations.size() == 0:
            raise ValueError("the demonstration buffer is empty")
        object.__setattr__(self, "online", online)
        object.__setattr__(self, "demonstrations", demonstrations)
        object.__setattr__(self, "demo_fraction", float(demo_fraction))

    def __getattr__(self, name: str) -> Any:
        if name in MixedReplayBuffer._own_attributes:  # not set yet (unpickling): no recursion through self.online
            raise AttributeError(name)
        return getattr(self.online, name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name in MixedReplayBuffer._own_attributes:
            object.__setattr__(self, name, value)
        else:  # e.g. SB3's ``replay_buffer.device = ...`` after loading
            setattr(self.online, name, value)

    def add(self, *args: Any, **kwargs: Any) -> None:
        self.online.add(*args, **kwargs)

    def extend(self, *args: Any, **kwargs: Any) -> None:
        self.online.extend(*args, **kwargs)

    def size(self) -> int:
        return self.online.size()

    def reset(self) -> None:
        self.online.reset()

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> NamedTuple:  # type: ignore[override]
        n_demo = round(self.demo_fraction * batch_size)
        own = self.online.sample(batch_size - n_demo, env=env)
        if n_demo == 0:
            return own
        return concatenate_samples(own, self.demonstrations.sample(n_demo, env=env))
