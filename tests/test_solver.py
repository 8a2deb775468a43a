"""Exact two-agent scheduling: CP-SAT vs brute force, list execution, clairvoyant batch."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hrc_torchrl.problem.assembly import COBOT, OPERATOR, Assembly, load_assembly
from hrc_torchrl.schedulers import solver
from hrc_torchrl.schedulers.solver import (
    Schedule,
    brute_force_makespan,
    clairvoyant_makespans,
    execute_orders,
    nominal_schedule,
    solve_schedule,
)

RES = 1e-4


@pytest.fixture(scope="module")
def folder() -> Assembly:
    return load_assembly("folder")


def _assert_valid(assembly: Assembly, sched: Schedule) -> None:
    done = list(sched.cobot_order) + list(sched.operator_order)
    assert sorted(done) == list(range(assembly.num_tasks))
    assert set(sched.cobot_order) <= set(assembly.cobot_tasks)
    assert set(sched.operator_order) <= set(assembly.operator_tasks)


# ---- nominal default folder -------------------------------------------------------------------
def test_nominal_folder_optimum(folder: Assembly) -> None:
    sched = nominal_schedule(folder)
    assert sched.makespan == pytest.approx(6.055, abs=1e-6)
    assert sched.optimal and sched.status == "OPTIMAL"
    _assert_valid(folder, sched)
    common_to_operator = {folder.tasks[i].id for i in sched.operator_order} & {
        folder.tasks[i].id for i in folder.common_tasks}
    assert common_to_operator == {9, 13, 14}  # the unique optimal allocation

    means = np.asarray(folder.operator_means())
    makespan, start, end = execute_orders(folder, sched.cobot_order, sched.operator_order, means)
    assert makespan == sched.makespan
    np.testing.assert_array_equal(start, sched.start)
    np.testing.assert_array_equal(end, sched.end)
    assert sched.agent_of[folder.index_of(14)] == OPERATOR
    assert sched.agent_of[folder.index_of(20)] == COBOT


def test_nominal_schedule_is_deterministic(folder: Assembly) -> None:
    assert nominal_schedule(folder) == nominal_schedule(folder)


# ---- CP-SAT vs brute force on random small assemblies -----------------------------------------
@st.composite
def small_instances(draw: st.DrawFn) -> tuple[Assembly, np.ndarray]:
    n = draw(st.integers(3, 6))
    time = st.floats(0.05, 2.0, allow_nan=False, allow_infinity=False)
    tasks, op_times = [], []
    for tid in range(1, n + 1):
        agents = draw(st.sampled_from([["cobot"], ["operator"], ["cobot", "operator"]]))
        task: dict = {"id": tid, "agents": agents}
        if "cobot" in agents:
            task["cobot_time"] = draw(time)
        if "operator" in agents:
            task["operator_mean"] = draw(time)
            op_times.append(draw(time))
        else:
            op_times.append(math.nan)
        tasks.append(task)
    # Edges from a lower to a higher id keep the graph acyclic.
    pairs = [[a, b] for a in range(1, n + 1) for b in range(a + 1, n + 1)]
    prec = draw(st.lists(st.sampled_from(pairs), max_size=n, unique_by=tuple))
    assembly = Assembly.from_dict({"name": "random", "tasks": tasks, "precedence": prec})
    return assembly, np.asarray(op_times)


@settings(derandomize=True, max_examples=40, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(small_instances())
def test_cpsat_matches_brute_force(instance: tuple[Assembly, np.ndarray]) -> None:
    assembly, op_times = instance
    sched = solve_schedule(assembly, op_times, resolution=RES)
    best = brute_force_makespan(assembly, op_times)
    assert sched.optimal
    _assert_valid(assembly, sched)
    assert best <= sched.makespan + 1e-9  # brute force is the exact float optimum
    assert sched.makespan - best <= 2 * RES * assembly.num_tasks
    for a, b in assembly.precedence:
        assert sched.end[a] <= sched.start[b] + 1e-12


@pytest.mark.parametrize("seed", range(8))
def test_cpsat_matches_brute_force_seven_common_tasks(seed: int) -> None:
    # The hypothesis draws are mostly small; this covers the largest, most open case.
    rng = np.random.default_rng(seed)
    n = 7
    tasks = [{"id": i, "agents": ["cobot", "operator"], "cobot_time": float(rng.uniform(0.1, 2)),
              "operator_mean": 1.0} for i in range(1, n + 1)]
    prec = [[a, b] for a in range(1, n + 1) for b in range(a + 1, n + 1) if rng.random() < 0.15]
    assembly = Assembly.from_dict({"name": "seven", "tasks": tasks, "precedence": prec})
    op_times = rng.uniform(0.1, 2.0, size=n)
    sched = solve_schedule(assembly, op_times, resolution=RES)
    best = brute_force_makespan(assembly, op_times)
    assert sched.optimal
    assert best <= sched.makespan + 1e-9
    assert sched.makespan - best <= 2 * RES * n


def test_brute_force_rejects_large_assembly(folder: Assembly) -> None:
    with pytest.raises(ValueError, match="at most 7 tasks"):
        brute_force_makespan(folder, np.asarray(folder.operator_means()))


# ---- clairvoyant batch --------------------------------------------------------------------------
def test_clairvoyant_enumeration_matches_cpsat(folder: Assembly) -> None:
    rng = np.random.default_rng(123)
    times = np.asarray(folder.operator_means()) * rng.uniform(0.6, 1.6, size=(20, folder.num_tasks))
    makespans, optimal = clairvoyant_makespans(folder, times)
    assert makespans.shape == (20,) and makespans.dtype == np.float64
    assert optimal.all()
    cpsat = np.array([solve_schedule(folder, row, resolution=RES).makespan for row in times])
    np.testing.assert_allclose(makespans, cpsat, rtol=0, atol=2 * RES * folder.num_tasks)
    assert (makespans <= cpsat + 1e-9).all()


def test_clairvoyant_nominal_row(folder: Assembly) -> None:
    means = np.asarray(folder.operator_means())[None, :]
    makespans, optimal = clairvoyant_makespans(folder, means)
    assert makespans[0] == pytest.approx(6.055, abs=1e-9) and optimal[0]


def _precedence_assembly() -> Assembly:
    return Assembly.from_dict({
        "name": "prec",
        "tasks": [
            {"id": 1, "agents": ["cobot", "operator"], "cobot_time": 0.5, "operator_mean": 0.4},
            {"id": 2, "agents": ["cobot", "operator"], "cobot_time": 0.7, "operator_mean": 0.9},
            {"id": 3, "agents": ["operator"], "operator_mean": 0.6},
            {"id": 4, "agents": ["cobot"], "cobot_time": 0.3},
            {"id": 5, "agents": ["cobot", "operator"], "cobot_time": 0.8, "operator_mean": 0.5},
        ],
        "precedence": [[1, 3], [2, 4], [3, 5], [4, 5]],
    })


def test_clairvoyant_with_precedence_uses_cpsat(monkeypatch: pytest.MonkeyPatch) -> None:
    assembly = _precedence_assembly()
    rng = np.random.default_rng(7)
    times = np.asarray(assembly.operator_means()) * rng.uniform(0.5, 1.5, size=(4, 5))
    calls = []
    real_solve = solver.solve_schedule

    def counting_solve(*args, **kw):
        calls.append(1)
        return real_solve(*args, **kw)

    def no_enumeration(*args, **kw):
        raise AssertionError("enumeration must not be used with precedence")

    monkeypatch.setattr(solver, "solve_schedule", counting_solve)
    monkeypatch.setattr(solver, "_enumerate_makespans", no_enumeration)
    makespans, optimal = clairvoyant_makespans(assembly, times)
    assert len(calls) == 4 and optimal.all()
    for row, got in zip(times, makespans, strict=True):
        best = brute_force_makespan(assembly, row)
        assert best <= got + 1e-9 and got - best <= 2 * RES * assembly.num_tasks


def test_clairvoyant_rejects_bad_shape(folder: Assembly) -> None:
    with pytest.raises(ValueError, match=r"\[E, 20\]"):
        clairvoyant_makespans(folder, np.ones(20))
    bad = np.asarray(folder.operator_means())[None, :].copy()
    bad[0, 0] = math.nan
    with pytest.raises(ValueError, match="id 1"):
        clairvoyant_makespans(folder, bad)


# ---- execute_orders by hand -------------------------------------------------------------------
@pytest.fixture
def three() -> Assembly:
    # Binary-exact times so the expected start/end values are exact.
    return Assembly.from_dict({
        "name": "three",
        "tasks": [
            {"id": 1, "agents": ["cobot"], "cobot_time": 1.5},
            {"id": 2, "agents": ["operator"], "operator_mean": 0.25},
            {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 0.5, "operator_mean": 0.75},
        ],
        "precedence": [[1, 3], [2, 3]],
    })


def test_execute_orders_hand_made(three: Assembly) -> None:
    op = np.array([math.nan, 0.25, 0.75])
    makespan, start, end = execute_orders(three, [0], [1, 2], op)
    assert makespan == 2.25
    assert start.tolist() == [0.0, 0.0, 1.5]  # task 3 waits for task 1 on the cobot
    assert end.tolist() == [1.5, 0.25, 2.25]

    makespan, start, end = execute_orders(three, (0, 2), (1,), op)
    assert makespan == 2.0
    assert start.tolist() == [0.0, 0.0, 1.5]
    assert end.tolist() == [1.5, 0.25, 2.0]

    sched = solve_schedule(three, op)
    assert sched.makespan == 2.0 and sched.optimal
    assert brute_force_makespan(three, op) == 2.0


@pytest.mark.parametrize(("cobot", "operator", "match"), [
    ([0, 2], [1, 2], "listed twice"),
    ([0], [1], "missing"),
    ([1, 0], [2], "may not do task index 1"),
    ([0, 2], [1, 1], "listed twice"),
    ([0, 5], [1, 2], "out of range"),
    ([2, 0], [1], "deadlock"),
    ([0, 2.0], [1], "expected task indices"),
])
def test_execute_orders_rejects_invalid(three: Assembly, cobot: list, operator: list,
                                        match: str) -> None:
    op = np.array([math.nan, 0.25, 0.75])
    with pytest.raises(ValueError, match=match):
        execute_orders(three, cobot, operator, op)


def test_execute_orders_cross_agent_deadlock() -> None:
    assembly = Assembly.from_dict({
        "name": "cross",
        "tasks": [{"id": i, "agents": ["cobot", "operator"], "cobot_time": 1.0,
                   "operator_mean": 1.0} for i in range(1, 5)],
        "precedence": [[4, 1], [2, 3]],
    })
    # cobot: 1 then 2; operator: 3 then 4. 1 waits for 4 (behind 3), 3 waits for 2 (behind 1).
    with pytest.raises(ValueError, match="deadlock"):
        execute_orders(assembly, [0, 1], [2, 3], np.ones(4))


def test_execute_orders_rejects_bad_operator_times(three: Assembly) -> None:
    with pytest.raises(ValueError, match="shape"):
        execute_orders(three, [0], [1, 2], np.ones(2))
    with pytest.raises(ValueError, match="id 3"):
        execute_orders(three, [0], [1, 2], np.array([math.nan, 0.25, math.nan]))


def test_subset_sums_enumerates_every_subset() -> None:
    x = np.array([[1.0, 2.0, 4.0], [0.5, 0.25, 0.125]])
    out = solver.subset_sums(x)
    assert out.shape == (2, 8)
    for m in range(8):  # entry m sums the entries at the set bits of m
        bits = [j for j in range(3) if m >> j & 1]
        np.testing.assert_allclose(out[:, m], x[:, bits].sum(-1))
