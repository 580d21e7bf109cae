"""Milliseconds per gradient step: SAC vs sb3-contrib TQC vs USDC (and DSAC), side by side in one run.

Same net_arch [256, 256], batch 256, Pendulum-v1, replay buffer pre-filled with random transitions. Every
algorithm is timed in interleaved rounds (median over rounds) so that load on the machine hits all alike.
Also reports the share of the USDC update spent in the prior networks, in the quantile loss and in the actor
step, and the quantile-Huber loss alone: the current fused and chunked form, the previous fused form (kept here as
``_PreviousPairwiseQuantileHuber``, so that "USDC, previous loss" times the update before the chunked loss in the
same run) and sb3-contrib's unfused (autograd) form. ``--compile`` also times ``torch.compile`` of the same loss
maths and its compile time (not used by the package: see ``benchmarks/RESULTS.md``).

``--clock cpu`` measures the process's CPU time instead of wall-clock time: with ``--threads 1`` this is the time the
update itself took, whatever else runs on a shared machine (with more threads it adds up their CPU times).

    python benchmarks/update_speed.py [--rounds 5] [--steps 20] [--threads 2] [--clock wall] [--compile]
"""

from __future__ import annotations

import argparse
import contextlib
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
from sb3_usdc.common.quantiles import masked_quantile_huber_loss, quantile_midpoints

BATCH = 256
NET = dict(net_arch=[256, 256])
PREVIOUS = "USDC (5x32, priors), previous loss"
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
    env = gym.make("Pendulum-v1")
    common = dict(batch_size=BATCH, learning_starts=0, buffer_size=20_000, seed=0, device="cpu")
    if name == "SAC":
        return SAC("MlpPolicy", env, policy_kwargs=NET, **common)
    if name == "TQC (5x25)":
        return TQC("MlpPolicy", env, policy_kwargs=dict(n_critics=5, n_quantiles=25, **NET), **common)
    if name == "DSAC (2x32)":
        return DSAC("MlpPolicy", env, n_critics=2, n_quantiles=32, policy_kwargs=NET, **common)
    if name in ("USDC (5x32, priors)", PREVIOUS):
        return USDC("MlpPolicy", env, n_critics=5, n_quantiles=32, prior_scale=1.0, policy_kwargs=NET, **common)
    if name == "USDC (5x32, no priors)":
        return USDC("MlpPolicy", env, n_critics=5, n_quantiles=32, prior_scale=0.0, policy_kwargs=NET, **common)
    raise KeyError(name)


def fill(model, n: int = 5000) -> None:
    """Random transitions, so that every algorithm trains on the same kind of data."""
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, [""]))
    env = model.env
    obs = env.reset()
    for _ in range(n):
        action = np.array([env.action_space.sample()])
        new_obs, reward, done, infos = env.step(action)
        model.replay_buffer.add(obs, new_obs, model.policy.scale_action(action), reward, done, infos)
        obs = new_obs


def time_train(model, steps: int) -> float:
    context = previous_loss() if model is MODELS.get(PREVIOUS) else contextlib.nullcontext()
    with context:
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20, help="gradient steps per round")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--clock", choices=list(CLOCKS), default="wall", help="wall-clock or process CPU time")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of the loss (and its compile time)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    global clock
    clock = CLOCKS[args.clock]

    names = ["SAC", "TQC (5x25)", "DSAC (2x32)", "USDC (5x32, priors)", PREVIOUS, "USDC (5x32, no priors)"]
    MODELS.update({name: make(name) for name in names})
    for model in MODELS.values():
        fill(model)
        with previous_loss() if model is MODELS[PREVIOUS] else contextlib.nullcontext():
            model.train(gradient_steps=3, batch_size=BATCH)  # warm-up
    times: dict[str, list[float]] = {name: [] for name in names}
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
