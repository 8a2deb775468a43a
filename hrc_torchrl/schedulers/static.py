"""Open-loop schedulers: fixed per-agent lists executed as they are (``static``,
``static_rest``) and the sample-average-approximation allocation (``static_saa``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import OperatorTimeModel
from hrc_torchrl.schedulers.base import Scheduler
from hrc_torchrl.schedulers.solver import (
    MAX_ENUM_COMMON,
    Schedule,
    execute_orders_batch,
    nominal_schedule,
    solve_fixed_allocation,
    subset_sums,
)


# ---- open-loop list schedulers ----------------------------------------------------------------
class ListScheduler(Scheduler):
    """Open-loop execution of fixed per-agent lists (allocation + order), every iteration.

    Each agent keeps a pointer into its list (one per env). When the env asks for agent ``a``,
    the scheduler assigns the task at ``a``'s pointer if the action mask allows it, and otherwise
    waits (action 0; the env must have ``problem.waiting``): the task is blocked by a predecessor that
    the other agent has not finished, or ``a``'s list is exhausted while the other agent's
    remaining (common) tasks are available. When both lists are exhausted the next decision
    belongs to the next iteration (or a new episode) and both pointers restart, so the same lists
    repeat every iteration (setup 2). With ``rest_at_threshold`` it rests (action 0) at every
    iteration boundary while Λ ≥ Λ* (``static_rest``).

    Under any operator times, the resulting makespan equals
    :func:`~hrc_torchrl.schedulers.solver.execute_orders` of the same lists.
    """

    waiting = True  # run in an env with the wait action (docs/waiting.md)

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
        if not env.wait_enabled:
            raise ValueError(f"{self.name}: an open-loop list scheduler needs an env with the "
                             "wait action (env.waiting=true, Problem(waiting=True))")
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
        state = self.env.state
        blocked = ~take & ~rest & state["at_boundary"] & ~state["terminated"]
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
    problem (:func:`~hrc_torchrl.schedulers.solver.nominal_schedule`), executed open-loop."""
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
    cobot_load = cobot_only + subset_sums(cob[common])[::-1]
    total = np.zeros(1 << k, dtype=np.float64)
    rows = max(1, (1 << 22) >> k)
    for lo in range(0, times.shape[0], rows):
        op_load = op_only[lo:lo + rows, None] + subset_sums(times[lo:lo + rows][:, common])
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
