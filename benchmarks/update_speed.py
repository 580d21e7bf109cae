"""Milliseconds per gradient step: SAC vs sb3-contrib TQC vs USDC (and DSAC), side by side in one run.

MlpPolicy: same net_arch [256, 256], batch 256, Pendulum-v1, replay buffer pre-filled with random transitions; USDC
with its default prior networks ([64, 64]) and with priors as wide as the critic ([256, 256], the layout before).
AttentionPolicy: batch 256 on random observations of the intersection layout (10 vehicle slots, about half present),
DSAC and USDC with today's defaults (compact layout with its LayerNorms, fused Adam, priors [64, 64]), the same
without the LayerNorms, with the layout of before on today's code, and as before (that layout, the attention code of
before kept here as ``_previous_attention_forward``, per-tensor Adam, priors as wide as the critic), all in the same
run.

Every model is timed in interleaved rounds (median over rounds) so that load on the machine hits all alike.
Also reports the share of the USDC update spent in the prior networks, in the quantile loss and in the actor
step, and the quantile-Huber loss alone: the current fused and chunked form, the previous fused form (kept here as
``_PreviousPairwiseQuantileHuber``, so that "USDC, previous loss" times the update before the chunked loss in the
same run) and sb3-contrib's unfused (autograd) form. ``--compile`` also times ``torch.compile`` of the same loss
maths and its compile time (not used by the package: see ``benchmarks/RESULTS.md``).

``--ood`` checks that sigma_EU still tells unfamiliar from familiar inputs with each prior size: USDC (MlpPolicy
[256, 256]) trains on Pendulum transitions of weak random torques (starts at rest or nearly, so the pendulum never
passes the upper half of the circle fast), then sigma_EU of the states it saw is compared with states of the upper
half at 5-8 rad/s ("faster than in training", inside the observation space): mean ratio and AUROC (the probability
that an unfamiliar state gets the larger sigma_EU).

``--clock cpu`` measures the process's CPU time instead of wall-clock time: with ``--threads 1`` this is the time the
update itself took, whatever else runs on a shared machine (with more threads it adds up their CPU times).

    python benchmarks/update_speed.py [--rounds 5] [--steps 20] [--threads 2] [--clock wall] [--compile]
    python benchmarks/update_speed.py --ood 1500 [--threads 1]
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import time
from collections.abc import Callable, Iterator

import gymnasium as gym
import numpy as np
import torch as th
from sb3_contrib import TQC
from sb3_contrib.common.utils import quantile_huber_loss
from stable_baselines3 import SAC

import sb3_usdc.dsac.dsac
from sb3_usdc import DSAC, USDC
from sb3_usdc.common.attention import MaskedMultiHeadAttention
from sb3_usdc.common.quantiles import masked_quantile_huber_loss, quantile_midpoints
from sb3_usdc.envs.layout import VEHICLE_FEATURES, ObservationLayout

BATCH = 256
NET = dict(net_arch=[256, 256])
PREVIOUS = "USDC (5x32, priors), previous loss"
# the AttentionPolicy layout before the compact one (the policy class's defaults), per-tensor Adam, priors as wide
# as the critic
PREVIOUS_LAYOUT = dict(
    net_arch=[256, 256],
    features_extractor_kwargs=dict(embed_dim=64, n_heads=4, features_dim=128, layer_norm=False),
    prior_net_arch=None,
    optimizer_kwargs={},
    critic_layer_norm=False,
)
# today's compact layout without its two layer norms (the default of new models before b90d137)
NO_LAYER_NORM = dict(critic_layer_norm=False, features_extractor_kwargs=dict(layer_norm=False))
#: AttentionPolicy row name suffix -> policy_kwargs (None: today's defaults)
ATTENTION_LAYOUTS = {
    "": None,
    ", no LayerNorm": NO_LAYER_NORM,
    ", layout before": PREVIOUS_LAYOUT,
    ", as before": PREVIOUS_LAYOUT,
}
PREVIOUS_ATTENTION = ("USDC AttentionPolicy, as before", "DSAC AttentionPolicy, as before")
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = CLOCKS["wall"]


class _PreviousPairwiseQuantileHuber(th.autograd.Function):
    """The fused loss before the chunked one (same maths, whole batch at once, comparison and ``abs`` passes)."""

    @staticmethod
    def forward(ctx, current: th.Tensor, target: th.Tensor, taus: th.Tensor, kappa: float) -> th.Tensor:  # type: ignore[override]
        delta = target.unsqueeze(-2) - current.unsqueeze(-1)
        abs_delta = delta.abs()
        clipped = abs_delta.clamp(max=kappa)
        huber = clipped * (abs_delta - 0.5 * clipped) / kappa
        weight = (taus.view(-1, 1) - (delta < 0).to(delta.dtype)).abs()
        n_target = delta.shape[-1]
        loss = (weight * huber).sum(dim=(-2, -1)) / n_target
        if ctx.needs_input_grad[0]:
            grad = -(weight * delta.clamp(-kappa, kappa)).sum(dim=-1) / (kappa * n_target)
            ctx.save_for_backward(grad)
        return loss

    @staticmethod
    def backward(ctx, grad_output: th.Tensor):  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return grad * grad_output.unsqueeze(-1), None, None, None


def previous_masked_quantile_huber_loss(
    current: th.Tensor, target: th.Tensor, masks: th.Tensor | None = None, kappa: float = 1.0
) -> th.Tensor:
    """``masked_quantile_huber_loss`` with the previous fused loss."""
    taus = quantile_midpoints(current.shape[-1], device=current.device).to(current.dtype)
    target = target.detach().expand(current.shape[0], current.shape[1], target.shape[-1])
    per_sample = _PreviousPairwiseQuantileHuber.apply(current, target, taus, float(kappa))
    if masks is None:
        return per_sample.mean()
    masks = masks.to(per_sample.dtype)
    return ((per_sample * masks).sum(dim=0) / masks.sum(dim=0).clamp(min=1.0)).mean()


@contextlib.contextmanager
def previous_loss() -> Iterator[None]:
    """Make DSAC / USDC ``train()`` use the previous fused loss."""
    sb3_usdc.dsac.dsac.masked_quantile_huber_loss = previous_masked_quantile_huber_loss
    try:
        yield
    finally:
        sb3_usdc.dsac.dsac.masked_quantile_huber_loss = masked_quantile_huber_loss


def _previous_attention_forward(
    self: MaskedMultiHeadAttention, queries: th.Tensor, tokens: th.Tensor, key_mask: th.Tensor
) -> th.Tensor:
    """``MaskedMultiHeadAttention.forward`` before the masked softmax and the folded single query (same function)."""
    batch, n_queries, embed_dim = queries.shape
    n_tokens = tokens.shape[1]
    q = self.query(queries).view(batch, n_queries, self.n_heads, self.head_dim).transpose(1, 2)
    k, v = self.key_value(tokens).view(batch, n_tokens, 2, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
    scores = q @ k.transpose(-2, -1) / math.sqrt(self.head_dim)
    scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    heads = scores.softmax(dim=-1) @ v
    return self.out(heads.transpose(1, 2).reshape(batch, n_queries, embed_dim))


@contextlib.contextmanager
def previous_attention() -> Iterator[None]:
    """Make the attention extractor use the attention code of before."""
    current = MaskedMultiHeadAttention.forward
    MaskedMultiHeadAttention.forward = _previous_attention_forward  # type: ignore[method-assign]
    try:
        yield
    finally:
        MaskedMultiHeadAttention.forward = current  # type: ignore[method-assign]


class LayoutEnv(gym.Env):
    """Random flat observations of the intersection layout (each vehicle slot present with probability 0.5)."""

    layout = ObservationLayout()
    observation_space = gym.spaces.Box(-np.inf, np.inf, (layout.size,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self._observation(), float(self.np_random.normal()), False, False, {}

    def _observation(self) -> np.ndarray:
        obs = self.np_random.normal(size=self.layout.size).astype(np.float32)
        vehicles = obs[self.layout.slices["vehicles"]].reshape(self.layout.n_vehicles, len(VEHICLE_FEATURES))
        vehicles[:, 0] = self.np_random.random(self.layout.n_vehicles) < 0.5
        vehicles *= vehicles[:, :1]  # absent slots are all zeros, as the environment writes them
        return obs


def loss_and_grad(current: th.Tensor, target: th.Tensor, kappa: float = 1.0) -> tuple[th.Tensor, th.Tensor]:
    """The pairwise loss (B, N) and its gradient w.r.t. ``current`` in plain tensor operations, for ``torch.compile``."""
    taus = quantile_midpoints(current.shape[-1], device=current.device).view(-1, 1)
    delta = target.unsqueeze(-2) - current.unsqueeze(-1)
    clipped = delta.clamp(-kappa, kappa)
    weighted = th.where(delta < 0, 1.0 - taus, taus) * clipped
    scale = kappa * target.shape[-1]
    return (weighted * (delta - 0.5 * clipped)).sum(dim=(-2, -1)) / scale, -weighted.sum(dim=-1) / scale


MODELS: dict[str, object] = {}


def make(name: str):
    env = LayoutEnv() if "AttentionPolicy" in name else gym.make("Pendulum-v1")
    common = dict(batch_size=BATCH, learning_starts=0, buffer_size=20_000, seed=0, device="cpu")
    if name.startswith("USDC AttentionPolicy"):
        policy_kwargs = ATTENTION_LAYOUTS[name.removeprefix("USDC AttentionPolicy")]
        return USDC("AttentionPolicy", env, n_critics=5, n_quantiles=32, policy_kwargs=policy_kwargs, **common)
    if name.startswith("DSAC AttentionPolicy"):
        policy_kwargs = ATTENTION_LAYOUTS[name.removeprefix("DSAC AttentionPolicy")]
        return DSAC("AttentionPolicy", env, n_critics=2, n_quantiles=32, policy_kwargs=policy_kwargs, **common)
    if name == "SAC":
        return SAC("MlpPolicy", env, policy_kwargs=NET, **common)
    if name == "TQC (5x25)":
        return TQC("MlpPolicy", env, policy_kwargs=dict(n_critics=5, n_quantiles=25, **NET), **common)
    if name == "DSAC (2x32)":
        return DSAC("MlpPolicy", env, n_critics=2, n_quantiles=32, policy_kwargs=NET, **common)
    if name in ("USDC (5x32, priors)", PREVIOUS):
        return USDC("MlpPolicy", env, n_critics=5, n_quantiles=32, prior_scale=1.0, policy_kwargs=NET, **common)
    if name == "USDC (5x32, priors [256, 256])":
        policy_kwargs = dict(prior_net_arch=None, **NET)
        return USDC("MlpPolicy", env, n_critics=5, n_quantiles=32, prior_scale=1.0, policy_kwargs=policy_kwargs, **common)
    if name == "USDC (5x32, no priors)":
        return USDC("MlpPolicy", env, n_critics=5, n_quantiles=32, prior_scale=0.0, policy_kwargs=NET, **common)
    raise KeyError(name)


def fill(model, n: int = 5000, action_scale: float = 1.0) -> None:
    """Random transitions (actions uniform, times ``action_scale``), so that every algorithm trains on the same data."""
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, [""]))
    env = model.env
    obs = env.reset()
    for _ in range(n):
        action = action_scale * np.array([env.action_space.sample()])
        new_obs, reward, done, infos = env.step(action)
        model.replay_buffer.add(obs, new_obs, model.policy.scale_action(action), reward, done, infos)
        obs = new_obs


def code_of(model) -> contextlib.AbstractContextManager:
    """The code a model is timed with: the previous loss or attention for the rows that time them."""
    if model is MODELS.get(PREVIOUS):
        return previous_loss()
    if any(model is MODELS.get(name) for name in PREVIOUS_ATTENTION):
        return previous_attention()
    return contextlib.nullcontext()


def time_train(model, steps: int) -> float:
    with code_of(model):
        start = clock()
        model.train(gradient_steps=steps, batch_size=BATCH)
    return (clock() - start) / steps * 1e3


LOSSES: dict[str, Callable[[th.Tensor, th.Tensor], th.Tensor]] = {
    "loss fused": masked_quantile_huber_loss,
    "loss fused, previous": previous_masked_quantile_huber_loss,
    "loss unfused": quantile_huber_loss,
}


def time_loss(name: str, steps: int) -> float:
    """Forward and backward of one of ``LOSSES`` on (B=256, N=5, N_q=32) quantiles and a shared target."""
    current = th.randn(BATCH, 5, 32, requires_grad=True)
    target = th.randn(BATCH, 1, 32) * 3
    start = clock()
    for _ in range(steps):
        LOSSES[name](current, target).backward()
    return (clock() - start) / steps * 1e3


def time_compiled_loss(steps: int, rounds: int) -> tuple[float, float]:
    """
    ``torch.compile`` of :func:`loss_and_grad`: compile time (first call, seconds) and the median ms per call
    (forward and gradient, like the fused loss), checked against the fused loss.
    """
    current, target = th.randn(BATCH, 5, 32), th.randn(BATCH, 1, 32) * 3
    compiled = th.compile(loss_and_grad, dynamic=False)
    start = time.perf_counter()
    loss, _ = compiled(current, target)
    compile_s = time.perf_counter() - start  # wall-clock: the compiler runs in worker processes
    assert th.allclose(loss.mean(), masked_quantile_huber_loss(current, target), rtol=1e-5)
    per_round = []
    for _ in range(rounds):
        start = clock()
        for _ in range(steps):
            compiled(current, target)
        per_round.append((clock() - start) / steps * 1e3)
    return compile_s, statistics.median(per_round)


def time_actor_step(model, steps: int) -> float:
    start = clock()
    for _ in range(steps):
        data = model.replay_buffer.sample(BATCH)
        actions_pi, log_prob = model.actor.action_log_prob(data.observations)
        loss = (0.1 * log_prob - model._actor_value(model.critic(data.observations, actions_pi))).mean()
        model.actor.optimizer.zero_grad()
        loss.backward(inputs=list(model.actor.parameters()))  # as DSAC.train()
        model.actor.optimizer.step()
    return (clock() - start) / steps * 1e3


def auroc(familiar: np.ndarray, unfamiliar: np.ndarray) -> float:
    """Probability that an unfamiliar value is larger than a familiar one (ties count half)."""
    greater = (unfamiliar[:, None] > familiar[None, :]).mean()
    return float(greater + 0.5 * (unfamiliar[:, None] == familiar[None, :]).mean())


def ood_check(gradient_steps: int, n_transitions: int = 3000) -> None:
    """sigma_EU of familiar vs unfamiliar Pendulum states, for each prior size (see the module docstring)."""
    print(
        f"\n| priors of USDC (MlpPolicy [256, 256], {gradient_steps} gradient steps) | sigma_EU familiar | "
        "unfamiliar | ratio | AUROC |\n|---|---|---|---|---|"
    )
    for label, prior_scale, prior_net_arch in [("[256, 256]", 1.0, None), ("[64, 64]", 1.0, [64, 64]), ("none", 0.0, None)]:
        env = gym.make("Pendulum-v1")
        policy_kwargs = dict(prior_net_arch=prior_net_arch, **NET)
        model = USDC("MlpPolicy", env, prior_scale=prior_scale, policy_kwargs=policy_kwargs, batch_size=BATCH, seed=0)
        fill(model, n_transitions, action_scale=0.25)  # weak torques: the pendulum never swings fast
        model.train(gradient_steps=gradient_steps, batch_size=BATCH)
        familiar = model.replay_buffer.observations[:n_transitions, 0]
        actions = model.policy.unscale_action(model.replay_buffer.actions[:n_transitions, 0])
        # the upper half of the circle at 5-8 rad/s: more energy than any start (|speed| <= 1) and weak torques give
        rng = np.random.default_rng(0)
        theta = rng.choice([-1.0, 1.0], n_transitions) * rng.uniform(2 * np.pi / 3, np.pi, n_transitions)
        speed = rng.choice([-1.0, 1.0], n_transitions) * rng.uniform(5.0, 8.0, n_transitions)
        unfamiliar = np.stack([np.cos(theta), np.sin(theta), speed], axis=1).astype(np.float32)
        seen = model.predict_uncertainty(familiar, actions).sigma_eu
        unseen = model.predict_uncertainty(unfamiliar, actions).sigma_eu
        ratio = unseen.mean() / seen.mean()
        print(f"| {label} | {seen.mean():.3f} | {unseen.mean():.3f} | {ratio:.2f} | {auroc(seen, unseen):.3f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20, help="gradient steps per round")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--clock", choices=list(CLOCKS), default="wall", help="wall-clock or process CPU time")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of the loss (and its compile time)")
    parser.add_argument("--ood", type=int, metavar="STEPS", help="only the sigma_EU check, after STEPS gradient steps")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    global clock
    clock = CLOCKS[args.clock]
    if args.ood:
        ood_check(args.ood)
        return

    names = [
        "SAC",
        "TQC (5x25)",
        "DSAC (2x32)",
        "USDC (5x32, priors)",
        "USDC (5x32, priors [256, 256])",
        PREVIOUS,
        "USDC (5x32, no priors)",
    ]
    attention_names = [
        "USDC AttentionPolicy",
        "USDC AttentionPolicy, no LayerNorm",
        "USDC AttentionPolicy, layout before",
        PREVIOUS_ATTENTION[0],
        "DSAC AttentionPolicy",
        "DSAC AttentionPolicy, no LayerNorm",
        "DSAC AttentionPolicy, layout before",
        PREVIOUS_ATTENTION[1],
    ]
    MODELS.update({name: make(name) for name in names + attention_names})
    for model in MODELS.values():
        fill(model)
        with code_of(model):
            model.train(gradient_steps=3, batch_size=BATCH)  # warm-up
    times: dict[str, list[float]] = {name: [] for name in names + attention_names}
    extra: dict[str, list[float]] = {name: [] for name in [*LOSSES, "USDC actor step"]}
    for _ in range(args.rounds):
        for name, model in MODELS.items():
            times[name].append(time_train(model, args.steps))
        for name in LOSSES:
            extra[name].append(time_loss(name, args.steps))
        extra["USDC actor step"].append(time_actor_step(MODELS["USDC (5x32, priors)"], args.steps))

    med = {name: statistics.median(v) for name, v in {**times, **extra}.items()}
    sac = med["SAC"]
    print(
        f"torch {th.__version__}, {args.threads} threads, {args.clock} clock, batch {BATCH}, net [256, 256], "
        f"median of {args.rounds} rounds of {args.steps} steps"
    )
    print("\n| algorithm | ms / gradient step | x SAC |\n|---|---|---|")
    for name in names:
        print(f"| {name} | {med[name]:.1f} | {med[name] / sac:.2f} |")
    print("\n| AttentionPolicy (batch 256, 32 quantiles) | ms / gradient step | x as before |\n|---|---|---|")
    for name in attention_names:
        before = med[PREVIOUS_ATTENTION[0] if name.startswith("USDC") else PREVIOUS_ATTENTION[1]]
        print(f"| {name} | {med[name]:.1f} | {med[name] / before:.2f} |")
    usdc = med["USDC (5x32, priors)"]
    print("\n| part of the USDC update | ms | share |\n|---|---|---|")
    prior = usdc - med["USDC (5x32, no priors)"]
    print(f"| prior networks (with - without) | {prior:.1f} | {prior / usdc:.0%} |")
    print(f"| quantile loss fwd+bwd (fused) | {med['loss fused']:.1f} | {med['loss fused'] / usdc:.0%} |")
    print(f"| actor step | {med['USDC actor step']:.1f} | {med['USDC actor step'] / usdc:.0%} |")
    print("\n| quantile-Huber loss (B=256, N=5, N_q=32), fwd+bwd | ms | x fused |\n|---|---|---|")
    print(f"| fused, chunked (current) | {med['loss fused']:.2f} | 1.00 |")
    print(f"| fused, previous | {med['loss fused, previous']:.2f} | {med['loss fused, previous'] / med['loss fused']:.2f} |")
    print(f"| unfused (sb3-contrib) | {med['loss unfused']:.2f} | {med['loss unfused'] / med['loss fused']:.2f} |")
    if args.compile:
        compile_s, compiled_ms = time_compiled_loss(args.steps, args.rounds)
        ratio = compiled_ms / med["loss fused"]
        print(f"| torch.compile (compile time {compile_s:.1f} s) | {compiled_ms:.2f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
