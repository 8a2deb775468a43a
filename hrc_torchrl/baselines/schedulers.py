"""Schedulers compared in evaluation (SPEC §6), behind one batched interface.

A scheduler is an object with

- ``reset(env)``: bind to a (batched) :class:`~hrc_torchrl.env.HRCSchedulingEnv` right after
  ``env.reset()``; it may keep references to env *state* (done / in-progress tasks, the clock,
  the iteration boundary flag, the assembly and the nominal times) but never to the sampled
  operator durations (``env.op_times``, ``env.busy_end``), which a real scheduler does not know;
- ``act(td) -> LongTensor [N]``: one action per env for the observation tensordict the env just
  returned (it reads ``td["action_mask"]``, ``td["agent"]`` and ``td["observation"]``);
- ``needs_idle``: True for open-loop list schedulers, which must run in an env built with
  ``allow_idle=True`` (action 0 = wait for the next completion);
- ``obs_mode``: the observation layout the scheduler requires (``None``: any).

Every ``act`` is vectorised over the N envs (no Python loop over episodes).

Schedulers (names as in :data:`SCHEDULER_NAMES`):

- ``static`` :func:`static_scheduler` -- the paper's "optimal deterministic scheduler";
- ``static_rest`` -- ``static`` plus rest at every iteration boundary while Λ ≥ Λ*;
- ``static_saa`` :func:`saa_allocation` -- the best fixed allocation for the true distribution;
- ``dispatch`` :class:`DispatchScheduler` -- online re-planning on expected times;
- ``dispatch_greedy`` -- :class:`DispatchScheduler` with ``rule="greedy"`` (the textbook rule);
- ``rollout`` :class:`~hrc_torchrl.baselines.rollout.RolloutScheduler` -- ``dispatch`` with a
  one-step Monte Carlo look-ahead (the headroom above ``dispatch``; setup 1, costly);
- ``random`` :class:`RandomScheduler` -- uniform over valid actions;
- ``rl`` :class:`PolicyScheduler` -- any TorchRL policy module, run deterministically;
- ``clairvoyant`` :class:`Clairvoyant` -- not a policy: the per-folder optimum with the sampled
  times known (a lower bound on every scheduler's makespan, folder by folder).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from hrc_torchrl.assembly import COBOT, OPERATOR, Assembly
from hrc_torchrl.baselines.solver import (
    MAX_ENUM_COMMON,
    Schedule,
    _subset_sums,
    clairvoyant_makespans,
    execute_orders_batch,
    nominal_schedule,
    solve_fixed_allocation,
)
from hrc_torchrl.env.potential import MakespanPotential, tie_break_rank
from hrc_torchrl.operator_models import OperatorTimeModel

SCHEDULER_NAMES = ("static", "static_rest", "static_saa", "dispatch", "dispatch_greedy", "rollout",
                   "random", "clairvoyant", "rl")


class Scheduler:
    """Base class: see the module docstring for the interface."""

    name: str = "scheduler"
    needs_idle: bool = False
    obs_mode: str | None = None
    is_policy: bool = True

    def reset(self, env) -> None:
        self.env = env

    def act(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    # helpers shared by the stress-aware schedulers
    def _rest_now(self, td: TensorDictBase) -> torch.Tensor:
        """[N] bool: at an iteration boundary, rest is valid, and Λ ≥ Λ* (SPEC §6 static_rest)."""
        env = self.env
        if not env.stress_cfg.rest_enabled:
            return torch.zeros(td.batch_size, dtype=torch.bool, device=td.device)
        stress = td["observation"][:, env.obs_layout["stress"]].squeeze(-1)
        return env.at_boundary & td["action_mask"][:, 0] & (stress >= env.stress_cfg.threshold)


# ---- open-loop list schedulers ----------------------------------------------------------------
class ListScheduler(Scheduler):
    """Open-loop execution of fixed per-agent lists (allocation + order), every iteration.

    Each agent keeps a pointer into its list (one per env). When the env asks for agent ``a``,
    the scheduler assigns the task at ``a``'s pointer if the action mask allows it, and otherwise
    idles (action 0, which needs ``allow_idle=True``): the task is blocked by a predecessor that
    the other agent has not finished, or ``a``'s list is exhausted while the other agent's
    remaining (common) tasks are available. When both lists are exhausted the next decision
    belongs to the next iteration (or a new episode) and both pointers restart, so the same lists
    repeat every iteration (setup 2). With ``rest_at_threshold`` it rests (action 0) at every
    iteration boundary while Λ ≥ Λ* (``static_rest``).

    Under any operator times, the resulting makespan equals
    :func:`~hrc_torchrl.baselines.solver.execute_orders` of the same lists.
    """

    needs_idle = True

    def __init__(self, assembly: Assembly, cobot_order: Sequence[int],
                 operator_order: Sequence[int], *, name: str = "static",
                 rest_at_threshold: bool = False):
        self.assembly = assembly
        self.name = name
        self.orders = (tuple(int(i) for i in cobot_order), tuple(int(i) for i in operator_order))
        self.rest_at_threshold = rest_at_threshold
        listed = sorted(self.orders[0] + self.orders[1])
        if listed != list(range(assembly.num_tasks)):
            raise ValueError(f"{name}: the two lists must hold every task index exactly once, got "
                             f"{self.orders}")

    def reset(self, env) -> None:
        super().reset(env)
        if env.assembly.num_tasks != self.assembly.num_tasks:
            raise ValueError(f"{self.name}: lists built for {self.assembly.num_tasks} tasks, the "
                             f"env has {env.assembly.num_tasks}")
        if not env.allow_idle:
            raise ValueError(f"{self.name}: an open-loop list scheduler needs an env built with "
                             "allow_idle=True (make_env_from_cfg(..., allow_idle=True))")
        dev = env.device
        L = max(1, *(len(o) for o in self.orders))
        table = torch.full((2, L), -1, dtype=torch.long, device=dev)
        for a, order in enumerate(self.orders):
            table[a, :len(order)] = torch.tensor(order, dtype=torch.long, device=dev)
        self._table = table
        self._len = torch.tensor([len(o) for o in self.orders], dtype=torch.long, device=dev)
        self._ptr = torch.zeros(env.num_envs, 2, dtype=torch.long, device=dev)
        self._ar = torch.arange(env.num_envs, device=dev)

    def act(self, td: TensorDictBase) -> torch.Tensor:
        mask, agent, ar = td["action_mask"], td["agent"], self._ar
        restart = (self._ptr >= self._len).all(-1)
        self._ptr[restart] = 0
        rest = self._rest_now(td) if self.rest_at_threshold else torch.zeros_like(restart)
        p = self._ptr[ar, agent]
        has_next = p < self._len[agent]
        task = self._table[agent, p.clamp(max=self._table.shape[1] - 1)]
        action = torch.where(has_next, task + 1, torch.zeros_like(task))
        take = has_next & mask.gather(1, action.unsqueeze(-1)).squeeze(-1) & ~rest
        blocked = ~take & ~rest & self.env.at_boundary & ~self.env.terminated
        if bool(blocked.any()):
            # At a boundary the env offers rest, not idle: a list whose first task waits for the
            # other agent cannot be executed open-loop there.
            e = int(blocked.nonzero()[0, 0])
            who = ("cobot", "operator")[int(agent[e])]
            raise RuntimeError(
                f"{self.name}: at an iteration boundary (env {e}) the {who}'s next listed task "
                "is not available and the env does not allow idling at a boundary (only rest); "
                "reorder the lists so that the first decided agent can start at once")
        self._ptr[ar[take], agent[take]] += 1
        return torch.where(take, action, torch.zeros_like(action))


def static_scheduler(assembly: Assembly, *, rest_at_threshold: bool = False,
                     schedule: Schedule | None = None, **solver_kw) -> ListScheduler:
    """``static`` (``static_rest`` with ``rest_at_threshold``): the CP-SAT optimum of the nominal
    problem (:func:`~hrc_torchrl.baselines.solver.nominal_schedule`), executed open-loop."""
    sched = schedule or nominal_schedule(assembly, **solver_kw)
    return ListScheduler(assembly, sched.cobot_order, sched.operator_order,
                         name="static_rest" if rest_at_threshold else "static",
                         rest_at_threshold=rest_at_threshold)


# ---- sample average approximation -------------------------------------------------------------
@dataclass(frozen=True)
class SAAResult:
    """The SAA choice: common task indices given to the operator, the lists, the sample mean of
    the makespan (minutes) and how it was found; ``nominal_mean`` is the static lists' mean on
    the same sample."""

    operator_common: tuple[int, ...]
    cobot_order: tuple[int, ...]
    operator_order: tuple[int, ...]
    sample_mean: float
    nominal_mean: float
    samples: int
    method: str
    candidates: int


def _common_loads(assembly: Assembly, times: np.ndarray):
    common = list(assembly.common_tasks)
    cset = set(common)
    cob = np.asarray(assembly.cobot_times(), dtype=np.float64)
    cobot_only = math.fsum(cob[i] for i in assembly.cobot_tasks if i not in cset)
    op_only = times[:, [i for i in assembly.operator_tasks if i not in cset]].sum(axis=1)
    return common, cob, cobot_only, op_only


def _saa_enumerate(assembly: Assembly, times: np.ndarray) -> tuple[int, np.ndarray]:
    """Without precedence: mean makespan of every common-task allocation (mask m = set of common
    tasks given to the operator), ``[2^k]``; open-loop lists never idle then, so the makespan is
    max(cobot load, operator load) whatever the order."""
    common, cob, cobot_only, op_only = _common_loads(assembly, times)
    k = len(common)
    cobot_load = cobot_only + _subset_sums(cob[common])[::-1]
    total = np.zeros(1 << k, dtype=np.float64)
    rows = max(1, (1 << 22) >> k)
    for lo in range(0, times.shape[0], rows):
        op_load = op_only[lo:lo + rows, None] + _subset_sums(times[lo:lo + rows][:, common])
        total += np.maximum(cobot_load, op_load).sum(axis=0)
    return k, total / times.shape[0]


def _mask_to_tasks(common: Sequence[int], m: int) -> tuple[int, ...]:
    return tuple(c for j, c in enumerate(common) if m >> j & 1)


def saa_allocation(assembly: Assembly, operator_model: OperatorTimeModel, *, samples: int = 2000,
                   seed: int = 20_000, max_candidates: int = 256, time_limit_s: float = 2.0
                   ) -> SAAResult:
    """The fixed allocation (and order) minimising the sample-average makespan over ``samples``
    folders drawn from ``operator_model`` with ``seed`` (keep it disjoint from the evaluation and
    training seeds).

    - No precedence and at most ``MAX_ENUM_COMMON`` common tasks: all 2^k allocations of the
      common tasks are enumerated, vectorised over the sample (exact SAA optimum; the order within
      a list is irrelevant then, lists are emitted in task-index order).
    - With precedence the order matters and the exact SAA problem is a stochastic scheduling
      problem; we restrict the search to "allocation + the nominal-optimal orders for that
      allocation" (CP-SAT with the allocation fixed, :func:`solve_fixed_allocation`), each
      candidate scored by batched list execution on the whole sample. All 2^k allocations are
      tried when 2^k <= ``max_candidates``; otherwise a best-improvement single-flip local search
      starts from the nominal optimum's allocation.

    Setup 2 repeats the lists every iteration and folders are i.i.d., so minimising the mean per
    folder also minimises the mean total time (rests aside).
    """
    if not (isinstance(samples, int) and samples >= 1):
        raise ValueError(f"samples: expected a positive integer, got {samples!r}")
    gen = torch.Generator(device=operator_model.device).manual_seed(int(seed))
    times = operator_model.sample((samples,), gen).cpu().double().numpy()
    nominal = nominal_schedule(assembly)
    nominal_mean = float(execute_orders_batch(assembly, nominal.cobot_order,
                                              nominal.operator_order, times)[0].mean())
    common = list(assembly.common_tasks)
    if not assembly.precedence and len(common) <= MAX_ENUM_COMMON:
        k, means = _saa_enumerate(assembly, times)
        m = int(np.argmin(means))
        to_op = set(_mask_to_tasks(common, m))
        cobot = tuple(i for i in assembly.cobot_tasks if i not in to_op)
        operator = tuple(i for i in assembly.operator_tasks
                         if i not in set(common) or i in to_op)
        return SAAResult(tuple(sorted(to_op)), cobot, operator, float(means[m]), nominal_mean,
                         samples, "enumeration", 1 << k)

    means_nominal = assembly.operator_means()
    cache: dict[frozenset, tuple[float, Schedule]] = {}

    def score(to_op: frozenset) -> float:
        if to_op not in cache:
            sched = solve_fixed_allocation(assembly, sorted(to_op), means_nominal,
                                           time_limit_s=time_limit_s)
            ms = execute_orders_batch(assembly, sched.cobot_order, sched.operator_order, times)[0]
            cache[to_op] = (float(ms.mean()), sched)
        return cache[to_op][0]

    k = len(common)
    if (1 << k) <= max_candidates:
        method = "enumeration of allocations, nominal CP-SAT orders"
        for m in range(1 << k):
            score(frozenset(_mask_to_tasks(common, m)))
    else:
        method = "single-flip local search from the nominal allocation, nominal CP-SAT orders"
        current = frozenset(i for i in nominal.operator_order if i in set(common))
        best = score(current)
        while True:
            flips = [current ^ {c} for c in common]
            vals = [score(f) for f in flips]
            j = int(np.argmin(vals))
            if vals[j] >= best - 1e-12:
                break
            current, best = flips[j], vals[j]
    to_op, (mean, sched) = min(cache.items(), key=lambda kv: kv[1][0])
    if nominal_mean <= mean:  # the nominal lists themselves are a candidate
        to_op = frozenset(i for i in nominal.operator_order if i in set(common))
        mean, sched = nominal_mean, nominal
    return SAAResult(tuple(sorted(to_op)), sched.cobot_order, sched.operator_order, mean,
                     nominal_mean, samples, method, len(cache))


def static_saa_scheduler(assembly: Assembly, operator_model: OperatorTimeModel, **kw
                         ) -> tuple[ListScheduler, SAAResult]:
    """``static_saa``: the :func:`saa_allocation` lists, executed open-loop like ``static``."""
    res = saa_allocation(assembly, operator_model, **kw)
    return ListScheduler(assembly, res.cobot_order, res.operator_order, name="static_saa"), res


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
    scenario model's true expectation, :func:`~hrc_torchrl.operator_models.expected_durations`:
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
        rest): :meth:`~hrc_torchrl.env.potential.MakespanPotential.candidate_left`."""
        mask = td["action_mask"]
        est = self.estimate.candidate_left(td["agent"])
        scores = torch.full(mask.shape, math.inf, dtype=torch.float64, device=mask.device)
        scores[:, 1:] = torch.where(mask[:, 1:], est, torch.full_like(est, math.inf))
        return scores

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
        if self.rest_at_threshold:
            action = torch.where(self._rest_now(td), torch.zeros_like(action), action)
        return action


# ---- random -----------------------------------------------------------------------------------
class RandomScheduler(Scheduler):
    """Uniform over the valid actions, from its own generator (re-seeded at every ``reset``)."""

    name = "random"

    def __init__(self, seed: int = 30_000):
        self.seed = int(seed)

    def reset(self, env) -> None:
        super().reset(env)
        self.gen = torch.Generator(device=env.device).manual_seed(self.seed)

    def act(self, td: TensorDictBase) -> torch.Tensor:
        mask = td["action_mask"]
        noise = torch.rand(mask.shape, generator=self.gen, device=mask.device)
        return noise.masked_fill(~mask, -1.0).argmax(-1)


# ---- learned policy ---------------------------------------------------------------------------
class PolicyScheduler(Scheduler):
    """Wraps a TorchRL policy module (reads ``observation`` and ``action_mask``, writes
    ``action``: an index ``[N]`` or a one-hot ``[N, A]``), run under
    ``set_exploration_type(DETERMINISTIC)`` and ``torch.no_grad()``.

    ``obs_mode`` is the observation layout it was trained on; the runner builds its env with it.
    """

    def __init__(self, policy: Callable[[TensorDictBase], TensorDictBase], *,
                 obs_mode: str = "paper", name: str = "rl"):
        self.policy = policy
        self.obs_mode = obs_mode
        self.name = name

    def act(self, td: TensorDictBase) -> torch.Tensor:
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        if hasattr(self.policy, "eval"):
            self.policy.eval()
        inp = td.select("observation", "action_mask", "agent", strict=False).clone(False)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.policy(inp)
        action = out["action"]
        if action.dim() == 2 and action.shape[-1] == td["action_mask"].shape[-1]:
            action = action.long().argmax(-1)  # one-hot action spec
        return action.reshape(td.batch_size).long()


# ---- clairvoyant bound ------------------------------------------------------------------------
class Clairvoyant:
    """Per-folder exact optimum with the sampled operator times known in advance (setup 1).

    Not an env policy (``is_policy = False``): :meth:`solve` takes the times ``[E, 1, T]`` and
    returns ``(makespans [E] float64, optimal [E] bool)``; ``optimal`` is False where the CP-SAT
    time limit stopped the solver (only possible with precedence or many common tasks).
    """

    name = "clairvoyant"
    is_policy = False
    needs_idle = False
    obs_mode = None

    def __init__(self, time_limit_s: float = 10.0):
        self.time_limit_s = float(time_limit_s)

    def solve(self, assembly: Assembly, op_times: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        if op_times.dim() != 3 or op_times.shape[1] != 1:
            raise ValueError("clairvoyant: setup 1 only (one folder per episode); got op_times of "
                             f"shape {tuple(op_times.shape)}")
        return clairvoyant_makespans(assembly, op_times[:, 0].cpu().double().numpy(),
                                     time_limit_s=self.time_limit_s)
