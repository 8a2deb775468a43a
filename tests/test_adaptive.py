"""The online pace estimate and the adaptive dispatching rules (docs/populations.md §4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from hrc_torchrl.config import compose_config, problem_from_cfg
from hrc_torchrl.evaluation.runner import make_eval_env, run_bound, run_scheduler, sample_folders
from hrc_torchrl.problem.pace import PaceEstimate, PacePrior
from hrc_torchrl.schedulers import registry
from hrc_torchrl.schedulers.adaptive import AdaptiveDispatchScheduler, FolderClairvoyant
from hrc_torchrl.schedulers.bounds import Clairvoyant
from hrc_torchrl.schedulers.solver import nominal_schedule


def _problem(scenario: str, *extra: str):
    cfg = compose_config([f"scenario={scenario}", *extra], config_name="evaluate")
    settings = registry.check_settings(OmegaConf.to_container(cfg.scheduler))
    problem = problem_from_cfg(cfg)
    return problem, registry.BuildInputs(problem, nominal_schedule(problem.assembly), settings)


def test_conjugate_update_matches_the_closed_form(folder_assembly) -> None:
    problem, _ = _problem("shift")
    prior = PacePrior.from_model(problem.operator_model, 10)
    est = PaceEstimate(prior, num_envs=2)
    k = torch.tensor([0, 3])  # two operator tasks (indices 0 and 3 are operator tasks)
    d = torch.tensor([0.4, 1.3], dtype=torch.float64)
    rows = torch.tensor([True, False])
    est.observe(rows, k, d)
    mean, var = est.theta()
    s2 = float(prior.log_var[0])
    v0 = prior.sd_operator ** 2 + prior.sd_folder ** 2
    m0 = float(prior.offsets[0])
    y = math.log(0.4) - float(prior.base[0])
    post_var = 1.0 / (1.0 / v0 + 1.0 / s2)
    assert float(var[0]) == pytest.approx(post_var, rel=1e-12)
    assert float(mean[0]) == pytest.approx(post_var * (m0 / v0 + y / s2), rel=1e-12)
    assert float(mean[1]) == pytest.approx(m0) and float(var[1]) == pytest.approx(v0)
    assert est.count.tolist() == [1, 0]
    # closing the folder: a Kalman step on the operator effect, then the next folder's prior
    est.end_folder(torch.tensor([True, True]))
    obs_var = prior.sd_folder ** 2 + s2
    gain = prior.sd_operator ** 2 / (prior.sd_operator ** 2 + obs_var)
    assert float(est.u_mean[0]) == pytest.approx(gain * (y - m0), rel=1e-12)
    assert float(est.u_var[0]) == pytest.approx((1 - gain) * prior.sd_operator ** 2, rel=1e-12)
    assert float(est.u_mean[1]) == 0.0  # nothing seen: unchanged
    assert est.folder.tolist() == [1, 1]
    mean, var = est.theta()
    assert float(mean[1]) == pytest.approx(float(prior.offsets[1]))


def test_prior_expectation_is_the_population_models(folder_assembly) -> None:
    problem, _ = _problem("shift")
    model = problem.operator_model
    est = PaceEstimate(PacePrior.from_model(model, 10), num_envs=1)
    for i in range(10):
        want = model.expected_times(iteration=i).double().nan_to_num(0.0)
        assert torch.allclose(est.expected()[0], want, rtol=1e-6)
        est.end_folder(torch.tensor([True]))  # no observation: the prior of the next folder


def test_fast_operator_is_learned(folder_assembly) -> None:
    problem, _ = _problem("population")
    prior = PacePrior.from_model(problem.operator_model, 1)
    est = PaceEstimate(prior, num_envs=1)
    nominal = torch.exp(prior.base + 0.5 * prior.log_var)
    for k in folder_assembly.operator_tasks:
        est.observe(torch.tensor([True]), torch.tensor([k]), 0.7 * nominal[k:k + 1])
    pace, sd = est.pace()
    assert 0.70 < float(pace[0]) < 0.80  # shrunk a little towards 1
    assert float(sd[0]) < prior.sd_operator


def test_tracker_recovers_the_operators_completed_durations(folder_assembly) -> None:
    """Every operator completion is seen; where its time is exact it equals the sampled
    duration (which the tracker never reads)."""
    problem, inputs = _problem("shift")
    times = sample_folders(problem, 8, 5)
    sched, _ = registry.build("dispatch_adaptive", inputs)
    env = make_eval_env(problem, sched, times)
    td = env.reset()
    sched.reset(env)
    seen = exact = 0
    while not bool(td["done"].all()):
        c = sched.tracker.update()
        it = env.state["iter_index"] - c["new_folder"]
        truth = times[torch.arange(8), it.clamp(min=0), c["task"].clamp(min=0)].double()
        ok = c["exact"]
        assert torch.allclose(c["high"][ok], truth[ok], atol=1e-4)
        inside = c["done"] & ~ok
        assert bool((truth[inside] <= c["high"][inside] + 1e-4).all())
        assert bool((truth[inside] >= c["low"][inside] - 1e-4).all())
        seen += int(c["done"].sum())
        exact += int(ok.sum())
        td.set("action", torch.where(td["done"].squeeze(-1), 0, sched.act(td)))
        td = env.step(td)["next"]
    n_op = 8 * 10 * len(folder_assembly.operator_tasks)
    done_by_op = sched.pace.count.sum()  # the last completion of an episode is never decided on
    assert seen == int(done_by_op)
    assert n_op * 0.5 < seen <= n_op
    assert exact > 0.7 * seen


def test_adaptive_beats_dispatch_when_operators_differ(folder_assembly) -> None:
    problem, inputs = _problem("shift", "scenario.operator_model.sd_operator=0.3")
    times = sample_folders(problem, 100, 11)
    res = {n: run_scheduler(problem, registry.build(n, inputs)[0], times, check_actions=True)
           for n in ("dispatch", "dispatch_adaptive")}
    diff = res["dispatch_adaptive"].total_time - res["dispatch"].total_time
    assert diff.mean() < -4 * diff.std() / math.sqrt(len(diff))  # a clear paired improvement


@pytest.mark.parametrize("scenario", ["population", "shift", "stress_fatigue"])
def test_existing_rules_and_bounds_run_on_the_new_scenarios(scenario, folder_assembly) -> None:
    problem, inputs = _problem(scenario)
    times = sample_folders(problem, 6, 3)
    ran = []
    for name in registry.SCHEDULER_NAMES:
        if name in ("rl", "rollout") or registry.not_applicable(name, problem, False):
            continue
        obj, _ = registry.build(name, inputs)
        if registry.get(name).kind == "bound":
            r = run_bound(problem, obj, times)
        else:
            r = run_scheduler(problem, obj, times, check_actions=True)
        assert np.isfinite(r.total_time).all()
        ran.append(name)
    assert "dispatch_adaptive" in ran and "static" in ran and "dispatch" in ran
    assert ("clairvoyant" in ran) == (scenario == "population")
    assert ("dispatch_rest_ahead" in ran) == (scenario == "stress_fatigue")


def test_folder_bound_is_the_sum_of_per_folder_optima(folder_assembly) -> None:
    problem, inputs = _problem("shift")
    times = sample_folders(problem, 5, 2)
    total = run_bound(problem, FolderClairvoyant(), times).total_time
    per_folder, _ = Clairvoyant().solve(folder_assembly, times.reshape(50, 1, -1))
    assert np.allclose(total, per_folder.reshape(5, 10).sum(1))
    dispatch = run_scheduler(problem, registry.build("dispatch", inputs)[0], times).total_time
    assert (total <= dispatch + 1e-4).all()


def test_rest_ahead_keeps_stress_below_the_threshold(folder_assembly) -> None:
    problem, inputs = _problem("stress")
    times = sample_folders(problem, 20, 4)
    res = {n: run_scheduler(problem, registry.build(n, inputs)[0], times, check_actions=True)
           for n in ("dispatch", "dispatch_rest_ahead")}
    ahead, reactive = res["dispatch_rest_ahead"], res["dispatch"]
    assert ahead.steps_above_threshold.mean() < 0.2 * reactive.steps_above_threshold.mean()
    assert ahead.returns.mean() > reactive.returns.mean()
    assert ahead.num_rests.mean() > reactive.num_rests.mean()


def test_dispatch_rest_ahead_needs_the_stress_setup(folder_assembly) -> None:
    problem, _ = _problem("population")
    assert "stress" in registry.not_applicable("dispatch_rest_ahead", problem, False)


def test_adaptive_never_reads_the_hidden_durations(folder_assembly) -> None:
    """Same decisions when the hidden durations of the future are scrambled after the reset
    (the env's copy is what the env steps with; the scheduler must not look at it)."""
    problem, inputs = _problem("population")
    times = sample_folders(problem, 30, 8)
    a = run_scheduler(problem, registry.build("dispatch_adaptive", inputs)[0], times)

    class Peeking(AdaptiveDispatchScheduler):
        def act(self, td):
            hidden = self.env.state["hidden", "op_times"]
            saved = hidden.clone()
            hidden.uniform_(0.1, 5.0)  # what a peeking rule would see
            try:
                return super().act(td)
            finally:
                hidden.copy_(saved)

    b = run_scheduler(problem, Peeking(registry.pace_prior(inputs),
                                       operator_means=registry.dispatch_means(inputs)), times)
    assert np.array_equal(a.total_time, b.total_time)


def test_problem_keeps_fatigue_and_prior_when_the_model_is_replaced(folder_assembly) -> None:
    import dataclasses

    from hrc_torchrl.errors import ConfigError
    from hrc_torchrl.problem.operator_models import OperatorTimeBank
    from hrc_torchrl.problem.problem import Problem

    problem, _ = _problem("stress_fatigue")
    assert problem.fatigue == pytest.approx(0.2)
    assert _problem("stress")[0].fatigue == 0.0  # a model without fatigue
    bank = OperatorTimeBank(folder_assembly, sample_folders(problem, 2, 0))
    assert dataclasses.replace(problem, operator_model=bank).fatigue == pytest.approx(0.2)
    adaptive = dataclasses.replace(problem, obs_mode="planning")
    assert adaptive.pace_prior is None  # only the adaptive layout needs it
    with pytest.raises(ConfigError, match="obs_mode=adaptive: the pace estimate's prior"):
        Problem(folder_assembly, bank, iterations=15, obs_mode="adaptive")
