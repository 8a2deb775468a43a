"""Online dispatching rules (``dispatch``: re-plan on expected times; ``dispatch_greedy``:
the textbook rule)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from hrc_torchrl.problem.assembly import COBOT, OPERATOR
from hrc_torchrl.schedulers.base import Scheduler
from hrc_torchrl.sim.makespan_estimate import MakespanPotential, tie_break_rank


# ---- online dispatching -----------------------------------------------------------------------
class DispatchScheduler(Scheduler):
    """Online, non-learning rule: re-plan on expected times at every decision (``rule="replan"``).

    At each decision the agent being decided for scores every valid task ``j`` by the makespan
    the *nominal* problem would still have if it started ``j`` now and the remaining unstarted
    common tasks were then split optimally between the agents::

        est(j) = min over splits S of the remaining common tasks of
                 max(F_c' + L_c' + sum_{i not in S} c_i,  F_o' + L_o' + sum_{i in S} mu_i)

    where ``F`` is each agent's expected free time (the cobot's exactly, from its fixed times;
    the operator's as max(start + mean, now) for its task in progress), ``L`` its remaining
    exclusive work (cobot times / operator expected times ``mu``) and the prime marks the effect
    of assigning ``j``. ``mu`` is ``operator_means`` if given (the evaluation passes the
    scenario model's true expectation, :func:`~hrc_torchrl.problem.operator_models.expected_durations`:
    a scheduler may know the distribution, not the draws), else the assembly's nominal means.
    It takes the task of least ``est``; ties go to exclusive tasks first (they
    must be done by this agent anyway, so committing a common task is *deferred* until more of
    the operator's actual pace is known), then to the longest task. Every split is enumerated
    vectorised (``2^k`` for ``k`` common tasks), so the rule is the certainty-equivalent optimum
    re-solved at every event: when the operator runs slow, the remaining common tasks shift to
    the cobot, and vice versa, which a fixed list cannot do. Precedence is respected through the
    action mask but ignored in ``est`` (a load-balance estimate).

    ``rule="greedy"`` is the textbook alternative kept for comparison (the evaluation's
    ``dispatch_greedy``): exclusive tasks first, longest first, then common tasks longest first,
    taken by whichever agent frees first.

    With the wait action (``env.waiting``, docs/waiting.md) ``replan`` also scores waiting: the
    agent idles until the other (busy) agent's expected free time, then the remaining work is
    split optimally (:meth:`~hrc_torchrl.sim.makespan_estimate.MakespanPotential.wait_left`); it
    waits where that estimate is strictly less (by more than 1e-6 min) than every valid task's
    ``est``. Without the wait action its decisions are those of the paper's MDP, unchanged.
    ``greedy`` never waits.

    In the stress setup both rules rest at an iteration boundary while Λ ≥ Λ* (like
    ``static_rest``). The rule reads env state a real controller has (done / in-progress tasks,
    start times, the clock), never the sampled operator durations.
    """

    RULES = ("replan", "greedy")

    def __init__(self, rule: str = "replan", *, rest_at_threshold: bool = True,
                 max_enum_common: int = 12, operator_means: Sequence[float] | None = None,
                 name: str = "dispatch"):
        if rule not in self.RULES:
            raise ValueError(f"dispatch rule: expected one of {list(self.RULES)}, got {rule!r}")
        self.name = name
        self.rule = rule
        self.operator_means = None if operator_means is None else list(operator_means)
        self.rest_at_threshold = rest_at_threshold
        self.max_enum_common = max_enum_common

    def reset(self, env) -> None:
        super().reset(env)
        asm, dev = env.assembly, env.device
        self.cob = env.cobot_time.double()  # [T], 0 where the cobot cannot work
        means = self.operator_means if self.operator_means is not None else asm.operator_means()
        if len(means) != asm.num_tasks:
            raise ValueError(f"dispatch: operator_means has {len(means)} entries, the assembly "
                             f"{asm.num_tasks} tasks")
        mu = torch.tensor(means, dtype=torch.float64, device=dev)
        self.mu = torch.nan_to_num(mu, nan=0.0)  # [T]
        feas = env.feasible  # [2, T]
        self.common = feas[COBOT] & feas[OPERATOR]
        self.dur = torch.stack([self.cob, self.mu])  # [2, T] expected durations by agent
        self.rank = tie_break_rank(self.dur, (~self.common).double())  # [2, T]
        k = len(asm.common_tasks)
        self.enumerate = self.rule == "replan" and k <= self.max_enum_common
        if self.rule == "replan" and not self.enumerate:
            raise ValueError(f"dispatch replan: {k} common tasks exceed max_enum_common="
                             f"{self.max_enum_common}; use rule=greedy or raise the limit")
        if self.enumerate:
            self.estimate = MakespanPotential(env, self.mu.tolist(), max_common=k)

    def _replan_scores(self, td: TensorDictBase) -> torch.Tensor:
        """est(j) for every action [N, A] (minutes left after assigning j; inf where invalid or
        rest): :meth:`~hrc_torchrl.sim.makespan_estimate.MakespanPotential.candidate_left`."""
        mask = td["action_mask"]
        est = self.estimate.candidate_left(td["agent"], mask[:, 1:])
        scores = torch.full(mask.shape, math.inf, dtype=torch.float64, device=mask.device)
        scores[:, 1:] = torch.where(mask[:, 1:], est, torch.full_like(est, math.inf))
        return scores

    def _wait_better(self, td: TensorDictBase, best: torch.Tensor) -> torch.Tensor:
        """[N] bool: waiting is valid, the other agent is busy, and waiting's estimate is
        strictly below ``best [N]`` (the least ``est`` of a valid task)."""
        state, agent = self.env.state, td["agent"]
        other_busy = state["busy"].gather(1, (1 - agent).unsqueeze(-1)).squeeze(-1) >= 0
        ok = td["action_mask"][:, 0] & ~state["at_boundary"] & ~state["terminated"] & other_busy
        if not bool(ok.any()):
            return ok
        return ok & (self.estimate.wait_left(agent) < best - 1e-6)

    def act(self, td: TensorDictBase) -> torch.Tensor:
        mask, agent = td["action_mask"], td["agent"]
        N = mask.shape[0]
        task_ok = mask[:, 1:]
        rank = torch.index_select(self.rank, 0, agent)  # [N, T] exclusive first, then longest
        if self.rule == "replan":
            est = self._replan_scores(td)[:, 1:]
            best = est.min(-1, keepdim=True).values
            tied = task_ok & (est <= best + 1e-6)
        else:
            tied = task_ok
        key = tied.double() * 4.0 + rank  # lexicographic: tied > exclusive > longest
        key = torch.where(task_ok, key, torch.full_like(key, -math.inf))
        action = key.argmax(-1) + 1
        action = torch.where(task_ok.any(-1), action, torch.zeros(N, dtype=torch.long,
                                                                   device=mask.device))
        if self.rule == "replan" and self.env.wait_enabled:
            action = torch.where(self._wait_better(td, best.squeeze(-1)),
                                 torch.zeros_like(action), action)
        if self.rest_at_threshold:
            action = torch.where(self._rest_now(td), torch.zeros_like(action), action)
        return action
