"""Schedulers of docs/model.md §6 on common random numbers: static, static_rest, static_saa, dispatch,
random, rl wrapper, clairvoyant bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import Categorical
from torchrl.modules import MLP, QValueActor

from hrc_torchrl import schedulers as sch
from hrc_torchrl.config import assembly_from_cfg, compose_config, problem_from_cfg
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation.runner import (
    make_eval_env,
    run_bound,
    run_scheduler,
    sample_folders,
)
from hrc_torchrl.problem.assembly import Assembly, load_assembly
from hrc_torchrl.problem.operator_models import OperatorTimeBank, expected_durations
from hrc_torchrl.schedulers.solver import (
    clairvoyant_makespans,
    execute_orders,
    execute_orders_batch,
    nominal_schedule,
)

SETUP1 = ("low_variance", "high_variance", "bimodal", "measured")
E = 120


@pytest.fixture(scope="module")
def folder() -> Assembly:
    return load_assembly("folder")


@pytest.fixture(scope="module")
def nominal(folder):
    return nominal_schedule(folder)


def _cfg(scenario: str, *extra: str) -> DictConfig:
    return compose_config([f"scenario={scenario}", *extra])  # reward=auto: eq. 3 for stress


PRECEDENCE_ASSEMBLY = {
    "name": "tiny_precedence",
    "tasks": [
        {"id": 1, "agents": ["operator"], "operator_mean": 0.5},
        {"id": 2, "agents": ["cobot"], "cobot_time": 0.4},
        {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 0.6, "operator_mean": 0.5},
        {"id": 4, "agents": ["cobot", "operator"], "cobot_time": 0.3, "operator_mean": 0.35},
        {"id": 5, "agents": ["operator"], "operator_mean": 0.4},
        {"id": 6, "agents": ["cobot"], "cobot_time": 0.7},
        {"id": 7, "agents": ["cobot", "operator"], "cobot_time": 0.5, "operator_mean": 0.45},
    ],
    "precedence": [[1, 3], [2, 4], [3, 6], [4, 5], [1, 7]],
}


@pytest.fixture(scope="module")
def prec_cfg() -> DictConfig:
    cfg = _cfg("high_variance", "scenario.operator_model.sigma=0.15")
    OmegaConf.set_struct(cfg, False)
    cfg.assembly = OmegaConf.create(PRECEDENCE_ASSEMBLY)
    return cfg


def tiny_policy(obs_dim: int, n_actions: int = 21, seed: int = 0) -> QValueActor:
    torch.manual_seed(seed)
    net = MLP(in_features=obs_dim, out_features=n_actions, num_cells=[16])
    return QValueActor(net, in_keys=["observation"], spec=Categorical(n_actions),
                       action_mask_key="action_mask")


# ---- static -----------------------------------------------------------------------------------
def test_static_sigma0_gives_nominal_optimum(folder, nominal) -> None:
    cfg = _cfg("high_variance", "scenario.operator_model.sigma=0.0")
    times = sample_folders(problem_from_cfg(cfg), 4, seed=1)
    res = run_scheduler(problem_from_cfg(cfg), sch.static_scheduler(folder, schedule=nominal), times)
    np.testing.assert_allclose(res.total_time, 6.055, atol=1e-4)
    np.testing.assert_allclose(res.returns, -res.total_time, atol=1e-4)  # reward=elapsed
    bound, optimal = sch.Clairvoyant().solve(folder, times)
    np.testing.assert_allclose(bound, 6.055, atol=1e-6)
    assert optimal.all()


@pytest.mark.parametrize("scenario", ["high_variance", "stress"])
def test_static_equals_list_execution(folder, nominal, scenario) -> None:
    cfg = _cfg(scenario)
    times = sample_folders(problem_from_cfg(cfg), 100, seed=3)
    res = run_scheduler(problem_from_cfg(cfg), sch.static_scheduler(folder, schedule=nominal), times)
    t = times.double().numpy()
    per_iter = np.stack([execute_orders_batch(folder, nominal.cobot_order, nominal.operator_order,
                                              t[:, i])[0] for i in range(t.shape[1])], axis=1)
    np.testing.assert_allclose(res.iteration_times, per_iter, atol=1e-4)
    np.testing.assert_allclose(res.total_time, per_iter.sum(1), atol=1e-3)  # no rests
    for e in range(3):  # the scalar reference implementation agrees
        ms, _, _ = execute_orders(folder, nominal.cobot_order, nominal.operator_order, t[e, 0])
        assert res.iteration_times[e, 0] == pytest.approx(ms, abs=1e-4)


def test_static_with_precedence_idles_and_matches_list_execution(prec_cfg) -> None:
    asm = assembly_from_cfg(prec_cfg)
    sched = nominal_schedule(asm)
    times = sample_folders(problem_from_cfg(prec_cfg), 150, seed=5)
    res = run_scheduler(problem_from_cfg(prec_cfg), sch.static_scheduler(asm, schedule=sched), times,
                        check_actions=True)
    ref = execute_orders_batch(asm, sched.cobot_order, sched.operator_order,
                               times[:, 0].double().numpy())[0]
    np.testing.assert_allclose(res.total_time, ref, atol=1e-4)
    assert (res.num_steps == asm.num_tasks).all()  # idles are not counted as steps


def test_list_blocked_at_a_stress_boundary_is_a_clear_error(prec_cfg) -> None:
    """The env offers rest, not idle, at an iteration boundary: a cobot list that starts with a
    task waiting for the operator can run iteration 1 (idling) but not iteration 2."""
    cfg = compose_config(["scenario=stress"])
    OmegaConf.set_struct(cfg, False)
    cfg.assembly = prec_cfg.assembly
    asm = assembly_from_cfg(cfg)
    lists = sch.ListScheduler(asm, [6, 1, 5], [0, 2, 3, 4])  # task id 7 waits for id 1
    times = sample_folders(problem_from_cfg(cfg), 3, seed=0)
    with pytest.raises(RuntimeError, match="iteration boundary"):
        run_scheduler(problem_from_cfg(cfg), lists, times)


def test_list_scheduler_requires_idle_env(folder, nominal) -> None:
    cfg = _cfg("high_variance")
    times = sample_folders(problem_from_cfg(cfg), 2, seed=0)
    static = sch.static_scheduler(folder, schedule=nominal)
    from hrc_torchrl.config import make_env_from_cfg

    env = make_env_from_cfg(cfg, num_envs=2, operator_model=OperatorTimeBank(folder, times))
    env.reset()
    with pytest.raises(ValueError, match="env.waiting=true"):
        static.reset(env)


# ---- static_rest ------------------------------------------------------------------------------
def test_static_rest_rests_exactly_at_boundaries_above_threshold(folder, nominal) -> None:
    cfg = _cfg("stress")
    times = sample_folders(problem_from_cfg(cfg), 24, seed=7)
    sched = sch.static_scheduler(folder, schedule=nominal, rest_at_threshold=True)
    env = make_eval_env(problem_from_cfg(cfg), sched, times)
    td = env.reset()
    sched.reset(env)
    thr = env.stress_cfg.threshold
    boundary_decisions = rests_seen = 0
    while not bool(td["done"].all()):
        live = ~td["done"].squeeze(-1)
        stress = td["observation"][:, env.obs_layout["stress"]].squeeze(-1)
        at_b = env.at_boundary.clone()
        rests_before = td["episode", "num_rests"].clone()
        action = sched.act(td)
        expect_rest = live & at_b & (stress >= thr) & td["action_mask"][:, 0]
        assert torch.equal((action == 0) & at_b & live, expect_rest)
        assert (action[at_b & (stress < thr)] > 0).all()  # below Λ*: work, no rest
        boundary_decisions += int(at_b.sum())
        td.set("action", torch.where(live, action, 0))
        td = env.step(td)["next"]
        rested = td["episode", "num_rests"] - rests_before
        assert torch.equal(rested > 0, expect_rest)  # mid-iteration action 0 is an idle, not a rest
        rests_seen += int(rested.sum())
    assert boundary_decisions > 0 and rests_seen > 0
    res = run_scheduler(problem_from_cfg(cfg), sched, times)
    assert (res.num_rests > 0).all()
    # every iteration after the rests starts below the threshold, final stress stays bounded
    assert (res.iteration_stress.max(1) < 1.0).all()


# ---- static_saa -------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario", ["high_variance", "bimodal"])
def test_static_saa_not_worse_than_static_on_its_sample(folder, nominal, scenario) -> None:
    cfg = _cfg(scenario)
    model = problem_from_cfg(cfg).operator_model
    res = sch.saa_allocation(folder, model, samples=800, seed=123)
    assert res.method == "enumeration" and res.candidates == 2 ** len(folder.common_tasks)
    gen = torch.Generator().manual_seed(123)
    sample = model.sample((800,), gen).double().numpy()
    saa_ms = execute_orders_batch(folder, res.cobot_order, res.operator_order, sample)[0]
    static_ms = execute_orders_batch(folder, nominal.cobot_order, nominal.operator_order,
                                     sample)[0]
    assert saa_ms.mean() == pytest.approx(res.sample_mean, abs=1e-9)
    assert static_ms.mean() == pytest.approx(res.nominal_mean, abs=1e-9)
    assert saa_ms.mean() <= static_ms.mean() + 1e-12


def test_static_saa_with_precedence(prec_cfg) -> None:
    asm = assembly_from_cfg(prec_cfg)
    model = problem_from_cfg(prec_cfg).operator_model
    res = sch.saa_allocation(asm, model, samples=300, seed=9, max_candidates=2)
    assert "local search" in res.method
    full = sch.saa_allocation(asm, model, samples=300, seed=9)
    assert "enumeration" in full.method and full.candidates == 8
    assert full.sample_mean <= res.sample_mean + 1e-12 <= res.nominal_mean + 1e-12
    times = sample_folders(problem_from_cfg(prec_cfg), 60, seed=11)
    sched = sch.ListScheduler(asm, full.cobot_order, full.operator_order, name="static_saa")
    out = run_scheduler(problem_from_cfg(prec_cfg), sched, times, check_actions=True)
    ref = execute_orders_batch(asm, full.cobot_order, full.operator_order,
                               times[:, 0].double().numpy())[0]
    np.testing.assert_allclose(out.total_time, ref, atol=1e-4)


# ---- validity, CRN, the clairvoyant bound -----------------------------------------------------
@pytest.mark.parametrize("scenario", ["high_variance", "stress", "precedence"])
def test_dispatch_and_random_pick_valid_actions(scenario, prec_cfg) -> None:
    cfg = prec_cfg if scenario == "precedence" else _cfg(scenario)
    times = sample_folders(problem_from_cfg(cfg), 40 if scenario == "stress" else 100, seed=13)
    for s in (sch.DispatchScheduler(), sch.DispatchScheduler(rule="greedy"),
              sch.RandomScheduler(seed=1)):
        res = run_scheduler(problem_from_cfg(cfg), s, times, check_actions=True)
        assert np.isfinite(res.total_time).all() and (res.total_time > 0).all()


def test_random_is_reproducible_and_seeded(folder) -> None:
    cfg = _cfg("high_variance")
    times = sample_folders(problem_from_cfg(cfg), 50, seed=2)
    a = run_scheduler(problem_from_cfg(cfg), sch.RandomScheduler(seed=4), times).total_time
    b = run_scheduler(problem_from_cfg(cfg), sch.RandomScheduler(seed=4), times).total_time
    c = run_scheduler(problem_from_cfg(cfg), sch.RandomScheduler(seed=5), times).total_time
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_common_random_numbers(folder, nominal) -> None:
    cfg = _cfg("stress")
    times = sample_folders(problem_from_cfg(cfg), 30, seed=17)
    np.testing.assert_array_equal(times.numpy(), sample_folders(problem_from_cfg(cfg), 30, seed=17).numpy())  # NaN ok
    assert not torch.equal(times.nan_to_num(), sample_folders(problem_from_cfg(cfg), 30, seed=18).nan_to_num())
    runs = [run_scheduler(problem_from_cfg(cfg), s, times) for s in
            (sch.static_scheduler(folder, schedule=nominal), sch.DispatchScheduler(),
             sch.PolicyScheduler(tiny_policy(70)))]
    for r in runs:  # every env replayed exactly the same folders (NaN: operator cannot work)
        torch.testing.assert_close(r.op_times, times, rtol=0, atol=0, equal_nan=True)
    # chunked runs replay the same folders in the same order
    chunked = run_scheduler(problem_from_cfg(cfg), sch.DispatchScheduler(), times, max_envs=12)
    torch.testing.assert_close(chunked.op_times, times, rtol=0, atol=0, equal_nan=True)
    np.testing.assert_allclose(chunked.total_time, runs[1].total_time, atol=1e-5)


@pytest.mark.parametrize("scenario", SETUP1)
def test_no_scheduler_beats_clairvoyant(folder, nominal, scenario) -> None:
    cfg = _cfg(scenario)
    times = sample_folders(problem_from_cfg(cfg), E, seed=19)
    bound = run_bound(problem_from_cfg(cfg), sch.Clairvoyant(), times)
    assert bound.optimal.all()
    saa, _ = sch.static_saa_scheduler(folder, problem_from_cfg(cfg).operator_model, samples=300, seed=1)
    means = expected_durations(problem_from_cfg(cfg).operator_model, samples=2000, seed=3)
    schedulers = [sch.static_scheduler(folder, schedule=nominal), saa,
                  sch.DispatchScheduler(operator_means=means),
                  sch.DispatchScheduler(rule="greedy"), sch.RandomScheduler(seed=0),
                  sch.PolicyScheduler(tiny_policy(70))]
    for s in schedulers:
        res = run_scheduler(problem_from_cfg(cfg), s, times)
        gap = res.total_time - bound.total_time
        assert gap.min() >= -1e-4, (s.name, gap.min())
    # the bound is the true per-folder optimum: CP-SAT agrees on a few folders
    from hrc_torchrl.schedulers.solver import solve_schedule

    for e in range(2):
        ms = solve_schedule(folder, times[e, 0].double().numpy()).makespan
        assert ms == pytest.approx(bound.total_time[e], abs=1e-3)


def test_clairvoyant_is_setup1_only(folder) -> None:
    with pytest.raises(ValueError, match="setup 1"):
        sch.Clairvoyant().solve(folder, torch.zeros(2, 15, folder.num_tasks))
    times = sample_folders(problem_from_cfg(_cfg("low_variance")), 5, seed=0)
    ms, opt = sch.Clairvoyant().solve(folder, times)
    ref, _ = clairvoyant_makespans(folder, times[:, 0].double().numpy())
    np.testing.assert_array_equal(ms, ref)


# ---- dispatch and the policy wrapper ----------------------------------------------------------
def test_dispatch_beats_static_under_high_variance(folder, nominal) -> None:
    cfg = _cfg("high_variance")
    times = sample_folders(problem_from_cfg(cfg), 200, seed=23)
    static = run_scheduler(problem_from_cfg(cfg), sch.static_scheduler(folder, schedule=nominal), times)
    dispatch = run_scheduler(problem_from_cfg(cfg), sch.DispatchScheduler(), times)
    assert dispatch.total_time.mean() < static.total_time.mean() - 0.05


def test_dispatch_rule_is_validated() -> None:
    with pytest.raises(ValueError, match="dispatch rule"):
        sch.DispatchScheduler(rule="fifo")


@pytest.mark.parametrize("obs_mode, dim", [("paper", 70), ("extended", 75)])
def test_policy_scheduler_wraps_a_torchrl_module(obs_mode, dim) -> None:
    cfg = _cfg("high_variance")
    times = sample_folders(problem_from_cfg(cfg), 40, seed=29)
    policy = tiny_policy(dim)
    a = run_scheduler(problem_from_cfg(cfg), sch.PolicyScheduler(policy, obs_mode=obs_mode), times,
                      check_actions=True)
    b = run_scheduler(problem_from_cfg(cfg), sch.PolicyScheduler(policy, obs_mode=obs_mode), times)
    np.testing.assert_array_equal(a.total_time, b.total_time)  # deterministic (greedy) actions

    class OneHot(torch.nn.Module):  # any callable writing a one-hot "action" works too
        def forward(self, td):
            mask = td["action_mask"]
            td["action"] = torch.nn.functional.one_hot(mask.long().argmax(-1), mask.shape[-1])
            return td

    c = run_scheduler(problem_from_cfg(cfg), sch.PolicyScheduler(OneHot(), obs_mode=obs_mode), times,
                      check_actions=True)
    assert (c.num_steps == 20).all()


# ---- the registry: the one list of schedulers -------------------------------------------------
def _inputs(scenario: str, policy=None, obs_mode: str = "paper"):
    from hrc_torchrl.schedulers import registry

    cfg = compose_config([f"scenario={scenario}", "scheduler.static_saa.samples=100",
                          "scheduler.dispatch.samples=500", "scheduler.rollout.samples=4",
                          "scheduler.rollout.max_envs=64"], config_name="evaluate")
    problem = problem_from_cfg(cfg, obs_mode="paper")
    settings = registry.check_settings(OmegaConf.to_container(cfg.scheduler), registry.SCHEDULER_NAMES)
    return registry.BuildInputs(problem, nominal_schedule(problem.assembly), settings,
                                policy=policy, policy_obs_mode=obs_mode)


def test_registry_is_the_one_list() -> None:
    from hrc_torchrl import compare
    from hrc_torchrl.schedulers import registry

    assert sch.SCHEDULER_NAMES == tuple(registry.REGISTRY) == registry.SCHEDULER_NAMES
    assert registry.SCHEDULER_NAMES[-1] == "clairvoyant"  # tables list the bound last
    assert [n for n, s in registry.REGISTRY.items() if s.kind == "bound"] == ["clairvoyant"]
    assert {s.kind for s in registry.REGISTRY.values()} == {"policy", "bound"}
    # compare orders its rows by the registry
    key = [compare._sort_key("high_variance", "folder", n, "evaluate") for n in registry.SCHEDULER_NAMES]
    assert key == sorted(key)
    # every default of conf/evaluate.yaml is registered
    cfg = compose_config([], config_name="evaluate")
    assert set(cfg.schedulers) <= set(registry.REGISTRY) and "rollout" not in cfg.schedulers
    with pytest.raises(ConfigError, match=r"unknown scheduler 'fifo'; expected one of"):
        registry.get("fifo")


@pytest.mark.parametrize("scenario", ["high_variance", "stress"])
def test_registry_builds_what_it_declares(scenario) -> None:
    """Each applicable spec builds an object with the spec's name, idling need and kind."""
    from hrc_torchrl.schedulers import registry

    inputs = _inputs(scenario, policy=tiny_policy(70))
    for name, spec in registry.REGISTRY.items():
        if spec.not_applicable(inputs.problem, True) is not None:
            continue
        obj, info = registry.build(name, inputs)
        assert obj.name == name, name
        assert getattr(obj, "waiting", None) is (True if name.startswith("static") else None), name
        assert (spec.kind == "bound") == hasattr(obj, "solve") == (not obj.is_policy), name
        assert isinstance(info, dict)
    obj, info = registry.build("dispatch_greedy", inputs)
    assert obj.rule == "greedy" and info == {"rule": "greedy", "expected_times": "model"}
    # both dispatching rules rank by the model's Monte Carlo mean (scheduler.dispatch.samples)
    np.testing.assert_array_equal(obj.operator_means, expected_durations(
        inputs.problem.operator_model, samples=500, seed=25000))  # NaN where the operator can't


def test_registry_applicability_reasons() -> None:
    from hrc_torchrl.schedulers import registry

    setup1, stress = _inputs("high_variance").problem, _inputs("stress").problem
    why = {n: registry.not_applicable(n, stress, False) for n in registry.SCHEDULER_NAMES}
    assert why["clairvoyant"] == "clairvoyant is defined for setup 1 (one folder per episode) only"
    assert why["rollout"] == "rollout simulates one folder per episode (setup 1) only"
    assert why["rl"] == "no checkpoint given" and why["static_rest"] is None
    assert registry.not_applicable("rl", stress, True) is None
    assert registry.not_applicable("static_rest", setup1, False) == \
        "static_rest needs the stress setup (rest enabled)"
    assert registry.not_applicable("clairvoyant", setup1, False) is None


def test_registry_settings_errors_name_the_key() -> None:
    from hrc_torchrl.schedulers import registry

    base = OmegaConf.to_container(compose_config([], config_name="evaluate").scheduler)
    bad = {**base, "rollout": {**base["rollout"], "samples": 1}}
    with pytest.raises(ConfigError, match=r"scheduler\.rollout\.samples"):
        registry.check_settings(bad, ["rollout"])
    registry.check_settings(bad, ["static"])  # rollout not requested: its settings are not read
    with pytest.raises(ConfigError, match=r"scheduler\.random: expected a mapping"):
        registry.check_settings({k: v for k, v in base.items() if k != "random"})
