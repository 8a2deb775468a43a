"""The wait action (docs/waiting.md): action 0 inside an iteration with ``Problem.waiting``.

On ``conf/assemblies/wait_example.yaml`` (deterministic times) waiting is the optimum: 1.5 min
against 1.8 min for the best schedule that never idles. Checked: the whole state after every step,
the mask of the wait action, that waiting never deadlocks, an exhaustive search of both MDPs, and
that ``static``, ``dispatch`` and a short real training run reach the optimum.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_env import PREC3, act, expect, stress_env, tiny_env

from hrc_torchrl.config import compose_config, make_env, problem_from_cfg
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation.runner import run_scheduler, sample_folders
from hrc_torchrl.problem.assembly import COBOT, OPERATOR, load_assembly
from hrc_torchrl.problem.operator_models import GaussianTimeModel
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers import static as static_mod
from hrc_torchrl.schedulers.dispatch import DispatchScheduler
from hrc_torchrl.sim import HRCSchedulingEnv

ROOT = Path(__file__).resolve().parents[1]
WAIT_YAML = ROOT / "conf" / "assemblies" / "wait_example.yaml"
A, B, C, D = 1, 2, 3, 4  # task ids of wait_example.yaml (action = index + 1 = id here)


def wait_data() -> dict:
    asm = load_assembly(WAIT_YAML)
    return asm.to_dict()


def wait_env(waiting: bool = True, num_envs: int = 1, **kw) -> HRCSchedulingEnv:
    return tiny_env(wait_data(), num_envs=num_envs, waiting=waiting, **kw)


def state_flags(env: HRCSchedulingEnv, i: int = 0) -> tuple[list[bool], list[int], int]:
    s = env.state[i]
    return s["waiting"].tolist(), s["in_progress"].nonzero().flatten().tolist(), int(s["num_steps"])


# ---- the whole state along the optimal schedule -------------------------------------------------
def test_wait_example_step_by_step() -> None:
    env = wait_env()
    td = env.reset()
    # t=0: the operator is idle with tasks it may start, so the cobot may wait
    expect(env, td, clock=0.0, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={0, C, D})
    assert state_flags(env) == ([False, False], [], 0)
    td = act(env, td, [D])
    expect(env, td, clock=0.0, busy=(D, None), cobot_done=set(), operator_done=set(),
           agent=OPERATOR, mask={0, A, C}, reward=0.0)
    td = act(env, td, [A])  # D ends at 0.2; B waits for A: the cobot's only task is C
    expect(env, td, clock=0.2, busy=(None, A), cobot_done={D}, operator_done=set(),
           agent=COBOT, mask={0, C}, reward=-0.2)
    assert state_flags(env) == ([False, False], [A - 1], 2)
    td = act(env, td, [0])  # the cobot waits until A ends at 1.0
    expect(env, td, clock=1.0, busy=(None, None), cobot_done={D}, operator_done={A},
           agent=COBOT, mask={0, B, C}, reward=-0.8)
    assert state_flags(env) == ([False, False], [], 2)  # a wait is no decision step
    td = act(env, td, [B])
    expect(env, td, clock=1.0, busy=(B, None), cobot_done={D}, operator_done={A},
           agent=OPERATOR, mask={0, C}, reward=0.0)
    td = act(env, td, [C])  # B ends at 1.3 (the cobot has nothing left), C at 1.5
    expect(env, td, clock=1.5, busy=(None, None), cobot_done={B, D}, operator_done={A, C},
           agent=int(td["agent"][0]), mask={0}, reward=-0.5, done=True)
    assert float(td["episode", "total_time"][0]) == pytest.approx(1.5)
    assert float(td["episode", "episode_return"][0]) == pytest.approx(-1.5)
    assert int(td["episode", "num_steps"][0]) == 4


def test_wait_state_between_wait_and_completion() -> None:
    """A wait while the other agent is idle: the other agent is decided for at once, and the
    waiting agent is decided for again only after the next completion."""
    env = wait_env()
    td = env.reset()
    td = act(env, td, [0])  # the cobot waits at t=0
    expect(env, td, clock=0.0, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=OPERATOR, mask={A, C}, reward=0.0)  # nobody busy: the operator cannot wait
    assert state_flags(env) == ([True, False], [], 0)
    td = act(env, td, [A])
    expect(env, td, clock=1.0, busy=(None, None), cobot_done=set(), operator_done={A},
           agent=COBOT, mask={0, B, C, D}, reward=-1.0)
    assert state_flags(env) == ([False, False], [], 1)


# ---- the paper's MDP: no wait -------------------------------------------------------------------
def test_without_waiting_the_cobot_must_take_c() -> None:
    env = wait_env(waiting=False)
    td = env.reset()
    expect(env, td, clock=0.0, busy=(None, None), cobot_done=set(), operator_done=set(),
           agent=COBOT, mask={C, D})
    td = act(env, td, [D])
    td = act(env, td, [A])
    expect(env, td, clock=0.2, busy=(None, A), cobot_done={D}, operator_done=set(),
           agent=COBOT, mask={C}, reward=-0.2)
    with pytest.raises(ValueError, match="not allowed by the action mask"):
        act(env, td, [0])


def _all_makespans(waiting: bool) -> dict[tuple[int, ...], float]:
    """Every action sequence of the deterministic wait_example and its makespan (exhaustive)."""
    out: dict[tuple[int, ...], float] = {}
    env = wait_env(waiting=waiting)

    def replay(seq):
        td = env.reset()
        for a in seq:
            td = act(env, td, [a])
        return td

    todo = [()]
    while todo:
        seq = todo.pop()
        td = replay(seq)
        if bool(td["done"][0, 0]):
            out[seq] = float(td["episode", "total_time"][0])
            continue
        assert len(seq) < 12, "no episode may run this long (a deadlock?)"
        todo += [seq + (a,) for a in td["action_mask"][0].nonzero().flatten().tolist()]
    return out


def test_exhaustive_search_waiting_is_the_optimum() -> None:
    paper = _all_makespans(waiting=False)
    waits = _all_makespans(waiting=True)
    assert min(paper.values()) == pytest.approx(1.8)
    assert max(paper.values()) == pytest.approx(3.5)
    assert min(waits.values()) == pytest.approx(1.5)
    # every optimal sequence waits; every sequence without a wait is one of the paper's MDP
    assert all(0 in seq for seq, ms in waits.items() if ms < 1.8 - 1e-6)
    assert {s: m for s, m in waits.items() if 0 not in s} == paper


# ---- the mask of the wait action ----------------------------------------------------------------
def test_wait_masked_when_nobody_can_complete_next() -> None:
    env = tiny_env(PREC3, waiting=True)
    td = env.reset()
    td = act(env, td, [3])  # cobot on 3 until 1.0; the operator's only task (2) waits for 1
    expect(env, td, clock=1.0, busy=(None, None), cobot_done={3}, operator_done=set(),
           agent=COBOT, mask={1}, reward=-1.0)


def test_action_zero_at_a_boundary_is_still_rest() -> None:
    """With waiting on, action 0 at an iteration boundary rests exactly as before."""
    runs = {}
    for waiting in (False, True):
        env = stress_env(waiting=waiting)
        td = env.reset()
        for a in (2, 3, 1):  # the first folder: cobot 2, cobot 3, operator 1 -> boundary
            td = act(env, td, [a])
        assert bool(env.state["at_boundary"][0])
        assert bool(td["action_mask"][0, 0])
        clock = float(env.clock[0])
        td = act(env, td, [0])
        assert float(env.clock[0]) == pytest.approx(clock + 2.0)
        assert int(env.state["num_rests"][0]) == 1
        runs[waiting] = (td["observation"].clone(), float(td["reward"][0, 0]))
    assert torch.equal(runs[False][0], runs[True][0]) and runs[False][1] == runs[True][1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_waiting_never_deadlocks_under_wait_first_policies(seed: int) -> None:
    """Wait whenever allowed (else a random valid task): every episode ends, and every state
    has a valid action; the folder with precedence-free tasks and the wait example."""
    g = torch.Generator().manual_seed(seed)
    for env in (wait_env(num_envs=16, seed=seed),
                make_env("low_variance", num_envs=16, seed=seed, waiting=True)):
        td = env.reset()
        for _ in range(4 * env.T + 2):
            if bool(td["done"].all()):
                break
            mask = td["action_mask"]
            assert bool(mask.any(-1).all())
            wait = mask[:, 0] & ~td["done"].squeeze(-1)
            u = torch.rand(env.num_envs, generator=g)
            from hrc_torchrl.sim.batched_env import uniform_valid

            action = torch.where(wait, torch.zeros(env.num_envs, dtype=torch.long),
                                 uniform_valid(mask, u))
            td = act(env, td, action.tolist())
        assert bool(td["done"].all())


def test_waiting_config_switch() -> None:
    cfg = compose_config(["env.waiting=true"])
    assert problem_from_cfg(cfg).waiting is True
    assert problem_from_cfg(compose_config([])).waiting is False  # the paper's MDP by default
    with pytest.raises(ConfigError, match=r"env.waiting: expected true/false, got 'yes'"):
        problem_from_cfg(compose_config(["env.waiting=yes"]))
    asm = load_assembly(WAIT_YAML)
    with pytest.raises(ConfigError, match=r"env.waiting: expected true or false, got 1"):
        Problem(asm, GaussianTimeModel(asm, sigma=0.0), waiting=1)


# ---- schedulers reach the optimum -----------------------------------------------------------------
def _wait_problem(waiting: bool) -> Problem:
    cfg = compose_config([f"assembly={WAIT_YAML}", "scenario=low_variance",
                          "scenario.operator_model.sigma=0.0", f"env.waiting={str(waiting).lower()}"])
    return problem_from_cfg(cfg)


def test_dispatch_and_static_reach_the_optimum() -> None:
    times = sample_folders(_wait_problem(True), 4, seed=0)
    for waiting, want in ((True, 1.5), (False, 3.5)):
        res = run_scheduler(_wait_problem(waiting), DispatchScheduler(), times, check_actions=True)
        assert res.total_time.tolist() == pytest.approx([want] * 4)
    static = static_mod.static_scheduler(_wait_problem(False).assembly)
    res = run_scheduler(_wait_problem(False), static, times, check_actions=True)  # lists wait
    assert res.total_time.tolist() == pytest.approx([1.5] * 4)


def test_trained_policy_reaches_the_optimum(tmp_path: Path) -> None:
    """A real (short) training run with the wait action on wait_example: the greedy policy's
    makespan is the optimum 1.5 min (the best never-idle schedule is 1.8)."""
    from hrc_torchrl.config import compose_config
    from hrc_torchrl.train import train

    run = tmp_path / "run"
    cfg = compose_config([f"assembly={WAIT_YAML}", "scenario=low_variance",
                          "scenario.operator_model.sigma=0.0", "env.waiting=true",
                          "env.obs_mode=extended", "train.episodes=1500", "loss.tau=0.01",
                          "train.eval_every_frames=500", "train.eval_episodes=8",
                          "train.final_eval_episodes=8", "logger=csv",
                          "train.progress_bar=false"])
    train(cfg, run)
    summary = json.loads((run / "eval_summary.json").read_text())
    assert summary["eval_total_time_mean"] == pytest.approx(1.5, abs=1e-5)


def test_wait_estimate_on_the_example() -> None:
    """At 0.2 (cobot free, operator on A until 1.0): waiting is estimated at 1.5 - 0.2 minutes
    left, taking C at 3.5 - 0.2; ``dispatch`` therefore waits (action 0)."""
    from hrc_torchrl.sim.makespan_estimate import MakespanPotential

    env = wait_env()
    td = env.reset()
    td = act(env, td, [D])
    td = act(env, td, [A])
    est = MakespanPotential(env, [1.0, 0.0, 0.5, 0.0])
    assert float(est.wait_left(td["agent"])[0]) == pytest.approx(1.3)
    assert float(est.candidate_left(td["agent"])[0, C - 1]) == pytest.approx(3.3)
    rule = DispatchScheduler()
    rule.reset(env)
    assert rule.act(td).tolist() == [0]


@pytest.mark.parametrize("sigma", [0.0, 0.1])
def test_rollout_keeps_the_rules_waits_and_simulates_with_waiting(sigma: float) -> None:
    """The look-ahead over ``dispatch`` keeps a wait of the rule (it looks ahead over task
    choices only; every action it takes is valid) and its simulations run with the wait
    action; at sigma 0 it reaches the optimum, as the rule does."""
    from hrc_torchrl.schedulers.lookahead import RolloutScheduler

    cfg = compose_config([f"assembly={WAIT_YAML}", "scenario=low_variance",
                          f"scenario.operator_model.sigma={sigma}", "env.waiting=true"])
    problem = problem_from_cfg(cfg)
    times = sample_folders(problem, 8, seed=0)
    rule = run_scheduler(problem, DispatchScheduler(), times, check_actions=True)
    look = RolloutScheduler(problem.operator_model, samples=8)
    res = run_scheduler(problem, look, times, check_actions=True)
    assert all(sim.wait_enabled for sim, _ in look._sims.values())
    if sigma == 0.0:
        assert res.total_time.tolist() == rule.total_time.tolist() == pytest.approx([1.5] * 8)
