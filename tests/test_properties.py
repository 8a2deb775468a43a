"""Property-based tests of the simulator on generated assemblies (hypothesis).

Generated: task counts 2–9, random feasibility (each task doable by >= 1 agent), random times,
random precedence DAGs, 1–3 iterations, stress on or off, the wait action on or off; random valid
policies (and a wait-first policy: wait whenever allowed), batched.

What the batched env promises about batches: every episode in a batch is driven by one shared
``torch.Generator``, so an episode's operator times depend on the batch size and reset pattern.
It does NOT promise that episode i of a batch equals a lone run with its own seed; it promises
that the same (seed, num_envs, action sequence) gives the same results. For per-episode
reproducibility across batch sizes use an ``OperatorTimeBank`` (as evaluation does).
"""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import GaussianTimeModel
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers.solver import clairvoyant_makespans
from hrc_torchrl.sim import HRCSchedulingEnv, RewardConfig, StressConfig

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


@st.composite
def assemblies(draw) -> Assembly:
    n = draw(st.integers(2, 9))
    time = st.floats(0.1, 2.0, allow_nan=False, allow_infinity=False)
    tasks = []
    for i in range(n):
        agents = draw(st.sampled_from([["cobot"], ["operator"], ["cobot", "operator"]]))
        t = {"id": i + 1, "agents": agents}
        if "cobot" in agents:
            t["cobot_time"] = draw(time)
        if "operator" in agents:
            t["operator_mean"] = draw(time)
            t["operator_sd"] = 0.05
        tasks.append(t)
    # a DAG: edges only from lower to higher id
    pairs = [(a, b) for a in range(1, n + 1) for b in range(a + 1, n + 1)]
    edges = draw(st.lists(st.sampled_from(pairs), max_size=min(len(pairs), 6), unique=True)) \
        if pairs else []
    return Assembly.from_dict({"name": "gen", "tasks": tasks, "precedence": [list(e) for e in edges]})


def check_wait_mask(env: HRCSchedulingEnv, td) -> None:
    """Action 0 inside an iteration (wait) is valid iff waiting is on and the next completion is
    bound to come: the other agent is busy, or idle (not waiting) with a task it may start."""
    s = env.state
    inside = ~s["at_boundary"] & ~s["terminated"]
    ar = torch.arange(env.num_envs)
    other = 1 - s["agent"]
    avail = ~s["done"] & ~s["in_progress"]
    if env.has_precedence:
        avail &= ~(((~s["done"]).float() @ env._pred.T) > 0)
    other_can = ((s["busy"][ar, other] < 0) & ~s["waiting"][ar, other]
                 & (avail & env.feasible[other]).any(-1))
    want = inside & env.wait_enabled & ((s["busy"][ar, other] >= 0) | other_can)
    assert torch.equal(td["action_mask"][:, 0] & inside, want)


def run_random(asm: Assembly, *, num_envs: int, iterations: int, stress: bool, seed: int,
               sigma: float = 0.1, waiting: bool = False, wait_first: bool = False):
    problem = Problem(asm, GaussianTimeModel(asm, sigma=sigma), iterations=iterations,
                      stress=StressConfig(enabled=stress, rate=0.05, max_consecutive_rests=3),
                      reward=RewardConfig(kind="elapsed"), waiting=waiting)
    env = HRCSchedulingEnv(problem, num_envs=num_envs, log_schedule=True, seed=seed)
    td = env.reset()
    times = env.op_times.clone()
    returns = torch.zeros(num_envs, dtype=torch.float64)
    clock_prev = env.clock.clone()
    trace = []
    for _ in range(10_000):
        done = td["done"].squeeze(-1)
        if done.all():
            break
        # the mask is never empty before termination
        assert (td["action_mask"][~done].any(-1)).all()
        check_wait_mask(env, td)
        td = env.rand_action(td)
        if wait_first:  # wait whenever allowed (never at a boundary: that would rest)
            wait = td["action_mask"][:, 0] & ~env.state["at_boundary"] & ~done
            td["action"] = torch.where(wait, 0, td["action"])
        td = env.step(td)
        nxt = td["next"]
        returns += nxt["reward"].squeeze(-1).double()
        assert (env.clock >= clock_prev - 1e-6).all(), "the clock went back"
        assert ((env.stress >= 0) & (env.stress <= 1)).all()
        clock_prev = env.clock.clone()
        trace.append(td["action"].clone())
        td = nxt
    else:
        raise AssertionError("episodes did not terminate")
    return env, td, times, returns, torch.stack(trace)


def check_schedule(asm: Assembly, rows: list[dict], iterations: int) -> None:
    idx = {t.id: i for i, t in enumerate(asm.tasks)}
    for it in range(iterations):
        tasks = [r for r in rows if r["iteration"] == it and r["task"] is not None]
        ids = sorted(r["task"] for r in tasks)
        assert ids == sorted(asm.task_ids), f"iteration {it}: tasks done {ids}"
        end_of = {r["task"]: r["end"] for r in tasks}
        start_of = {r["task"]: r["start"] for r in tasks}
        for r in tasks:
            t = asm.tasks[idx[r["task"]]]
            assert (t.cobot_ok if r["agent"] == "cobot" else t.operator_ok), r
        for a, b in asm.precedence:
            ia, ib = asm.tasks[a].id, asm.tasks[b].id
            assert start_of[ib] >= end_of[ia] - 1e-5, f"task {ib} started before {ia} ended"
        for agent in ("cobot", "operator"):
            spans = sorted((r["start"], r["end"]) for r in tasks if r["agent"] == agent)
            for (_, e0), (s1, _) in zip(spans, spans[1:], strict=False):
                assert s1 >= e0 - 1e-5, f"{agent} runs two tasks at once"


def lower_bounds(asm: Assembly, op_times: np.ndarray) -> float:
    """max(critical path with the fastest agent per task, exclusive loads, half the min work)."""
    fastest = []
    for i, t in enumerate(asm.tasks):
        opts = ([t.cobot_time] if t.cobot_ok else []) + ([op_times[i]] if t.operator_ok else [])
        fastest.append(min(opts))
    longest = list(fastest)
    for a, b in sorted(asm.precedence, key=lambda e: e[1]):  # edges go from low to high index
        longest[b] = max(longest[b], longest[a] + fastest[b])
    cobot_only = sum(t.cobot_time for t in asm.tasks if t.cobot_ok and not t.operator_ok)
    op_only = sum(op_times[i] for i, t in enumerate(asm.tasks) if t.operator_ok and not t.cobot_ok)
    return max(max(longest), cobot_only, op_only, sum(fastest) / 2)


@SETTINGS
@given(asm=assemblies(), iterations=st.integers(1, 3), stress=st.booleans(),
       seed=st.integers(0, 10_000), policy=st.sampled_from(["paper", "random", "wait_first"]))
def test_invariants_on_generated_assemblies(asm, iterations, stress, seed, policy):
    """``paper``: no wait action; ``random``: uniform over the valid actions, waits included;
    ``wait_first``: wait whenever allowed (episodes still end: waiting never deadlocks)."""
    N = 6
    env, td, times, returns, _ = run_random(asm, num_envs=N, iterations=iterations,
                                            stress=stress, seed=seed, waiting=policy != "paper",
                                            wait_first=policy == "wait_first")
    ep = td["episode"]
    total = ep["total_time"].double()
    # sum of elapsed rewards = -total time
    torch.testing.assert_close(returns, -total, rtol=0, atol=1e-4)
    for i in range(N):
        check_schedule(asm, env.schedule(i), iterations)
    # every iteration is at least as long as the bounds, and at least the clairvoyant optimum
    opt_t = times.double().numpy()
    it_times = ep["iteration_times"].double().numpy()
    for it in range(iterations):
        lb = np.array([lower_bounds(asm, opt_t[i, it]) for i in range(N)])
        assert (it_times[:, it] >= lb - 1e-4).all()
        opt, _ = clairvoyant_makespans(asm, np.nan_to_num(opt_t[:, it], nan=0.0))
        assert (it_times[:, it] >= opt - 1e-3).all()
    assert (total >= torch.from_numpy(it_times.sum(1)) - 1e-4).all()
    if not stress:
        assert (ep["num_rests"] == 0).all()
        torch.testing.assert_close(total, torch.from_numpy(it_times.sum(1)), rtol=0, atol=1e-4)


@SETTINGS
@given(asm=assemblies(), seed=st.integers(0, 10_000), waiting=st.booleans())
def test_identical_seeds_give_identical_results(asm, seed, waiting):
    a = run_random(asm, num_envs=4, iterations=2, stress=True, seed=seed, waiting=waiting)
    b = run_random(asm, num_envs=4, iterations=2, stress=True, seed=seed, waiting=waiting)
    torch.testing.assert_close(a[2], b[2], equal_nan=True)  # operator times
    torch.testing.assert_close(a[4], b[4])  # actions
    torch.testing.assert_close(a[1]["episode"].to_dict(), b[1]["episode"].to_dict())
