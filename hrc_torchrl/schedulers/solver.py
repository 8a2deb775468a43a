"""Exact two-agent scheduling of one assembly (folder): CP-SAT, list execution, enumeration.

This module owns:

- :class:`Schedule`: an allocation and per-agent execution order, with its start/end times;
- :func:`execute_orders`: open-loop list execution of fixed per-agent orders;
- :func:`solve_schedule` / :func:`nominal_schedule`: the exact optimum by OR-Tools CP-SAT;
- :func:`clairvoyant_makespans`: the per-episode optimum for a batch of sampled operator times;
- :func:`brute_force_makespan`: exhaustive enumeration for tiny assemblies (a cross-check only).

Model: the cobot (agent 0) and the operator (agent 1) work in parallel from time 0; every task is
done exactly once, by one agent allowed to do it; an agent does one task at a time; a precedence
pair ``(a, b)`` requires ``end(a) <= start(b)``; the makespan is the time the last task ends.

Units and shapes: all times are minutes, float64. Tasks are the assembly's indices ``0..T-1``.
``operator_times`` has shape ``[T]`` (``[E, T]`` for a batch of E episodes), NaN where the
operator cannot do the task; cobot durations are the assembly's fixed cobot times.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hrc_torchrl.problem.assembly import AGENT_NAMES, COBOT, OPERATOR, Assembly

if TYPE_CHECKING:  # imported where a model is built: OR-Tools takes ~0.4 s to import
    from ortools.sat.python import cp_model

MAX_ENUM_COMMON = 20  # clairvoyant fast path: enumerate 2^k allocations up to this many common tasks
MAX_BRUTE_TASKS = 7
_ENUM_CHUNK_ELEMS = 1 << 22  # rows x allocations held at once by the enumeration (32 MB float64)
_SEED = 0

Orders = tuple[tuple[int, ...], tuple[int, ...]]


@dataclass(frozen=True)
class Schedule:
    """A two-agent schedule. Times in minutes; ``start``/``end`` are indexed by task index."""

    makespan: float
    cobot_order: tuple[int, ...]
    operator_order: tuple[int, ...]
    start: tuple[float, ...]
    end: tuple[float, ...]
    optimal: bool
    status: str

    @property
    def orders(self) -> Orders:
        """``(cobot_order, operator_order)``, indexable by agent (COBOT=0, OPERATOR=1)."""
        return self.cobot_order, self.operator_order

    @property
    def agent_of(self) -> tuple[int, ...]:
        """The agent (COBOT=0 / OPERATOR=1) doing each task index."""
        agent = [COBOT] * len(self.start)
        for i in self.operator_order:
            agent[i] = OPERATOR
        return tuple(agent)


# ---- validation and shared data -------------------------------------------------------------
def _label(assembly: Assembly, i: int) -> str:
    return f"task index {i} (id {assembly.tasks[i].id})"


def _check_operator_times(assembly: Assembly, operator_times: Sequence[float] | np.ndarray
                          ) -> np.ndarray:
    """Return ``operator_times`` as float64 ``[T]``; finite and >= 0 wherever the operator may work."""
    t = np.asarray(operator_times, dtype=np.float64)
    n = assembly.num_tasks
    if t.shape != (n,):
        raise ValueError(f"operator_times: expected shape ({n},) (one time per task index, NaN "
                         f"where the operator cannot do the task), got shape {t.shape}")
    op = np.asarray(assembly.operator_tasks, dtype=np.intp)
    bad = op[~(np.isfinite(t[op]) & (t[op] >= 0))]
    if bad.size:
        shown = ", ".join(f"{_label(assembly, int(i))} = {t[i]!r}" for i in bad[:5])
        raise ValueError("operator_times: expected a finite non-negative time (minutes) for every "
                         f"task the operator may do; got {shown}")
    return t


def _durations(assembly: Assembly, operator_times: np.ndarray) -> np.ndarray:
    """Durations ``[2, T]`` by (agent, task index); NaN where the agent cannot do the task."""
    dur = np.full((2, assembly.num_tasks), np.nan)
    dur[COBOT] = assembly.cobot_times()
    op = list(assembly.operator_tasks)
    dur[OPERATOR, op] = operator_times[op]
    return dur


def _predecessors(assembly: Assembly) -> list[tuple[int, ...]]:
    preds: list[list[int]] = [[] for _ in range(assembly.num_tasks)]
    for a, b in assembly.precedence:
        preds[b].append(a)
    return [tuple(p) for p in preds]


def _topological_rank(assembly: Assembly) -> list[int]:
    """Rank of each task in a deterministic topological order (smallest ready index first)."""
    n = assembly.num_tasks
    indeg = [0] * n
    succ: list[list[int]] = [[] for _ in range(n)]
    for a, b in assembly.precedence:
        succ[a].append(b)
        indeg[b] += 1
    ready = sorted(i for i in range(n) if indeg[i] == 0)
    rank = [0] * n
    for r in range(n):
        i = ready.pop(0)
        rank[i] = r
        for j in succ[i]:
            indeg[j] -= 1
            if indeg[j] == 0:
                ready.append(j)
        ready.sort()
    return rank


def _check_orders(assembly: Assembly, cobot_order: Sequence[int], operator_order: Sequence[int]
                  ) -> Orders:
    """Return the orders as int tuples, or raise ValueError naming the bad entry."""
    n = assembly.num_tasks
    allowed = (set(assembly.cobot_tasks), set(assembly.operator_tasks))
    orders: list[tuple[int, ...]] = []
    seen: dict[int, str] = {}
    for agent, order in ((COBOT, cobot_order), (OPERATOR, operator_order)):
        name = AGENT_NAMES[agent]
        out = []
        for i in order:
            if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
                raise ValueError(f"{name} order: expected task indices (int), got {i!r}")
            i = int(i)
            if not 0 <= i < n:
                raise ValueError(f"{name} order: task index {i} out of range 0..{n - 1}")
            if i not in allowed[agent]:
                raise ValueError(f"{name} order: the {name} may not do {_label(assembly, i)}")
            if i in seen:
                raise ValueError(f"{name} order: {_label(assembly, i)} is listed twice "
                                 f"(already in the {seen[i]} order)")
            seen[i] = name
            out.append(i)
        orders.append(tuple(out))
    missing = [i for i in range(n) if i not in seen]
    if missing:
        shown = ", ".join(_label(assembly, i) for i in missing)
        raise ValueError(f"orders: every task must be listed exactly once; missing {shown}")
    return orders[0], orders[1]


# ---- list execution ---------------------------------------------------------------------------
def _run_lists(orders: Orders, dur: list[list[float]], preds: list[tuple[int, ...]]
               ) -> tuple[list[float], list[float], list[int]]:
    """Execute both lists; return (start, end, position reached per agent).

    A position short of its list's length means deadlock. Start times depend only on the agent's
    free time and the predecessors' ends, so the order in which the two lists advance is irrelevant.
    """
    n = len(preds)
    start = [math.nan] * n
    end = [math.nan] * n
    done = [False] * n
    pos = [0, 0]
    free = [0.0, 0.0]
    progressed = True
    while progressed:
        progressed = False
        for agent in (COBOT, OPERATOR):
            order, p, t_free = orders[agent], pos[agent], free[agent]
            while p < len(order):
                i = order[p]
                ready = t_free
                for j in preds[i]:
                    if not done[j]:
                        break
                    if end[j] > ready:
                        ready = end[j]
                else:
                    start[i] = ready
                    t_free = end[i] = ready + dur[agent][i]
                    done[i] = True
                    p += 1
                    progressed = True
                    continue
                break
            pos[agent], free[agent] = p, t_free
    return start, end, pos


def execute_orders(assembly: Assembly, cobot_order: Sequence[int], operator_order: Sequence[int],
                   operator_times: Sequence[float] | np.ndarray
                   ) -> tuple[float, np.ndarray, np.ndarray]:
    """Open-loop list execution: each agent runs its list in order, a task starting at
    max(agent free time, end of all its predecessors).

    Returns ``(makespan, start [T], end [T])`` in minutes (float64). Raises ValueError if a task
    is listed for an agent that may not do it, missing or duplicated, or if precedence makes the
    lists deadlock.
    """
    op = _check_operator_times(assembly, operator_times)
    orders = _check_orders(assembly, cobot_order, operator_order)
    preds = _predecessors(assembly)
    start, end, pos = _run_lists(orders, _durations(assembly, op).tolist(), preds)
    stuck = []
    for agent in (COBOT, OPERATOR):
        if pos[agent] < len(orders[agent]):
            i = orders[agent][pos[agent]]
            waiting = [j for j in preds[i] if math.isnan(end[j])]
            stuck.append(f"the {AGENT_NAMES[agent]} waits at {_label(assembly, i)} for "
                         + ", ".join(_label(assembly, j) for j in waiting))
    if stuck:
        raise ValueError("orders deadlock because of precedence: " + "; ".join(stuck))
    end_arr = np.asarray(end, dtype=np.float64)
    return float(end_arr.max()), np.asarray(start, dtype=np.float64), end_arr


# ---- CP-SAT -----------------------------------------------------------------------------------
def _build_model(assembly: Assembly, dur_int: list[list[int | None]]
                 ) -> tuple[cp_model.CpModel, list[cp_model.IntVar], list[list]]:
    """Model with a start/end per task and one (optional) interval per allowed (task, agent).

    Returns ``(model, starts, presence)`` with ``presence[agent][i]`` a literal, True/False
    constant, for "agent does task i".
    """
    from ortools.sat.python import cp_model

    n = assembly.num_tasks
    # Doing every task serially with its slower allowed agent is always feasible.
    horizon = sum(max(d[i] for d in dur_int if d[i] is not None) for i in range(n))
    model = cp_model.CpModel()
    starts, ends = [], []
    presence: list[list] = [[False] * n, [False] * n]
    intervals: list[list] = [[], []]
    for i in range(n):
        s = model.new_int_var(0, horizon, f"s{i}")
        e = model.new_int_var(0, horizon, f"e{i}")
        agents = [a for a in (COBOT, OPERATOR) if dur_int[a][i] is not None]
        if len(agents) == 1:
            a = agents[0]
            presence[a][i] = True
            intervals[a].append(model.new_interval_var(s, dur_int[a][i], e, f"x{i}_{a}"))
        else:
            lits = []
            for a in agents:
                lit = model.new_bool_var(f"p{i}_{a}")
                presence[a][i] = lit
                lits.append(lit)
                intervals[a].append(
                    model.new_optional_interval_var(s, dur_int[a][i], e, lit, f"x{i}_{a}"))
            model.add_exactly_one(lits)
        starts.append(s)
        ends.append(e)
    for a in (COBOT, OPERATOR):
        model.add_no_overlap(intervals[a])
    for a, b in assembly.precedence:
        model.add(ends[a] <= starts[b])
    makespan = model.new_int_var(0, horizon, "makespan")
    model.add_max_equality(makespan, ends)
    model.minimize(makespan)
    return model, starts, presence


def solve_schedule(assembly: Assembly, operator_times: Sequence[float] | np.ndarray, *,
                   time_limit_s: float = 10.0, num_workers: int = 1, resolution: float = 1e-4
                   ) -> Schedule:
    """Minimum-makespan schedule by CP-SAT for the given operator times (minutes, ``[T]``).

    Durations are scaled to integers with ``resolution`` minutes. The solver's per-agent orders
    (by start time) are then re-executed in float64 with :func:`execute_orders`, so ``makespan``
    is exact for those orders. ``optimal`` is True only if CP-SAT proved optimality (of the
    integer-scaled model; the float optimum can differ by at most ~T * resolution).
    """
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution: expected a positive number of minutes, got {resolution!r}")
    if not time_limit_s > 0:
        raise ValueError(f"time_limit_s: expected a positive number, got {time_limit_s!r}")
    if not (isinstance(num_workers, int) and num_workers >= 1):
        raise ValueError(f"num_workers: expected a positive integer, got {num_workers!r}")
    op = _check_operator_times(assembly, operator_times)
    dur = _durations(assembly, op)
    dur_int = [[None if math.isnan(x) else round(x / resolution) for x in row]
               for row in dur.tolist()]
    model, starts, presence = _build_model(assembly, dur_int)

    from ortools.sat.python import cp_model

    solver = cp_model.CpSolver()
    solver.parameters.max_time_in_seconds = float(time_limit_s)
    solver.parameters.num_workers = num_workers
    solver.parameters.random_seed = _SEED
    status = solver.solve(model)
    status_name = solver.status_name(status)
    if status not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
        raise RuntimeError(f"CP-SAT found no schedule for assembly {assembly.name!r}: status "
                           f"{status_name} (time limit {time_limit_s} s)")

    rank = _topological_rank(assembly)
    s_val = [solver.value(s) for s in starts]
    orders = []
    for a in (COBOT, OPERATOR):
        mine = [i for i in range(assembly.num_tasks) if _is_true(solver, presence[a][i])]
        # Zero-length (rounded) tasks can share a start; the topological rank keeps them feasible.
        orders.append(tuple(sorted(mine, key=lambda i: (s_val[i], rank[i]))))
    makespan, start, end = execute_orders(assembly, orders[0], orders[1], op)

    bound = solver.objective_value * resolution + assembly.num_tasks * resolution
    if makespan > bound + 1e-9:
        raise RuntimeError(f"internal error: re-executed makespan {makespan} exceeds the solver's "
                           f"{solver.objective_value * resolution} beyond rounding")
    return Schedule(makespan=makespan, cobot_order=orders[0], operator_order=orders[1],
                    start=tuple(start.tolist()), end=tuple(end.tolist()),
                    optimal=status == cp_model.OPTIMAL, status=status_name)


def _is_true(solver: cp_model.CpSolver, lit: object) -> bool:
    if isinstance(lit, bool):
        return lit
    return bool(solver.boolean_value(lit))


def nominal_schedule(assembly: Assembly, **kw: object) -> Schedule:
    """:func:`solve_schedule` with the operator's nominal means (the paper's static optimum)."""
    return solve_schedule(assembly, np.asarray(assembly.operator_means(), dtype=np.float64), **kw)


# ---- clairvoyant batch ------------------------------------------------------------------------
def subset_sums(x: np.ndarray) -> np.ndarray:
    """``[..., k] -> [..., 2^k]``: entry m is the sum of ``x[..., j]`` over the set bits j of m."""
    out = np.zeros(x.shape[:-1] + (1,), dtype=np.float64)
    for j in range(x.shape[-1]):
        out = np.concatenate([out, out + x[..., j:j + 1]], axis=-1)
    return out




def _enumerate_makespans(assembly: Assembly, operator_times: np.ndarray) -> np.ndarray:
    """Exact optimum per row without precedence: min over common-task allocations of
    max(cobot load, operator load)."""
    common = list(assembly.common_tasks)
    k = len(common)
    cob = np.asarray(assembly.cobot_times(), dtype=np.float64)
    common_set = set(common)
    cobot_only = math.fsum(cob[i] for i in assembly.cobot_tasks if i not in common_set)
    op_only_idx = [i for i in assembly.operator_tasks if i not in common_set]
    op_only = operator_times[:, op_only_idx].sum(axis=1)
    # Index m = set of common tasks given to the operator; its complement (2^k - 1 - m) is the
    # reversed position, so the cobot's load is the reversed subset-sum table.
    cobot_load = cobot_only + subset_sums(cob[common])[::-1]
    out = np.empty(operator_times.shape[0], dtype=np.float64)
    rows = max(1, _ENUM_CHUNK_ELEMS >> k)
    for lo in range(0, operator_times.shape[0], rows):
        chunk = operator_times[lo:lo + rows]
        op_load = op_only[lo:lo + rows, None] + subset_sums(chunk[:, common])
        out[lo:lo + rows] = np.maximum(cobot_load, op_load).min(axis=1)
    return out


def clairvoyant_makespans(assembly: Assembly, operator_times: np.ndarray, *,
                          time_limit_s: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-row exact optimum for sampled operator times ``[E, T]`` (minutes).

    Returns ``(makespans [E] float64, optimal [E] bool)``. Without precedence and with at most
    :data:`MAX_ENUM_COMMON` common tasks, every allocation is enumerated (all rows optimal);
    otherwise one CP-SAT solve per row, ``optimal`` False where the time limit stopped it first.
    """
    t = np.asarray(operator_times, dtype=np.float64)
    n = assembly.num_tasks
    if t.ndim != 2 or t.shape[1] != n:
        raise ValueError(f"operator_times: expected shape [E, {n}], got {t.shape}")
    op = list(assembly.operator_tasks)
    bad = ~(np.isfinite(t[:, op]) & (t[:, op] >= 0))
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise ValueError("operator_times: expected finite non-negative times where the operator "
                         f"may work; row {row}, {_label(assembly, op[col])} = {t[row, op[col]]!r}")
    if not assembly.precedence and len(assembly.common_tasks) <= MAX_ENUM_COMMON:
        return _enumerate_makespans(assembly, t), np.ones(t.shape[0], dtype=bool)
    makespans = np.empty(t.shape[0], dtype=np.float64)
    optimal = np.empty(t.shape[0], dtype=bool)
    for e in range(t.shape[0]):
        sched = solve_schedule(assembly, t[e], time_limit_s=time_limit_s)
        makespans[e], optimal[e] = sched.makespan, sched.optimal
    return makespans, optimal


# ---- brute force (cross-check) ----------------------------------------------------------------
def _linear_extensions(tasks: Sequence[int], preds: list[tuple[int, ...]]
                       ) -> Iterator[tuple[int, ...]]:
    """Orders of ``tasks`` that respect precedence among themselves (others deadlock anyway)."""
    members = set(tasks)
    for perm in itertools.permutations(tasks):
        placed: set[int] = set()
        for i in perm:
            if any(j in members and j not in placed for j in preds[i]):
                break
            placed.add(i)
        else:
            yield perm


def brute_force_makespan(assembly: Assembly, operator_times: Sequence[float] | np.ndarray
                         ) -> float:
    """Optimal makespan by enumerating every allocation and every pair of agent orders.

    Exhaustive list execution (every semi-active schedule is some pair of orders), so it checks
    the CP-SAT model independently. Only for tiny assemblies: at most 7 tasks.
    """
    n = assembly.num_tasks
    if n > MAX_BRUTE_TASKS:
        raise ValueError(f"brute_force_makespan: at most {MAX_BRUTE_TASKS} tasks, got {n}")
    op = _check_operator_times(assembly, operator_times)
    dur = _durations(assembly, op).tolist()
    preds = _predecessors(assembly)
    choices = [[a for a in (COBOT, OPERATOR) if not math.isnan(dur[a][i])] for i in range(n)]
    best = math.inf
    for alloc in itertools.product(*choices):
        mine = [[i for i in range(n) if alloc[i] == a] for a in (COBOT, OPERATOR)]
        operator_orders = list(_linear_extensions(mine[OPERATOR], preds))
        for c_order in _linear_extensions(mine[COBOT], preds):
            for o_order in operator_orders:
                _, end, pos = _run_lists((c_order, o_order), dur, preds)
                if pos[COBOT] == len(c_order) and pos[OPERATOR] == len(o_order):
                    best = min(best, max(end))
    return best


# ---- batched list execution and fixed-allocation solves (evaluation helpers) -----------------
def _list_topological_order(assembly: Assembly, orders: Orders) -> list[int]:
    """A topological order of the graph "agent list chains + precedence", or ValueError on a
    cycle (the lists deadlock)."""
    n = assembly.num_tasks
    succ: list[list[int]] = [[] for _ in range(n)]
    indeg = [0] * n
    edges = list(assembly.precedence)
    for order in orders:
        edges += list(zip(order[:-1], order[1:], strict=True))
    for a, b in edges:
        succ[a].append(b)
        indeg[b] += 1
    ready = [i for i in range(n) if indeg[i] == 0]
    out: list[int] = []
    while ready:
        i = ready.pop()
        out.append(i)
        for j in succ[i]:
            indeg[j] -= 1
            if indeg[j] == 0:
                ready.append(j)
    if len(out) < n:
        stuck = ", ".join(_label(assembly, i) for i in range(n) if indeg[i] > 0)
        raise ValueError(f"orders deadlock because of precedence (tasks never ready: {stuck})")
    return out


def execute_orders_batch(assembly: Assembly, cobot_order: Sequence[int],
                         operator_order: Sequence[int], operator_times: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`execute_orders` for a batch of operator times ``[E, T]``, vectorised over rows.

    Returns ``(makespan [E], start [E, T], end [E, T])`` in minutes (float64). A task starts at
    max(end of the previous task in its agent's list, end of its predecessors); the lists are
    walked once in a topological order of "list chains + precedence", so the cost is O(T) numpy
    operations on length-E vectors.
    """
    orders = _check_orders(assembly, cobot_order, operator_order)
    t = np.asarray(operator_times, dtype=np.float64)
    n = assembly.num_tasks
    if t.ndim != 2 or t.shape[1] != n:
        raise ValueError(f"operator_times: expected shape [E, {n}], got {t.shape}")
    op = list(orders[OPERATOR])
    if op and not (np.isfinite(t[:, op]) & (t[:, op] >= 0)).all():
        raise ValueError("operator_times: expected finite non-negative times for every task in "
                         "the operator's order")
    topo = _list_topological_order(assembly, orders)
    preds = _predecessors(assembly)
    prev: dict[int, int] = {}
    agent_of: dict[int, int] = {}
    for agent, order in enumerate(orders):
        for p, i in enumerate(order):
            agent_of[i] = agent
            if p:
                prev[i] = order[p - 1]
    cob = assembly.cobot_times()
    E = t.shape[0]
    start = np.zeros((E, n), dtype=np.float64)
    end = np.zeros((E, n), dtype=np.float64)
    for i in topo:
        ready = end[:, prev[i]].copy() if i in prev else np.zeros(E)
        for j in preds[i]:
            np.maximum(ready, end[:, j], out=ready)
        start[:, i] = ready
        end[:, i] = ready + (cob[i] if agent_of[i] == COBOT else t[:, i])
    return end.max(axis=1), start, end


def restrict_allocation(assembly: Assembly, operator_tasks: Sequence[int]) -> Assembly:
    """The assembly with every common task fixed to one agent: common task indices in
    ``operator_tasks`` go to the operator, the other common tasks to the cobot."""
    from dataclasses import replace

    to_op = {int(i) for i in operator_tasks}
    common = set(assembly.common_tasks)
    bad = to_op - set(assembly.operator_tasks)
    if bad:
        raise ValueError(f"operator_tasks: the operator may not do "
                         f"{', '.join(_label(assembly, i) for i in sorted(bad))}")
    tasks = []
    for i, task in enumerate(assembly.tasks):
        if i in common:
            if i in to_op:
                task = replace(task, cobot_time=None)
            else:
                task = replace(task, operator_mean=None, operator_sd=None)
        tasks.append(task)
    return replace(assembly, tasks=tuple(tasks))


def solve_fixed_allocation(assembly: Assembly, operator_tasks: Sequence[int],
                           operator_times: Sequence[float] | np.ndarray, **kw: object) -> Schedule:
    """:func:`solve_schedule` with the allocation of the common tasks fixed (the operator does
    the common task indices in ``operator_tasks``, the cobot the rest): the best orders for it."""
    restricted = restrict_allocation(assembly, operator_tasks)
    op = np.asarray(operator_times, dtype=np.float64).copy()
    not_op = [i for i in range(assembly.num_tasks) if i not in set(restricted.operator_tasks)]
    op[not_op] = np.nan
    return solve_schedule(restricted, op, **kw)
