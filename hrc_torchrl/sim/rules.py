"""The stress, rest and reward rules of docs/model.md §4–§5, written once for both simulators.

Every function takes either scalars (Python or NumPy ``float32``/``bool``: the Gymnasium env) or
torch tensors of one shape (the batched env, one entry per env) and returns the same kind, with
the same float32 roundings either way: the two envs call these and stay bit-identical. Stress
``Λ`` is in [0, 1]; durations, clocks and rewards are in minutes.
"""

from __future__ import annotations

import math
from typing import TypeVar

import torch

from hrc_torchrl.problem.assembly import OPERATOR
from hrc_torchrl.problem.settings import RewardConfig, StressConfig

X = TypeVar("X")  # a float32 scalar or tensor


def _at_most(x: X, high: float) -> X:
    if isinstance(x, torch.Tensor):
        return x.clamp(max=high)
    return type(x)(high) if x > high else x


def _at_least(x: X, low: float) -> X:
    if isinstance(x, torch.Tensor):
        return x.clamp(min=low)
    return type(x)(low) if x < low else x


def _where(cond, a, b):
    """``a`` where ``cond`` else ``b``; ``a`` may be a Python float (broadcast to ``b``)."""
    if isinstance(cond, torch.Tensor):
        if not isinstance(a, torch.Tensor):
            a = torch.full_like(b, a)
        return torch.where(cond, a, b)
    return type(b)(a) if cond else b


def work_stresses(agent, stress: StressConfig):
    """Whether an assignment to ``agent`` (0 = cobot, 1 = operator) adds stress: the operator's
    work always, the cobot's with ``source="both"`` (eq. 1). Bool, like ``agent == 1``."""
    return (agent == OPERATOR) | (stress.source == "both")


def fatigued_duration(duration: X, level: X, fatigue: float) -> X:
    """The operator's duration when assigned at stress Λ = ``level``: ``duration * exp(fatigue Λ)``
    (docs/populations.md §2; ``fatigue = 0``: unchanged). The factor is computed in float64 and
    rounded to float32, so scalars and tensors give the same float32 bits."""
    if fatigue == 0.0:
        return duration
    if isinstance(duration, torch.Tensor):
        return duration * torch.exp(level.double() * fatigue).to(duration.dtype)
    return duration * type(duration)(math.exp(float(level) * fatigue))


def stress_after_work(level: X, duration: X, stress: StressConfig) -> X:
    """Λ after assigning ``duration`` minutes of stressing work: ``min(1, Λ + λ Δ)`` (eq. 1)."""
    return _at_most(level + stress.rate * duration, 1.0)


def stress_after_rest(level: X, stress: StressConfig) -> X:
    """Λ after one rest: ``(1 - η) Λ`` (``rest_mode="scale"``) or ``max(0, Λ - η)``
    (``"subtract"``) (eq. 2). A rest also advances the clock by ``rest_minutes``."""
    if stress.rest_mode == "scale":
        return level * (1.0 - stress.eta)
    return _at_least(level - stress.eta, 0.0)


def rest_allowed(at_boundary, consecutive_rests, stress: StressConfig):
    """Whether action 0 may rest: the rest model is on (:attr:`StressConfig.rest_enabled`), the
    state is an iteration boundary, and fewer than ``max_consecutive_rests`` rests were taken in a
    row. Bool, like ``at_boundary``."""
    if not stress.rest_enabled:
        return at_boundary & False
    return at_boundary & (consecutive_rests < stress.max_consecutive_rests)


def above_threshold(level, stress: StressConfig):
    """Whether Λ counts as a step above the threshold (``Λ ≥ Λ*``; never without the stress
    model). Bool, like ``level >= Λ*``."""
    return (level >= stress.threshold) & stress.enabled


def threshold_penalty(level: X, reward: RewardConfig) -> X:
    """The ``stress`` reward's penalty ``β (Λ' - Λ*) 1{Λ' ≥ Λ*}`` (0 below the threshold)."""
    return reward.beta * (level - reward.threshold) * (level >= reward.threshold)


def step_reward(reward: RewardConfig, *, elapsed: X, duration: X, rest, rest_minutes: float,
                stress_after: X) -> X:
    """The reward of one decision step (§5), before any shaping.

    ``elapsed``: minutes the clock advanced during the step; ``duration``: the assigned task's
    duration (ignored where ``rest``); ``rest``: whether the step was a rest, which lasts
    ``rest_minutes``; ``stress_after``: Λ' after the assignment or rest (before the clock
    advanced). ``elapsed``: ``-elapsed``; ``task_duration``: ``-duration`` (a rest:
    ``-rest_minutes``); ``stress``: its ``base`` reward minus :func:`threshold_penalty`."""
    base = reward.base if reward.kind == "stress" else reward.kind
    if base == "elapsed":
        r = -elapsed
    else:
        r = -_where(rest, rest_minutes, duration)
    if reward.kind == "stress":
        r = r - threshold_penalty(stress_after, reward)
    return r
