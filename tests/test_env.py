"""The simulator (docs/model.md §3–§5): hand-computed trajectories, invariants under random policies,
the nominal optimum, errors, partial resets, TorchRL compliance, reproducibility."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch
from env_state import assert_same_state, snapshot
from tensordict import TensorDictBase
from torchrl.envs import check_env_specs
from torchrl.envs.utils import step_mdp

from hrc_torchrl.config import SCENARIOS, make_env
from hrc_torchrl.problem.assembly import COBOT, OPERATOR, Assembly
from hrc_torchrl.problem.operator_models import GaussianTimeModel, OperatorTimeBank
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers.solver import execute_orders, nominal_schedule
from hrc_torchrl.sim import HRCSchedulingEnv, RewardConfig, StressConfig, rules

TOL = 1e-5


# Times are binary fractions: exact in float32, so clocks and rewards can be compared exactly.
TINY4 = {"name": "tiny4", "tasks": [
    {"id": 1, "agents": ["operator"], "operator_mean": 0.5},
    {"id": 2, "agents": ["cobot"], "cobot_time": 0.25},
    {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 0.75, "operator_mean": 1.0},
    {"id": 4, "agents": ["cobot", "operator"], "cobot_time": 0.5, "operator_mean": 0.25},
]}
TINY3 = {"name": "tiny3", "tasks": [
    {"id": 1, "agents": ["operator"], "operator_mean": 0.5},
    {"id": 2, "agents": ["cobot"], "cobot_time": 0.25},
    {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 0.5, "operator_mean": 1.0},
]}
# task 2 (operator) needs task 1 (cobot) first
PREC3 = {"name": "prec3", "tasks": [
    {"id": 1, "agents": ["cobot"], "cobot_time": 0.5},
    {"id": 2, "agents": ["operator"], "operator_mean": 0.25},
    {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 1.0, "operator_mean": 0.5},
], "precedence": [[1, 2]]}


def tiny_env(data: dict = TINY4, num_envs: int = 1, **kw: Any) -> HRCSchedulingEnv:
    """Nominal times (sigma 0); ``kw``: the env's keywords and the Problem's fields."""
    asm = Assembly.from_dict(data)
    env_kw = {k: kw.pop(k) for k in ("seed", "log_schedule", "device") if k in kw}
    env_kw.setdefault("seed", 0)
    return HRCSchedulingEnv(Problem(asm, GaussianTimeModel(asm, sigma=0.0), **kw),
                            num_envs=num_envs, **env_kw)


def act(env: HRCSchedulingEnv, td: TensorDictBase, actions) -> TensorDictBase:
    """One step with the given actions (a list, one per env); returns the 'next' tensordict."""
    td = td.clone()
    td["action"] = torch.as_tensor(actions, dtype=torch.int64, device=env.device)
    return env.step(td)["next"]


def ids_to_index(env: HRCSchedulingEnv, task_id: int | None) -> int:
    return -1 if task_id is None else env.assembly.index_of(task_id)


def expect(env: HRCSchedulingEnv, td: TensorDictBase, *, clock: float,
           busy: tuple[int | None, int | None], cobot_done: set[int], operator_done: set[int],
           agent: int, mask: set[int], stress: float = 0.0, reward: float | None = None,
           done: bool = False, i: int = 0) -> None:
    """Assert the whole visible state of env ``i`` (task ids, not indices)."""
    asm = env.assembly
    state = env.state[i]
    assert float(state["clock"]) == pytest.approx(clock, abs=TOL)
    assert state["busy"].tolist() == [ids_to_index(env, b) for b in busy]
    done_by = torch.zeros(2, asm.num_tasks, dtype=torch.bool)
    for ag, ids in ((COBOT, cobot_done), (OPERATOR, operator_done)):
        for t in ids:
            done_by[ag, asm.index_of(t)] = True
    assert torch.equal(state["done_by"].cpu(), done_by), state["done_by"]
    assert int(td["agent"][i]) == agent == int(state["agent"])
    got_mask = set(td["action_mask"][i].nonzero().flatten().tolist())
    assert got_mask == mask, f"mask {got_mask} != {mask}"
    assert torch.equal(state["mask"], td["action_mask"][i])
    assert float(state["stress"]) == pytest.approx(stress, abs=1e-6)
    if reward is not None:
        assert float(td["reward"][i, 0]) == pytest.approx(reward, abs=1e-5)
    assert bool(td["done"][i, 0]) == done and bool(td["terminated"][i, 0]) == done
    assert not bool(td["truncated"][i, 0])
    # observation, field by field (docs/model.md Table I)
    o = td["observation"][i].cpu()
    lay = env.obs_layout
    c_ids = [t.id for t in asm.tasks if t.cobot_ok]
    o_ids = [t.id for t in asm.tasks if t.operator_ok]

    def one_hot(ids: list[int], b: int | None) -> list[float]:
        v = [0.0] * (len(ids) + 1)
        v[len(ids) if b is None else ids.index(b)] = 1.0
        return v

    assert o[lay["cobot_done"]].tolist() == [float(t in cobot_done) for t in c_ids]
    assert o[lay["operator_done"]].tolist() == [float(t in operator_done) for t in o_ids]
    assert o[lay["cobot_busy"]].tolist() == one_hot(c_ids, busy[0])
    assert o[lay["operator_busy"]].tolist() == one_hot(o_ids, busy[1])
    assert o[lay["cobot_times"]].tolist() == pytest.approx(
        [t.cobot_time for t in asm.tasks if t.cobot_ok])
    assert float(o[lay["stress"]][0]) == pytest.approx(stress, abs=1e-6)
    assert o[lay["agent"]].tolist() == [float(agent == 0), float(agent == 1)]


# ---- observation layout ---------------------------------------------------------------------------
def test_obs_layout_paper_and_extended() -> None:
    paper = tiny_env()
    names = ["cobot_done", "operator_done", "cobot_busy", "operator_busy", "cobot_times",
             "stress", "agent"]
    assert list(paper.obs_layout) == names
    widths = [3, 3, 4, 4, 3, 1, 2]  # Tc = To = 3 in TINY4
    start = 0
    for name, w in zip(names, widths, strict=True):
        assert paper.obs_layout[name] == slice(start, start + w)
        start += w
    td = paper.reset()
    assert td["observation"].shape == (1, start)
    assert td["action_mask"].shape == (1, 5) and td["action_mask"].dtype == torch.bool
    assert td["agent"].shape == (1,) and td["agent"].dtype == torch.int64
    ext = tiny_env(obs_mode="extended")
    extra = ["busy_elapsed", "iteration_clock", "iteration_index", "at_boundary"]
    assert list(ext.obs_layout) == names + extra
    assert [ext.obs_layout[k].stop - ext.obs_layout[k].start for k in extra] == [2, 1, 1, 1]
    assert ext.obs_layout["busy_elapsed"].start == start
    assert ext.reset()["observation"].shape == (1, start + 5)
    # the folder: Tc = To = 13 -> 13+13+14+14+13+1+2
    folder = make_env("low_variance", num_envs=2)
    assert folder.reset()["observation"].shape == (2, 70)


# ---- hand-computed trajectories ---------------------------------------------------------------------
def test_tiny_assembly_step_by_step() -> None:
    env = tiny_env(log_schedule=True)
    td = env.reset()
    expect(env, td, clock=0.0, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={2, 3, 4})
    # the cobot takes task 3 (0.75); the operator is decided for at the same instant
    td = act(env, td, [3])
    expect(env, td, clock=0.0, busy=(3, None), cobot_done=set(), operator_done=set(),
           agent=OPERATOR, mask={1, 4}, reward=0.0)
    # the operator takes task 4 (0.25): the clock jumps to its completion
    td = act(env, td, [4])
    expect(env, td, clock=0.25, busy=(3, None), cobot_done=set(), operator_done={4},
           agent=OPERATOR, mask={1}, reward=-0.25)
    # the operator takes task 1 (0.5): both agents finish at 0.75; only the cobot has work
    td = act(env, td, [1])
    expect(env, td, clock=0.75, busy=(None, None), cobot_done={3}, operator_done={1, 4},
           agent=COBOT, mask={2}, reward=-0.5)
    # the cobot takes task 2; the operator has nothing to do: run to the end
    td = act(env, td, [2])
    expect(env, td, clock=1.0, busy=(None, None), cobot_done={2, 3}, operator_done={1, 4},
           agent=td["agent"].item(), mask={0}, reward=-0.25, done=True)
    ep = td["episode"]
    assert float(ep["total_time"][0]) == 1.0
    assert ep["iteration_times"][0].tolist() == [1.0]
    assert ep["iteration_stress"][0].tolist() == [0.0]
    assert (int(ep["num_steps"][0]), int(ep["num_rests"][0]),
            int(ep["steps_above_threshold"][0])) == (4, 0, 0)
    assert env.schedule(0) == [
        {"task": 3, "agent": "cobot", "start": 0.0, "end": 0.75, "iteration": 0},
        {"task": 4, "agent": "operator", "start": 0.0, "end": 0.25, "iteration": 0},
        {"task": 1, "agent": "operator", "start": 0.25, "end": 0.75, "iteration": 0},
        {"task": 2, "agent": "cobot", "start": 0.75, "end": 1.0, "iteration": 0},
    ]
    assert float(ep["episode_return"][0]) == -1.0


def test_tiny_assembly_task_duration_reward() -> None:
    env = tiny_env(reward=RewardConfig(kind="task_duration"))
    td = env.reset()
    rewards = []
    for a in (3, 4, 1, 2):
        td = act(env, td, [a])
        rewards.append(float(td["reward"][0, 0]))
    assert rewards == [-0.75, -0.25, -0.5, -0.25]
    assert bool(td["done"][0, 0]) and float(td["episode", "total_time"][0]) == 1.0


def test_tiny_assembly_other_path_cobot_waits_for_nothing() -> None:
    """Operator takes the long common task; the cobot idles once it has no feasible task."""
    env = tiny_env()
    td = env.reset()
    td = act(env, td, [2])  # cobot: task 2 (0.25)
    expect(env, td, clock=0.0, busy=(2, None), cobot_done=set(), operator_done=set(),
           agent=OPERATOR, mask={1, 3, 4}, reward=0.0)
    td = act(env, td, [3])  # operator: task 3 (1.0); cobot frees at 0.25 and takes 4 (0.5)
    expect(env, td, clock=0.25, busy=(None, 3), cobot_done={2}, operator_done=set(),
           agent=COBOT, mask={4}, reward=-0.25)
    td = act(env, td, [4])  # cobot frees at 0.75 with nothing it may do (task 1: operator only)
    expect(env, td, clock=1.0, busy=(None, None), cobot_done={2, 4}, operator_done={3},
           agent=OPERATOR, mask={1}, reward=-0.75)
    td = act(env, td, [1])
    expect(env, td, clock=1.5, busy=(None, None), cobot_done={2, 4}, operator_done={1, 3},
           agent=td["agent"].item(), mask={0}, reward=-0.5, done=True)


def test_precedence_blocks_tasks_until_predecessor_done() -> None:
    env = tiny_env(PREC3)
    td = env.reset()
    expect(env, td, clock=0.0, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={1, 3})
    td = act(env, td, [3])  # cobot: task 3 (1.0); task 2 is blocked by 1, so no operator decision
    expect(env, td, clock=1.0, busy=(None, None), cobot_done={3}, operator_done=set(),
           agent=COBOT, mask={1}, reward=-1.0)
    td = act(env, td, [1])
    expect(env, td, clock=1.5, busy=(None, None), cobot_done={1, 3}, operator_done=set(),
           agent=OPERATOR, mask={2}, reward=-0.5)
    td = act(env, td, [2])
    expect(env, td, clock=1.75, busy=(None, None), cobot_done={1, 3}, operator_done={2},
           agent=td["agent"].item(), mask={0}, reward=-0.25, done=True)


def test_wait_with_precedence_matches_list_execution() -> None:
    env = tiny_env(PREC3, waiting=True)
    td = env.reset()
    # wait is offered because the other agent could work
    expect(env, td, clock=0.0, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={0, 1, 3})
    td = act(env, td, [1])
    expect(env, td, clock=0.0, busy=(1, None), cobot_done=set(), operator_done=set(),
           agent=OPERATOR, mask={0, 3}, reward=0.0)
    td = act(env, td, [0])  # operator waits until the next completion (cobot's task 1 at 0.5)
    expect(env, td, clock=0.5, busy=(None, None), cobot_done={1}, operator_done=set(),
           agent=COBOT, mask={0, 3}, reward=-0.5)
    td = act(env, td, [3])
    expect(env, td, clock=0.5, busy=(3, None), cobot_done={1}, operator_done=set(),
           agent=OPERATOR, mask={0, 2}, reward=0.0)
    td = act(env, td, [2])
    expect(env, td, clock=1.5, busy=(None, None), cobot_done={1, 3}, operator_done={2},
           agent=td["agent"].item(), mask={0}, reward=-1.0, done=True)
    assert int(td["episode", "num_steps"][0]) == 3  # waiting is not a decision step
    ms, _, _ = execute_orders(env.assembly, [0, 2], [1], [math.nan, 0.25, 0.5])
    assert ms == pytest.approx(1.5)


def test_wait_not_offered_without_waiting_or_when_nobody_else_can_work() -> None:
    env = tiny_env(PREC3, waiting=True)
    td = env.reset()
    td = act(env, td, [3])  # cobot busy on 3 until 1.0; operator cannot work (2 is blocked)
    # next decision: cobot at 1.0; operator idle with nothing available -> wait not offered
    expect(env, td, clock=1.0, busy=(None, None), cobot_done={3}, operator_done=set(),
           agent=COBOT, mask={1}, reward=-1.0)
    env2 = tiny_env(PREC3)
    assert set(env2.reset()["action_mask"][0].nonzero().flatten().tolist()) == {1, 3}


# ---- stress setup, 2 iterations -----------------------------------------------------------------
def stress_env(num_envs: int = 1, rest_mode: str = "scale", eta: float = 0.5,
               reward: RewardConfig | None = None, **kw: Any) -> HRCSchedulingEnv:
    cfg = dict(enabled=True, rate=0.25, source="operator", rest_mode=rest_mode, eta=eta,
               rest_minutes=2.0, threshold=0.2, max_consecutive_rests=2)
    cfg.update(kw.pop("stress_kw", {}))
    reward = reward or RewardConfig(kind="stress", base="elapsed", beta=10.0, threshold=0.2)
    return tiny_env(TINY3, num_envs=num_envs, iterations=2, stress=StressConfig(**cfg),
                    reward=reward, **kw)


# per step: action, (elapsed, assigned duration), Λ after the step, for both rest modes
STRESS_SCRIPT = [2, 3, 1, 0, 0, 3, 1, 2]
STRESS_STEPS = [(0.0, 0.25), (1.0, 1.0), (0.5, 0.5), (2.0, 2.0), (2.0, 2.0), (0.0, 0.5),
                (0.5, 0.5), (0.25, 0.25)]
STRESS_LAMBDA = {
    "scale": [0.0, 0.25, 0.375, 0.1875, 0.09375, 0.09375, 0.21875, 0.21875],  # eta = 0.5
    "subtract": [0.0, 0.25, 0.375, 0.125, 0.0, 0.0, 0.125, 0.125],  # eta = 0.25
}


@pytest.mark.parametrize("rest_mode,eta", [("scale", 0.5), ("subtract", 0.25)])
def test_stress_two_iterations_step_by_step(rest_mode: str, eta: float) -> None:
    env = stress_env(rest_mode=rest_mode, eta=eta, log_schedule=True, obs_mode="extended")
    lam = STRESS_LAMBDA[rest_mode]

    def pen(x: float) -> float:
        return 10.0 * (x - 0.2) if x >= 0.2 else 0.0

    r = [-el - pen(lam[k]) for k, (el, _) in enumerate(STRESS_STEPS)]
    lay = env.obs_layout
    td = env.reset()
    expect(env, td, clock=0.0, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={2, 3})  # rest is not valid mid-iteration
    with pytest.raises(ValueError, match="action"):
        act(env, td, [0])
    td = act(env, td, [2])
    expect(env, td, clock=0.0, busy=(2, None), cobot_done=set(), operator_done=set(),
           agent=OPERATOR, mask={1, 3}, stress=lam[0], reward=r[0])
    # the operator takes task 3 (1.0): Λ = 0.25 · 1.0; the cobot frees at 0.25 with nothing to do
    td = act(env, td, [3])
    expect(env, td, clock=1.0, busy=(None, None), cobot_done={2}, operator_done={3},
           agent=OPERATOR, mask={1}, stress=lam[1], reward=r[1])
    assert r[1] == pytest.approx(-1.5)
    td = act(env, td, [1])
    # iteration boundary: all done flags cleared, rest offered with the tasks, cobot first
    expect(env, td, clock=1.5, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={0, 2, 3}, stress=lam[2], reward=r[2])
    assert r[2] == pytest.approx(-2.25)
    o = td["observation"][0]
    assert float(o[lay["at_boundary"]][0]) == 1.0
    assert float(o[lay["iteration_index"]][0]) == 0.5
    assert o[lay["busy_elapsed"]].tolist() == [0.0, 0.0]
    ep = td["episode"]
    assert ep["iteration_times"][0].tolist() == [1.5, 0.0]
    assert ep["iteration_stress"][0].tolist() == pytest.approx([lam[2], 0.0])
    td = act(env, td, [0])  # rest: 2 minutes
    expect(env, td, clock=3.5, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={0, 2, 3}, stress=lam[3], reward=r[3])
    assert float(td["episode", "num_rests"][0]) == 1
    td = act(env, td, [0])  # second rest: the cap (2) is reached, rest no longer offered
    expect(env, td, clock=5.5, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={2, 3}, stress=lam[4], reward=r[4])
    before = snapshot(env)
    with pytest.raises(ValueError, match="action"):
        act(env, td, [0])
    assert_same_state(before, snapshot(env))
    td = act(env, td, [3])  # the second iteration starts at 5.5
    expect(env, td, clock=5.5, busy=(3, None), cobot_done=set(), operator_done=set(),
           agent=OPERATOR, mask={1}, stress=lam[5], reward=r[5])
    o = td["observation"][0]
    assert float(o[lay["at_boundary"]][0]) == 0.0
    assert float(o[lay["iteration_clock"]][0]) == 0.0
    td = act(env, td, [1])
    expect(env, td, clock=6.0, busy=(None, None), cobot_done={3}, operator_done={1},
           agent=COBOT, mask={2}, stress=lam[6], reward=r[6])
    o = td["observation"][0]
    assert float(o[lay["iteration_clock"]][0]) == pytest.approx(0.5)
    td = act(env, td, [2])
    expect(env, td, clock=6.25, busy=(None, None), cobot_done={2, 3}, operator_done={1},
           agent=td["agent"].item(), mask={0}, stress=lam[7], reward=r[7], done=True)
    ep = td["episode"]
    assert float(ep["total_time"][0]) == 6.25
    assert ep["iteration_times"][0].tolist() == [1.5, 0.75]
    assert ep["iteration_stress"][0].tolist() == pytest.approx([lam[2], lam[7]])
    assert int(ep["num_rests"][0]) == 2
    assert int(ep["num_steps"][0]) == 8
    assert float(ep["episode_return"][0]) == pytest.approx(sum(r))
    assert int(ep["steps_above_threshold"][0]) == sum(x >= 0.2 for x in lam)
    assert sum(STRESS_STEPS[k][0] for k in range(8)) == 6.25
    rests = [row for row in env.schedule(0) if row["task"] is None]
    assert rests == [
        {"task": None, "agent": "rest", "start": 1.5, "end": 3.5, "iteration": 1},
        {"task": None, "agent": "rest", "start": 3.5, "end": 5.5, "iteration": 1},
    ]


@pytest.mark.parametrize("kind,base", [("elapsed", "elapsed"), ("task_duration", "elapsed"),
                                       ("stress", "elapsed"), ("stress", "task_duration")])
def test_stress_setup_reward_variants(kind: str, base: str) -> None:
    beta, thr = 7.0, 0.3
    env = stress_env(reward=RewardConfig(kind=kind, base=base, beta=beta, threshold=thr))
    lam = STRESS_LAMBDA["scale"]
    td = env.reset()
    rewards = []
    for a in STRESS_SCRIPT:
        td = act(env, td, [a])
        rewards.append(float(td["reward"][0, 0]))
    assert bool(td["done"][0, 0])
    b = base if kind == "stress" else kind
    expected = []
    for k, (el, dur) in enumerate(STRESS_STEPS):
        r = -el if b == "elapsed" else -dur
        if kind == "stress" and lam[k] >= thr:
            r -= beta * (lam[k] - thr)
        expected.append(r)
    assert rewards == pytest.approx(expected, abs=1e-5)
    if kind == "elapsed":
        assert sum(rewards) == pytest.approx(-6.25)


def test_steps_above_threshold_counts_equality() -> None:
    """Λ* = 0.25 is hit exactly (0.25 · 1.0 after step 2): "Λ ≥ Λ*" counts it."""
    env = stress_env(stress_kw={"threshold": 0.25},
                     reward=RewardConfig(kind="stress", beta=10.0, threshold=0.25))
    td = env.reset()
    for a in STRESS_SCRIPT:
        td = act(env, td, [a])
    lam = STRESS_LAMBDA["scale"]
    assert int(td["episode", "steps_above_threshold"][0]) == sum(x >= 0.25 for x in lam) == 2


def test_stress_source_both_and_clamp() -> None:
    env = stress_env(stress_kw={"source": "both"})
    td = env.reset()
    lam = []
    for a in (2, 3, 1):
        td = act(env, td, [a])
        lam.append(float(env.stress[0]))
    # cobot task 2 (0.25) also adds stress: 0.0625, then 0.3125, 0.4375
    assert lam == pytest.approx([0.0625, 0.3125, 0.4375])
    env = stress_env(stress_kw={"rate": 2.0})
    td = env.reset()
    lam = []
    for a in (2, 3, 1, 0):
        td = act(env, td, [a])
        lam.append(float(env.stress[0]))
    assert lam == pytest.approx([0.0, 1.0, 1.0, 0.5])  # Λ ← min(1, Λ + λΔ); then a rest


def test_stress_disabled_multi_iteration_has_no_rest_and_no_stress() -> None:
    env = tiny_env(TINY3, iterations=2, log_schedule=True)
    td = env.reset()
    for k, a in enumerate((3, 1, 2, 3, 1, 2)):
        assert not bool(td["action_mask"][0, 0]), k  # rest never valid
        td = act(env, td, [a])
        assert float(env.stress[0]) == 0.0
    assert bool(td["done"][0, 0])
    ep = td["episode"]
    assert float(ep["total_time"][0]) == 1.5
    assert ep["iteration_times"][0].tolist() == [0.75, 0.75]
    assert int(ep["num_rests"][0]) == 0 and int(ep["steps_above_threshold"][0]) == 0
    assert [row["iteration"] for row in env.schedule(0)] == [0, 0, 0, 1, 1, 1]


def test_stress_without_rest_accrues_but_offers_no_rest() -> None:
    env = stress_env(stress_kw={"allow_rest": False})
    td = env.reset()
    for a in (2, 3, 1):
        td = act(env, td, [a])
    # end of iteration 0: straight into iteration 1 (no boundary state), Λ kept
    assert set(td["action_mask"][0].nonzero().flatten().tolist()) == {2, 3}
    assert float(env.stress[0]) == pytest.approx(0.375)
    assert float(env.clock[0]) == 1.5


# ---- nominal optimum, open-loop -------------------------------------------------------------------
def follow_lists(env: HRCSchedulingEnv, orders) -> tuple[TensorDictBase, float]:
    """Each agent runs its list of task indices in order, idling (action 0) when its next task
    is not available or its list is exhausted. ``num_envs == 1``."""
    pos = [0, 0]
    td = env.reset()
    ret = 0.0
    while not bool(td["done"][0, 0]):
        ag = int(td["agent"][0])
        mask = td["action_mask"][0]
        order = orders[ag]
        if pos[ag] < len(order) and bool(mask[order[pos[ag]] + 1]):
            a = order[pos[ag]] + 1
            pos[ag] += 1
        else:
            assert bool(mask[0]), "idle must be offered"
            a = 0
        td = act(env, td, [a])
        ret += float(td["reward"][0, 0])
    assert pos == [len(orders[0]), len(orders[1])]
    return td, ret


def test_nominal_static_schedule_gives_6_055(folder_assembly: Assembly) -> None:
    sched = nominal_schedule(folder_assembly)
    assert sched.makespan == pytest.approx(6.055, abs=1e-9)
    env = HRCSchedulingEnv(Problem(folder_assembly, GaussianTimeModel(folder_assembly, sigma=0.0),
                                   waiting=True), log_schedule=True, seed=0)
    td, ret = follow_lists(env, sched.orders)
    assert float(td["episode", "total_time"][0]) == pytest.approx(6.055, abs=1e-5)
    assert ret == pytest.approx(-6.055, abs=1e-5)
    for row in env.schedule(0):
        i = folder_assembly.index_of(row["task"])
        assert row["agent"] == ("cobot" if sched.agent_of[i] == COBOT else "operator")
        assert row["start"] == pytest.approx(sched.start[i], abs=1e-5)
        assert row["end"] == pytest.approx(sched.end[i], abs=1e-5)


def test_nominal_schedule_repeated_in_stress_scenario(folder_assembly: Assembly) -> None:
    sched = nominal_schedule(folder_assembly)
    env = make_env("stress", num_envs=1, seed=0, waiting=True,
                   operator_model=GaussianTimeModel(folder_assembly, sigma=0.0))
    pos = [0, 0]
    td = env.reset()
    for _ in range(15 * 20 + 10):
        if bool(td["done"][0, 0]):
            break
        if all(p == len(o) for p, o in zip(pos, sched.orders, strict=True)):
            pos = [0, 0]
        ag = int(td["agent"][0])
        order = sched.orders[ag]
        if pos[ag] < len(order):
            a = order[pos[ag]] + 1
            pos[ag] += 1
        else:
            a = 0
        assert bool(td["action_mask"][0, a])
        td = act(env, td, [a])
    ep = td["episode"]
    assert bool(td["done"][0, 0])
    assert float(ep["total_time"][0]) == pytest.approx(15 * 6.055, abs=1e-3)
    assert ep["iteration_times"][0].tolist() == pytest.approx([6.055] * 15, abs=1e-4)
    load = sum(folder_assembly.tasks[i].operator_mean for i in sched.operator_order)
    assert ep["iteration_stress"][0].tolist() == pytest.approx(
        [min(1.0, 0.02 * load * (k + 1)) for k in range(15)], abs=1e-5)
    assert int(ep["num_rests"][0]) == 0


# ---- errors -------------------------------------------------------------------------------------
def test_forbidden_action_raises_and_leaves_state_unchanged() -> None:
    env = make_env("high_variance", num_envs=3, seed=1, log_schedule=True)
    td = env.reset()
    for _ in range(5):
        td = env.rand_action(td)
        td = env.step(td)["next"]
    agent = int(td["agent"][1])
    bad = int((~td["action_mask"][1]).nonzero()[0, 0])
    td = env.rand_action(td)
    td["action"][1] = bad
    before = snapshot(env)
    with pytest.raises(ValueError) as info:
        env.step(td)
    msg = str(info.value)
    assert "env indices [1]" in msg
    assert f"action [{bad}]" in msg
    assert ("cobot" if agent == COBOT else "operator") in msg
    assert_same_state(before, snapshot(env))
    # the same tensordict with a valid action goes through
    td["action"][1] = int(td["action_mask"][1].nonzero()[0, 0])
    env.step(td)


@pytest.mark.parametrize("action,exc", [
    (torch.tensor([1.0]), TypeError),
    (torch.tensor([True]), TypeError),
    (torch.tensor([[1, 2]]), ValueError),
    (torch.tensor([[[1]]]), ValueError),
    (torch.tensor([-1]), ValueError),
    (torch.tensor([21]), ValueError),
    (torch.tensor([99]), ValueError),
])
def test_bad_action_dtype_shape_range(action: torch.Tensor, exc: type) -> None:
    env = make_env("low_variance", num_envs=1)
    td = env.reset()
    td["action"] = action
    before = snapshot(env)
    with pytest.raises(exc):
        env.step(td)
    assert_same_state(before, snapshot(env))


def test_missing_action_raises_and_int32_action_accepted() -> None:
    env = make_env("low_variance", num_envs=2)
    td = env.reset()
    before = snapshot(env)
    with pytest.raises((ValueError, KeyError)):
        env.step(td)
    assert_same_state(before, snapshot(env))
    td["action"] = (td["action_mask"][:, 1:].int().argmax(-1) + 1).to(torch.int32)
    out = env.step(td)["next"]  # any integer dtype is accepted
    assert not out["done"].any()
    td = env.reset()
    td["action"] = (td["action_mask"][:, 1:].int().argmax(-1) + 1).unsqueeze(-1)  # [N, 1]
    env.step(td)


def test_terminated_env_takes_only_the_noop() -> None:
    env = tiny_env(num_envs=2, log_schedule=True)
    td = env.reset()
    for a in (3, 4, 1, 2):
        td = act(env, td, [a, a])
    assert td["done"].all()
    assert td["action_mask"].tolist() == [[True, False, False, False, False]] * 2
    before = snapshot(env)
    with pytest.raises(ValueError, match=r"env indices \[1\] are terminated"):
        act(env, td, [0, 2])
    assert_same_state(before, snapshot(env))
    # action 0 on a terminated env is a no-op: reward 0, state frozen, still done
    nxt = act(env, td, [0, 0])
    assert nxt["reward"].tolist() == [[0.0], [0.0]]
    assert nxt["done"].all()
    assert_same_state(before, snapshot(env))
    assert float(nxt["episode", "total_time"][0]) == 1.0
    assert int(nxt["episode", "num_steps"][0]) == 4
    # also with the stress reward while Λ ≥ Λ* (no penalty once the episode is over)
    env = stress_env()
    td = env.reset()
    for a in STRESS_SCRIPT:
        td = act(env, td, [a])
    assert bool(td["done"][0, 0]) and float(env.stress[0]) >= 0.2
    ret = float(td["episode", "episode_return"][0])
    for _ in range(3):
        td = act(env, td, [0])
        assert float(td["reward"][0, 0]) == 0.0
    assert float(td["episode", "episode_return"][0]) == ret
    assert int(td["episode", "steps_above_threshold"][0]) == 4


def test_batch_with_staggered_ends_can_be_stepped_to_the_end() -> None:
    """Without resets: finished episodes stay frozen while the others run on."""
    env = make_env("stress", num_envs=6, seed=4, reward="elapsed")
    td = env.reset()
    ret = torch.zeros(6, dtype=torch.float64)
    ended_at = torch.full((6,), -1)
    frozen: dict[int, TensorDictBase] = {}
    for step in range(2000):
        if td["done"].all():
            break
        td = env.rand_action(td)
        assert (td["action"][td["done"].squeeze(-1)] == 0).all()
        td = env.step(td)["next"]
        ret += td["reward"].squeeze(-1).double()
        for i in td["done"].squeeze(-1).nonzero().flatten().tolist():
            if ended_at[i] < 0:
                ended_at[i] = step
                frozen[i] = td["episode"][i].clone()
            else:  # nothing moves after the end
                for key in frozen[i].keys(True, True):
                    assert torch.equal(td["episode"][i][key], frozen[i][key]), key
    assert td["done"].all()
    assert len(set(ended_at.tolist())) > 1  # the episodes did end at different steps
    total = td["episode", "total_time"].double()
    assert ret.tolist() == pytest.approx((-total).tolist(), abs=1e-3)
    assert td["episode", "episode_return"].double().tolist() == pytest.approx(ret.tolist(),
                                                                             abs=1e-3)


# ---- random policies on every scenario ------------------------------------------------------------
def run_random(env: HRCSchedulingEnv, min_episodes: int, max_steps: int = 4000) -> list[list]:
    """Mask-respecting random play with partial resets; checks per-step invariants and returns
    the finished episodes per env (schedule, sampled times, stats, return)."""
    asm, N, T = env.assembly, env.num_envs, env.assembly.num_tasks
    feas = torch.tensor([[t.cobot_ok for t in asm.tasks], [t.operator_ok for t in asm.tasks]])
    scfg = env.stress_cfg
    ar = torch.arange(N)
    assigned = torch.zeros(N, T, dtype=torch.bool)
    iters_done = torch.zeros(N, dtype=torch.long)
    cons = torch.zeros(N, dtype=torch.long)
    ret = torch.zeros(N, dtype=torch.float64)
    finished: list[list] = [[] for _ in range(N)]
    td = env.reset()
    prev_clock = env.clock.clone()
    for _ in range(max_steps):
        mask, agent = td["action_mask"], td["agent"]
        # the mask, rebuilt from what was assigned so far in this iteration
        assert torch.equal(mask[:, 1:], ~assigned & feas[agent])
        boundary = ~assigned.any(1) & (iters_done > 0)
        exp_rest = boundary & (cons < scfg.max_consecutive_rests) & scfg.rest_enabled
        assert torch.equal(mask[:, 0], exp_rest)
        assert mask.any(1).all()
        # the agent decided for is idle; the cobot goes first when it can work
        assert (env.busy[ar, agent] == -1).all()
        cobot_can = (env.busy[:, COBOT] == -1) & (~assigned & feas[COBOT]).any(1)
        assert (agent[cobot_can] == COBOT).all()
        td = env.rand_action(td)
        a = td["action"]
        assert mask.gather(1, a.unsqueeze(-1)).all(), "rand_action picked an invalid action"
        td = env.step(td)
        nxt = td["next"]
        assert (env.clock >= prev_clock).all(), "the clock went back"
        ret += nxt["reward"].squeeze(-1).double()
        is_task = a > 0
        assigned[ar[is_task], a[is_task] - 1] = True
        cons = torch.where(is_task, 0, cons + 1)
        full = assigned.all(1)
        assigned[full] = False
        iters_done += full.long()
        cons[full] = 0
        done = nxt["done"].squeeze(-1)
        assert torch.equal(nxt["terminated"].squeeze(-1), done)
        assert not nxt["truncated"].any()
        for i in done.nonzero().flatten().tolist():
            assert int(iters_done[i]) == env.iterations
            assert nxt["action_mask"][i].tolist() == [True] + [False] * T
            finished[i].append({"rows": env.schedule(i), "op_times": env.op_times[i].clone(),
                                "stats": nxt["episode"][i].clone(), "ret": float(ret[i])})
        td = env.maybe_reset(step_mdp(td))
        if done.any():
            ret[done] = 0.0
            assigned[done] = False
            iters_done[done] = 0
            cons[done] = 0
            assert (env.clock[done] == 0).all()
        prev_clock = env.clock.clone()
        if all(len(f) >= min_episodes for f in finished):
            return finished
    raise AssertionError("episodes did not finish")


def check_episode(env: HRCSchedulingEnv, ep: dict) -> None:
    """Replay one logged episode against docs/model.md §3–§5, independently of the env's internals."""
    asm, T, n_iter = env.assembly, env.assembly.num_tasks, env.iterations
    scfg, rcfg = env.stress_cfg, env.reward_cfg
    rows, opt, st = ep["rows"], ep["op_times"].double(), ep["stats"]
    lam, ret_dur, pen, above, rests = 0.0, 0.0, 0.0, 0, 0
    it, seen, run = 0, set(), 0
    boundary_time = 0.0
    free = [0.0, 0.0]
    iter_times, iter_stress = [], []
    for r in rows:
        if r["task"] is None:
            assert r["agent"] == "rest" and scfg.rest_enabled
            assert not seen and it > 0, "rest mid-iteration"
            assert r["start"] == pytest.approx(boundary_time, abs=1e-4)
            assert r["end"] - r["start"] == pytest.approx(scfg.rest_minutes, abs=1e-4)
            boundary_time = r["end"]
            run += 1
            rests += 1
            assert run <= scfg.max_consecutive_rests
            lam = lam * (1 - scfg.eta) if scfg.rest_mode == "scale" else max(0.0, lam - scfg.eta)
            dur = scfg.rest_minutes
        else:
            assert r["iteration"] == it
            if not seen:  # the iteration starts: both agents free
                assert r["start"] == pytest.approx(boundary_time, abs=1e-4)
                free = [r["start"], r["start"]]
            i = asm.index_of(r["task"])
            assert i not in seen, "task done twice in an iteration"
            seen.add(i)
            ag = COBOT if r["agent"] == "cobot" else OPERATOR
            task = asm.tasks[i]
            assert task.cobot_ok if ag == COBOT else task.operator_ok, "agent not allowed"
            dur = task.cobot_time if ag == COBOT else float(opt[it, i])
            assert r["end"] - r["start"] == pytest.approx(dur, abs=1e-4)
            # no overlap, and no unforced idling (no precedence here: work-conserving)
            assert r["start"] == pytest.approx(free[ag], abs=1e-4)
            free[ag] = r["end"]
            run = 0
            if scfg.enabled and (ag == OPERATOR or scfg.source == "both"):
                lam = min(1.0, lam + scfg.rate * dur)
            if len(seen) == T:
                end = max(free)
                iter_times.append(end - boundary_time)
                iter_stress.append(lam)
                boundary_time = end
                it += 1
                seen = set()
        ret_dur -= dur
        if scfg.enabled and lam >= scfg.threshold:
            above += 1
        if rcfg.kind == "stress" and lam >= rcfg.threshold:
            pen += rcfg.beta * (lam - rcfg.threshold)
    assert it == n_iter and not seen
    total = boundary_time
    assert float(st["total_time"]) == pytest.approx(total, abs=2e-4)
    assert max(r["end"] for r in rows) == pytest.approx(total, abs=2e-4)
    assert st["iteration_times"].tolist() == pytest.approx(iter_times, abs=2e-4)
    assert st["iteration_stress"].tolist() == pytest.approx(iter_stress, abs=1e-4)
    assert int(st["num_rests"]) == rests
    assert int(st["num_steps"]) == len(rows)
    assert int(st["steps_above_threshold"]) == above
    assert float(st["episode_return"]) == pytest.approx(ep["ret"], rel=1e-5, abs=1e-3)
    base = rcfg.base if rcfg.kind == "stress" else rcfg.kind
    expected = (-float(st["total_time"]) if base == "elapsed" else ret_dur) - pen
    assert ep["ret"] == pytest.approx(expected, rel=1e-5, abs=5e-4)
    if rcfg.kind == "elapsed":
        assert ep["ret"] == pytest.approx(-float(st["total_time"]), abs=5e-4)


@pytest.mark.parametrize("reward", ["elapsed", "task_duration", "stress"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_random_policy_invariants(scenario: str, reward: str) -> None:
    stress = scenario == "stress"
    env = make_env(scenario, num_envs=6 if stress else 8, seed=17, reward=reward,
                   log_schedule=True)
    assert env.iterations == (15 if stress else 1)
    finished = run_random(env, min_episodes=1 if stress else 2)
    n = 0
    for eps in finished:
        for ep in eps:
            check_episode(env, ep)
            n += 1
    assert n >= env.num_envs
    if stress:
        # episodes of different lengths ended at different steps (staggered partial resets)
        assert len({len(eps[0]["rows"]) for eps in finished}) > 1
        assert any(int(eps[0]["stats"]["num_rests"]) > 0 for eps in finished)


# ---- partial resets ---------------------------------------------------------------------------------
def per_env_state(env: HRCSchedulingEnv, i: int) -> dict[str, torch.Tensor]:
    return {k: v[i].clone() for k, v in vars(env).items()
            if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == env.num_envs}


def assert_same_rows(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, equal_nan=True, msg=k)


# even envs rest twice at the boundary; odd envs do not and finish two steps earlier
LONG = [3, 1, 2, 0, 0, 3, 1, 2]
SHORT = [3, 1, 2, 3, 1, 2]


@pytest.mark.parametrize("method", ["reset", "step_and_maybe_reset"])
def test_partial_reset_with_staggered_ends(method: str) -> None:
    N = 5
    env = stress_env(num_envs=N, log_schedule=True)
    twin = stress_env(num_envs=N, log_schedule=True)  # same actions, never reset
    fresh = stress_env(num_envs=N, log_schedule=True)  # a just-reset env
    fresh_obs = fresh.reset()["observation"]
    short = [i % 2 == 1 for i in range(N)]
    td, td_twin = env.reset(), twin.reset()
    for k in range(6):
        actions = torch.tensor([(SHORT if s else LONG)[k] for s in short])
        td["action"] = actions
        td_twin = act(twin, td_twin, actions)
        if method == "reset" or k < 5:
            out = env.step(td)
            td = step_mdp(out)
        else:
            out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
    done = nxt["done"].squeeze(-1)
    assert done.tolist() == short
    assert nxt["episode", "total_time"][done].tolist() == [1.5] * sum(short)
    if method == "reset":
        td["_reset"] = nxt["done"].clone()
        td = env.reset(td)
    for i in range(N):
        # the root tensordict holds the fresh observation where reset, the next one elsewhere
        ref = fresh_obs[i] if short[i] else td_twin["observation"][i]
        assert torch.equal(td["observation"][i], ref)
        assert bool(td["done"][i, 0]) is False
        if short[i]:
            assert_same_rows(per_env_state(env, i), per_env_state(fresh, i))
            assert env.schedule(i) == []
        else:
            assert_same_rows(per_env_state(env, i), per_env_state(twin, i))
            assert env.schedule(i) == twin.schedule(i)
    # continue: long envs finish their episode; reset envs start a new one
    for k in range(6, 8):
        td["action"] = torch.tensor([SHORT[k - 6] if s else LONG[k] for s in short])
        out = env.step(td)
        nxt = out["next"]
        td = step_mdp(out)
    for i in range(N):
        if short[i]:
            expect(env, nxt, clock=0.5, busy=(None, None), cobot_done={3},
                   operator_done={1}, agent=COBOT, mask={2}, stress=0.125, i=i)
            assert int(nxt["episode", "num_steps"][i]) == 2
        else:
            assert bool(nxt["done"][i, 0])
            ep = nxt["episode"][i]
            assert float(ep["total_time"]) == 5.5
            assert ep["iteration_times"].tolist() == [0.75, 0.75]
            assert int(ep["num_rests"]) == 2 and int(ep["num_steps"]) == 8


# ---- TorchRL compliance, reproducibility -----------------------------------------------------------
@pytest.mark.parametrize("num_envs", [1, 64])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_check_env_specs(scenario: str, num_envs: int) -> None:
    env = make_env(scenario, num_envs=num_envs, seed=3)
    check_env_specs(env, seed=None)
    assert env.batch_size == (num_envs,)


def test_check_env_specs_extended_obs() -> None:
    check_env_specs(make_env("stress", num_envs=4, seed=3, obs_mode="extended"), seed=None)


@pytest.mark.parametrize("scenario", ["high_variance", "stress", "bimodal"])
def test_same_seed_same_trajectory(scenario: str) -> None:
    def roll(seed: int) -> TensorDictBase:
        env = make_env(scenario, num_envs=4, seed=seed)
        return env.rollout(60, break_when_any_done=False)

    a, b, c = roll(5), roll(5), roll(6)
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["action"], c["action"])
    assert not torch.equal(a["next", "reward"], c["next", "reward"])


def test_set_seed_reproduces() -> None:
    env = make_env("high_variance", num_envs=4, seed=0)
    env.set_seed(42)
    a = env.rollout(25, break_when_any_done=False)
    env.set_seed(42)
    b = env.rollout(25, break_when_any_done=False)
    assert torch.equal(a["action"], b["action"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])


def test_rand_action_only_valid_and_roughly_uniform() -> None:
    env = make_env("low_variance", num_envs=256, seed=9)
    td = env.reset()
    mask = td["action_mask"]
    counts = torch.zeros(env.action_spec.n)
    for _ in range(200):
        a = env.rand_action(td)["action"]
        assert mask.gather(1, a.unsqueeze(-1)).all()
        counts += torch.bincount(a, minlength=env.action_spec.n)
    # the first decision: the cobot, any of its 13 tasks
    valid = mask[0]
    assert torch.equal(mask, valid.expand_as(mask))
    assert (counts[~valid] == 0).all()
    freq = counts[valid] / counts.sum()
    assert freq.tolist() == pytest.approx([1 / int(valid.sum())] * int(valid.sum()), abs=0.01)


def test_uniform_valid_edges() -> None:
    from hrc_torchrl.sim.batched_env import uniform_valid

    mask = torch.tensor([[False, True, False, True, True]] * 4 + [[True] + [False] * 4])
    below_one = 1.0 - 2.0 ** -24  # the largest float32 below 1: u * 3 rounds up to 3.0
    u = torch.tensor([0.0, 0.34, 0.67, below_one, below_one])
    assert uniform_valid(mask, u).tolist() == [1, 3, 4, 4, 0]
    batched = uniform_valid(mask.expand(2, 5, 5), u.expand(2, 5))  # any leading batch dims
    assert batched.tolist() == [[1, 3, 4, 4, 0]] * 2
    wide = torch.ones(1, 40_000, dtype=torch.bool)  # int32 running count
    assert uniform_valid(wide, torch.tensor([below_one])).tolist() == [39_999]


def test_rand_action_single_valid_action() -> None:
    env = tiny_env()
    td = env.reset()
    td = act(env, td, [3])
    td = act(env, td, [4])
    assert set(td["action_mask"][0].nonzero().flatten().tolist()) == {1}  # a single valid action
    for _ in range(20):
        assert int(env.rand_action(td)["action"][0]) == 1


def test_operator_times_hidden_and_bank_used() -> None:
    asm = Assembly.from_dict(TINY4)
    times = torch.full((3, 1, 4), math.nan)
    times[:, 0, 0] = torch.tensor([0.5, 0.25, 1.0])  # task 1, per episode
    times[:, 0, 2] = 1.0
    times[:, 0, 3] = 0.25
    env = HRCSchedulingEnv(Problem(asm, OperatorTimeBank(asm, times)), num_envs=3, seed=0)
    td = env.reset()
    obs0 = td["observation"]
    assert torch.equal(obs0[0], obs0[1]) and torch.equal(obs0[1], obs0[2])  # times hidden
    for a in (2, 1):  # cobot: 2 (0.25); operator: 1 (0.5 / 0.25 / 1.0)
        td = act(env, td, [a] * 3)
    assert env.clock.tolist() == [0.25] * 3 and td["agent"].tolist() == [COBOT] * 3
    assert torch.equal(td["observation"][0], td["observation"][2])  # still hidden
    td = act(env, td, [3] * 3)  # cobot: 3 (0.75) until 1.0
    # the operator frees at 0.5 / 0.25 / 1.0; in env 2 both free at 1.0 and the cobot goes first
    assert env.clock.tolist() == [0.5, 0.25, 1.0]
    assert td["agent"].tolist() == [OPERATOR, OPERATOR, COBOT]
    with pytest.raises(ValueError, match="exhausted"):
        env.reset()


def test_extended_obs_fields() -> None:
    env = tiny_env(obs_mode="extended")
    lay = env.obs_layout
    td = env.reset()
    o = td["observation"][0]
    assert o[lay["busy_elapsed"]].tolist() == [0.0, 0.0]
    assert [float(o[lay[k]][0]) for k in ("iteration_clock", "iteration_index",
                                          "at_boundary")] == [0.0, 0.0, 0.0]
    td = act(env, td, [3])  # cobot: 3 (0.75) from 0
    td = act(env, td, [4])  # operator: 4 (0.25) -> clock 0.25, cobot busy for 0.25 so far
    o = td["observation"][0]
    assert o[lay["busy_elapsed"]].tolist() == [0.25, 0.0]
    assert float(o[lay["iteration_clock"]][0]) == 0.25
    td = act(env, td, [1])  # operator: 1 at 0.25 -> both end at 0.75
    o = td["observation"][0]
    assert o[lay["busy_elapsed"]].tolist() == [0.0, 0.0]
    assert float(o[lay["iteration_clock"]][0]) == 0.75
    # along the nominal folder schedule: elapsed time of each task in progress, from the log
    folder = make_env("low_variance", obs_mode="extended", waiting=True, log_schedule=True,
                      operator_model=GaussianTimeModel(make_env().assembly, sigma=0.0))
    lay_f = folder.obs_layout
    sched = nominal_schedule(folder.assembly)
    pos = [0, 0]
    td = folder.reset()
    checked = 0
    while not bool(td["done"][0, 0]):
        of = td["observation"][0]
        clock = float(folder.clock[0])
        rows = folder.schedule(0)
        for ag, name in ((COBOT, "cobot"), (OPERATOR, "operator")):
            mine = [r for r in rows if r["agent"] == name]
            running = mine and mine[-1]["end"] > clock + 1e-6
            want = clock - mine[-1]["start"] if running else 0.0
            assert float(of[lay_f["busy_elapsed"]][ag]) == pytest.approx(want, abs=1e-5)
            checked += bool(running and mine[-1]["start"] > 0)
        assert float(of[lay_f["iteration_clock"]][0]) == pytest.approx(clock, abs=1e-5)
        ag = int(td["agent"][0])
        order = sched.orders[ag]
        a = order[pos[ag]] + 1 if pos[ag] < len(order) else 0
        pos[ag] += a > 0
        td = act(folder, td, [a])
    assert checked > 5
    # the paper part of the extended observation equals the paper observation
    paper = tiny_env()
    tdp = paper.reset()
    for a in (3, 4, 1):
        tdp = act(paper, tdp, [a])
    assert torch.equal(o[: paper.obs_dim], tdp["observation"][0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("scenario", ["high_variance", "stress"])
def test_cuda_matches_cpu(scenario: str) -> None:
    """Same operator times (a bank) and a deterministic policy: cpu and cuda trajectories agree."""
    asm = make_env(scenario).assembly
    iters = 15 if scenario == "stress" else 1
    times = GaussianTimeModel(asm, 0.2).sample((32, iters), torch.Generator().manual_seed(0))
    trajs = []
    for device in ("cpu", "cuda"):
        env = make_env(scenario, num_envs=32, seed=0, device=device,
                       operator_model=OperatorTimeBank(asm, times.clone(), device=device))
        assert env.device.type == device
        td = env.reset()
        out = []
        while not td["done"].any():
            mask = td["action_mask"]
            # deterministic: the highest-numbered valid task (never rests)
            td["action"] = mask.int().cumsum(-1).argmax(-1)
            td = env.step(td)["next"]
            assert td["reward"].device.type == device
            out.append(td.select("observation", "reward", "action_mask", "agent", "done",
                                 ("episode", "total_time")).cpu())
        trajs.append(out)
    assert len(trajs[0]) == len(trajs[1]) == 20 * iters
    for a, b in zip(trajs[0], trajs[1], strict=True):
        for key in a.keys(True, True):
            torch.testing.assert_close(a[key], b[key], msg=str(key))


# ---- the rules (sim/rules.py): one implementation for scalars and tensors -----------------------
@pytest.mark.parametrize("rest_mode", ["scale", "subtract"])
@pytest.mark.parametrize("kind,base", [("elapsed", "elapsed"), ("task_duration", "elapsed"),
                                       ("stress", "elapsed"), ("stress", "task_duration")])
def test_rules_give_the_same_float32_bits_on_scalars_and_tensors(rest_mode, kind, base) -> None:
    g = torch.Generator().manual_seed(0)
    level = torch.rand(256, generator=g)  # Λ in [0, 1), float32
    level[:8] = torch.tensor([0.0, 0.6, 1.0, 0.25, 0.599999, 0.600001, 0.9, 0.1])
    dur = torch.rand(256, generator=g) * 3.0
    elapsed = torch.rand(256, generator=g) * 2.0
    rest = torch.rand(256, generator=g) < 0.3
    stress = StressConfig(enabled=True, rate=0.37, rest_mode=rest_mode, eta=0.3,
                          rest_minutes=1.5, threshold=0.6, max_consecutive_rests=3)
    reward = RewardConfig(kind=kind, base=base, beta=100.0, threshold=0.6)
    tensor = {
        "work": rules.stress_after_work(level, dur, stress),
        "rest": rules.stress_after_rest(level, stress),
        "reward": rules.step_reward(reward, elapsed=elapsed, duration=dur, rest=rest,
                                    rest_minutes=stress.rest_minutes, stress_after=level),
        "above": rules.above_threshold(level, stress),
    }
    for i in range(256):
        lv, d, el = np.float32(level[i]), np.float32(dur[i]), np.float32(elapsed[i])
        scalar = {
            "work": rules.stress_after_work(lv, d, stress),
            "rest": rules.stress_after_rest(lv, stress),
            "reward": rules.step_reward(reward, elapsed=el, duration=d, rest=bool(rest[i]),
                                        rest_minutes=np.float32(stress.rest_minutes),
                                        stress_after=lv),
            "above": rules.above_threshold(lv, stress),
        }
        for key, v in scalar.items():
            assert np.float32(v).tobytes() == tensor[key][i].numpy().astype(np.float32).tobytes(), \
                (key, i, v, tensor[key][i])
    assert float(rules.stress_after_work(np.float32(0.9), np.float32(2.0), stress)) == 1.0  # clamps
    assert float(rules.stress_after_rest(np.float32(0.1), stress)) == \
        (pytest.approx(0.07) if rest_mode == "scale" else 0.0)
    rest_ok = rules.rest_allowed(torch.tensor([True, True, False]), torch.tensor([2, 3, 0]), stress)
    assert rest_ok.tolist() == [True, False, False]
    assert rules.rest_allowed(True, 2, stress) and not rules.rest_allowed(True, 3, stress)
    off = StressConfig(enabled=False)
    assert not rules.rest_allowed(True, 0, off) and not rules.above_threshold(np.float32(0.9), off)
    assert not rules.rest_allowed(torch.tensor([True]), torch.tensor([0]), off).any()
