"""The online pace estimate and the adaptive dispatching rules (docs/populations.md §4)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from hrc_torchrl.config import compose_config, problem_from_cfg
from hrc_torchrl.evaluation.runner import make_eval_env, run_bound, run_scheduler, sample_folders
from hrc_torchrl.problem.pace import PaceEstimate, PacePrior
from hrc_torchrl.schedulers import registry
from hrc_torchrl.schedulers.adaptive import (
    AdaptiveDispatchScheduler,
    ExploringDispatchScheduler,
    FolderClairvoyant,
    PaceOracleDispatchScheduler,
)
from hrc_torchrl.schedulers.bounds import Clairvoyant
from hrc_torchrl.schedulers.dispatch import DispatchScheduler
from hrc_torchrl.schedulers.solver import nominal_schedule


def _problem(scenario: str, *extra: str):
    cfg = compose_config([f"scenario={scenario}", *extra], config_name="evaluate")
    settings = registry.check_settings(OmegaConf.to_container(cfg.scheduler))
    problem = problem_from_cfg(cfg)
    return problem, registry.BuildInputs(problem, nominal_schedule(problem.assembly), settings)


def test_conjugate_update_matches_the_closed_form(folder_assembly) -> None:
    """Without the operator x task term the filter is the two-level conjugate update."""
    problem, _ = _problem("shift", "scenario.operator_model.sd_operator_task=0")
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
    assert float(est.mean[0, 0]) == pytest.approx(gain * (y - m0), rel=1e-12)
    assert float(est.cov[0, 0, 0]) == pytest.approx((1 - gain) * prior.sd_operator ** 2,
                                                    rel=1e-12)
    assert float(est.mean[1, 0]) == 0.0  # nothing seen: unchanged
    assert est.folder.tolist() == [1, 1]
    mean, var = est.theta()
    assert float(mean[1]) == pytest.approx(float(prior.offsets[1]))


def _dense_posterior(prior: PacePrior, obs: list[tuple[int, int, float]], folders: int):
    """Reference for the Kalman filter: the Gaussian posterior of ``z = [u, w_0..w_{T-1},
    v_0..v_{I-1}]`` given every observation ``(folder, task, duration)`` at once, by dense
    conditioning."""
    T = prior.base.numel()
    D = 1 + T + folders
    var0 = torch.zeros(D, dtype=torch.float64)
    var0[0] = prior.sd_operator ** 2
    var0[1:1 + T] = prior.base.isfinite().double() * prior.sd_task ** 2
    var0[1 + T:] = prior.sd_folder ** 2
    H = torch.zeros(len(obs), D, dtype=torch.float64)
    y = torch.zeros(len(obs), dtype=torch.float64)
    R = torch.zeros(len(obs), dtype=torch.float64)
    for j, (i, k, d) in enumerate(obs):
        H[j, 0] = H[j, 1 + k] = H[j, 1 + T + i] = 1.0
        y[j] = math.log(d) - float(prior.base[k]) - float(prior.offsets[i])
        R[j] = float(prior.log_var[k])
    P0 = torch.diag(var0)
    S = H @ P0 @ H.T + torch.diag(R)
    G = P0 @ H.T @ torch.linalg.inv(S)
    return G @ y, P0 - G @ H @ P0


def test_kalman_filter_matches_dense_conditioning(folder_assembly) -> None:
    """With an operator x task term, the sequential filter (observations one at a time, ``v``
    replaced at each folder's end) gives the exact joint posterior: the folder's level and each
    task's level equal those of conditioning on everything at once."""
    problem, _ = _problem("shift", "scenario.operator_model.sd_operator_task=0.09")
    prior = PacePrior.from_model(problem.operator_model, 10)
    assert prior.sd_task == pytest.approx(0.09)
    op = list(folder_assembly.operator_tasks)
    rng = np.random.default_rng(3)
    obs = [(i, int(k), float(rng.uniform(0.3, 2.0))) for i in range(3)
           for k in rng.choice(op, size=6, replace=False)]
    est = PaceEstimate(prior, num_envs=2)
    for i, k, d in obs:
        while int(est.folder[0]) < i:
            est.end_folder(torch.tensor([True, True]))
        est.observe(torch.tensor([True, False]), torch.tensor([k, 0]),
                    torch.tensor([d, 1.0], dtype=torch.float64))
    T = folder_assembly.num_tasks
    mean, cov = _dense_posterior(prior, obs, 3)
    h = torch.zeros(1 + T + 3, dtype=torch.float64)
    h[0], h[1 + T + 2] = 1.0, 1.0  # u + v_2: the level of the folder in progress
    m_est, v_est = est.theta()
    assert float(m_est[0]) == pytest.approx(float(h @ mean) + float(prior.offsets[2]), abs=1e-10)
    assert float(v_est[0]) == pytest.approx(float(h @ cov @ h), abs=1e-10)
    mk, vk = est.task_theta()
    for k in op:
        hk = h.clone()
        hk[1 + k] = 1.0
        assert float(mk[0, k]) == pytest.approx(float(hk @ mean) + float(prior.offsets[2]),
                                                abs=1e-10)
        assert float(vk[0, k]) == pytest.approx(float(hk @ cov @ hk), abs=1e-10)
    # the untouched row is the prior; a repeated task is learned beyond the pace
    assert float(vk[1, op[0]]) == pytest.approx(prior.sd_operator ** 2 + prior.sd_task ** 2
                                                + prior.sd_folder ** 2)
    assert float((vk[0, op] - v_est[0]).min()) > 0.0


def test_kalman_covariance_stays_a_covariance_over_long_episodes(folder_assembly) -> None:
    """300 folders of every operator task (3900 updates) in float64: the covariance stays
    symmetric with a positive diagonal and no negative eigenvalue beyond rounding, and the
    per-task posterior variances only shrink."""
    problem, _ = _problem("shift", "scenario.operator_model.sd_operator_task=0.1")
    prior = PacePrior.from_model(problem.operator_model, 10)
    est = PaceEstimate(prior, num_envs=4)
    op = list(folder_assembly.operator_tasks)
    gen = torch.Generator().manual_seed(4)
    _, first = est.task_theta()
    for _ in range(300):
        for k in op:
            d = torch.exp(torch.randn(4, generator=gen, dtype=torch.float64) * 0.2)
            est.observe(torch.ones(4, dtype=torch.bool), torch.full((4,), k), d)
        est.end_folder(torch.ones(4, dtype=torch.bool))
    c = est.cov
    assert float((c - c.transpose(1, 2)).abs().max()) < 1e-12
    assert float(torch.linalg.eigvalsh(c).min()) > -1e-12
    _, last = est.task_theta()
    assert bool((last[:, op] > 0).all()) and bool((last[:, op] < first[:, op]).all())
    assert bool(torch.isfinite(est.expected()).all())


def test_operator_task_profile_is_learned_over_a_shift(folder_assembly) -> None:
    """An operator 30 % slower than its pace at one task only: after a few folders the
    estimate expects that task to be slow and the others not, where the estimate without the
    operator x task term spreads the slowness over every task."""
    problem, _ = _problem("shift", "scenario.operator_model.sd_operator_task=0.1")
    prior = PacePrior.from_model(problem.operator_model, 10)
    flat = PacePrior.from_model(problem.operator_model, 10, sd_task=0.0)
    nominal = torch.exp(prior.base + 0.5 * prior.log_var).nan_to_num(0.0)
    op = list(folder_assembly.operator_tasks)
    slow = op[2]
    out = {}
    for name, p in (("profile", prior), ("flat", flat)):
        est = PaceEstimate(p, num_envs=1)
        for _ in range(5):
            for k in op:
                d = nominal[k] * (1.3 if k == slow else 1.0) * math.exp(float(p.offsets[0]))
                est.observe(torch.tensor([True]), torch.tensor([k]), d.view(1).double())
            est.end_folder(torch.tensor([True]))
        est.folder.zero_()  # compare on the first folder's learning offset
        out[name] = est.expected()[0] / nominal / math.exp(float(p.offsets[0]))
    others = [k for k in op if k != slow]
    assert float(out["profile"][slow]) > 1.2 and float(out["flat"][slow]) < 1.1
    assert float((out["profile"][others] - 1.0).abs().max()) < 0.05


@pytest.mark.parametrize("sd_task", [0.0, 0.12])
def test_prior_expectation_is_the_population_models(folder_assembly, sd_task) -> None:
    problem, _ = _problem("shift", f"scenario.operator_model.sd_operator_task={sd_task}")
    model = problem.operator_model
    est = PaceEstimate(PacePrior.from_model(model, 10), num_envs=1)
    for i in range(10):
        want = model.expected_times(iteration=i).double().nan_to_num(0.0)
        assert torch.allclose(est.expected()[0], want, rtol=1e-6)
        est.end_folder(torch.tensor([True]))  # no observation: the prior of the next folder


def test_prior_expectation_includes_interruptions(folder_assembly) -> None:
    """With interruptions the prior's expected durations are the model's (their mean delay
    included) and its task variances add theirs (exponential: rate 2 m^2 - (rate m)^2)."""
    problem, _ = _problem("shift", "scenario.operator_model.interruption_rate=0.04",
                          "scenario.operator_model.interruption_minutes=1.5")
    model = problem.operator_model
    prior = PacePrior.from_model(model, 10)
    assert prior.outlier_rate == 0.04 and prior.delay == pytest.approx(0.06)
    est = PaceEstimate(prior, num_envs=1)
    want = model.expected_times(iteration=0).double().nan_to_num(0.0)
    assert torch.allclose(est.expected()[0], want, rtol=1e-6)
    mu, var, _ = est.predictive()
    works = torch.isfinite(prior.base)
    lognormal = (mu - 0.06)[0, works]
    s2 = prior.log_var[works] + (est.task_theta()[1][0, works] - est.theta()[1][0])
    want_var = lognormal ** 2 * torch.expm1(s2) + (0.04 * 2 * 1.5 ** 2 - 0.06 ** 2)
    assert torch.allclose(var[0, works], want_var, rtol=1e-9)
    assert bool((var[0, ~works] == 0).all())


def test_outlier_update_is_the_exact_mixture_posterior(folder_assembly) -> None:
    """With ``outlier_rate`` p, a completion is believed with its posterior probability: the
    level of the observed task has, after the update, the mean and variance of the exact
    posterior under the likelihood ``(1 - p) N(y; theta, s^2) + p N(y; pred, S + o^2)``
    (an outlier says nothing about theta), computed here by quadrature over theta."""
    problem, _ = _problem("population")
    prior = PacePrior.from_model(problem.operator_model, 1, outlier_rate=0.05)
    k = folder_assembly.operator_tasks[3]
    nominal = float(torch.exp(prior.base[k] + 0.5 * prior.log_var[k]))
    for factor in (1.0, 1.5, 4.0):
        est = PaceEstimate(prior, num_envs=1)
        m0, v0 = (float(x[0, k]) for x in est.task_theta())
        est.observe(torch.tensor([True]), torch.tensor([k]),
                    torch.tensor([factor * nominal], dtype=torch.float64))
        m1, v1 = (float(x[0, k]) for x in est.task_theta())
        y = math.log(factor * nominal) - float(prior.base[k])  # theta includes the offset
        s2, p = float(prior.log_var[k]), prior.outlier_rate
        theta = torch.linspace(m0 - 12 * v0 ** 0.5, m0 + 12 * v0 ** 0.5, 400_001,
                               dtype=torch.float64)
        dens = lambda x, var: torch.exp(-0.5 * x ** 2 / var) / math.sqrt(2 * math.pi * var)  # noqa: E731
        like = (1 - p) * dens(y - theta, s2) + p * dens(torch.tensor(y - m0), v0 + s2
                                                        + prior.outlier_log_sd ** 2)
        post = dens(theta - m0, v0) * like
        post = post / post.sum()
        mean = float((post * theta).sum())
        assert m1 == pytest.approx(mean, abs=1e-7)  # the grid's error
        assert v1 == pytest.approx(float((post * (theta - mean) ** 2).sum()), rel=1e-6)


def test_outlier_rate_guards_the_estimate_against_an_interruption(folder_assembly) -> None:
    """One task that took four times its expected duration (an interruption) moves the plain
    filter's pace by about half its log; with an outlier rate it moves it by a tenth of that at
    most, while an ordinary completion moves both alike."""
    problem, _ = _problem("population")
    plain = PacePrior.from_model(problem.operator_model, 1)
    robust = PacePrior.from_model(problem.operator_model, 1, outlier_rate=0.02)
    assert plain.outlier_rate == 0.0
    k = folder_assembly.operator_tasks[0]
    nominal = float(torch.exp(plain.base[k] + 0.5 * plain.log_var[k]))
    moved = {}
    for factor in (4.0, 1.1):
        for name, prior in (("plain", plain), ("robust", robust)):
            est = PaceEstimate(prior, num_envs=1)
            before = float(est.theta()[0][0])
            est.observe(torch.tensor([True]), torch.tensor([k]),
                        torch.tensor([factor * nominal], dtype=torch.float64))
            moved[name, factor] = float(est.theta()[0][0]) - before
    assert moved["plain", 4.0] > 0.4
    assert 0 <= moved["robust", 4.0] < 0.1 * moved["plain", 4.0]
    assert moved["robust", 1.1] == pytest.approx(moved["plain", 1.1], rel=0.02)
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="outlier_rate"):
            PacePrior.from_model(problem.operator_model, 1, outlier_rate=bad)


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


def test_sample_with_levels_is_sample_plus_the_true_levels(folder_assembly) -> None:
    problem, _ = _problem("shift", "scenario.operator_model.sd_operator_task=0")
    model = problem.operator_model
    gen = torch.Generator().manual_seed(5)
    times, level = model.sample_with_levels((400, 10), gen)
    same = sample_folders(problem, 400, 5)
    T = folder_assembly.num_tasks
    assert torch.equal(times.nan_to_num(-1), same.nan_to_num(-1))
    assert level.shape == (400, 10, T)
    op = torch.as_tensor(folder_assembly.operator_tasks)
    assert bool(level[..., op].isfinite().all()) and int(level.isfinite().sum()) == 4000 * len(op)
    z = (times[..., op].double().log() - model._mu - level[..., op]) / model.task_log_sd
    assert abs(float(z.mean())) < 0.01 and float(z.std()) == pytest.approx(1.0, abs=0.01)
    # the level is the operator's (shared by its folders) plus the day's plus learning
    u = level[..., op[0]] - level[..., op[0]].mean(0)
    assert float(u.std()) == pytest.approx(math.hypot(model.sd_operator, model.sd_folder), rel=0.1)
    assert torch.equal(level[..., op[0]], level[..., op[-1]])  # no operator x task term here


def test_sample_with_levels_carries_the_operator_task_profile(folder_assembly) -> None:
    """With ``sd_operator_task > 0`` each operator has its own profile over the tasks: the
    levels of two tasks differ by ``w_k - w_l``, the same in every folder of the operator."""
    problem, _ = _problem("shift", "scenario.operator_model.sd_operator_task=0.1")
    times, level = problem.operator_model.sample_with_levels((2000, 10),
                                                             torch.Generator().manual_seed(6))
    op = torch.as_tensor(folder_assembly.operator_tasks)
    diff = level[..., op[0]] - level[..., op[1]]  # [E, I] = w_0 - w_1
    assert float((diff - diff[:, :1]).abs().max()) < 1e-12
    assert float(diff[:, 0].std()) == pytest.approx(0.1 * math.sqrt(2), rel=0.06)
    z = (times[..., op].double().log() - problem.operator_model._mu - level[..., op])
    assert float((z / problem.operator_model.task_log_sd).std()) == pytest.approx(1.0, abs=0.01)


def test_pace_oracle_is_dispatch_on_the_true_level(folder_assembly) -> None:
    problem, inputs = _problem("population")
    times = sample_folders(problem, 64, 4)
    prior = registry.pace_prior(inputs)
    means = registry.dispatch_means(inputs)
    T = folder_assembly.num_tasks
    level = torch.full((64, 1, T), 0.15, dtype=torch.float64)  # every operator 16 % slow
    oracle = PaceOracleDispatchScheduler(prior, level, operator_means=means)
    slow = prior.expected(level[:, 0], torch.zeros(64, T, dtype=torch.float64))[0]
    told = DispatchScheduler(operator_means=slow.tolist(), name="told")
    a = run_scheduler(problem, oracle, times, check_actions=True).total_time
    b = run_scheduler(problem, told, times, check_actions=True).total_time
    assert np.allclose(a, b, atol=1e-6)
    untold = run_scheduler(problem, registry.build("dispatch", inputs)[0], times).total_time
    assert not np.allclose(a, untold)  # the level changes decisions
    with pytest.raises(ValueError, match=r"level is \(3, 1, 20\), the env runs 64 episodes"):
        run_scheduler(problem, PaceOracleDispatchScheduler(prior, level[:3]), times)


def test_hedged_beats_adaptive_on_a_shift(folder_assembly) -> None:
    """Ranking splits by the expected makespan under the pace estimate's uncertainty, rather
    than by the makespan of the expected times, shortens shifts (docs/populations.md §7)."""
    problem, inputs = _problem("shift")
    times = sample_folders(problem, 300, 12)
    res = {n: run_scheduler(problem, registry.build(n, inputs)[0], times, check_actions=True)
           for n in ("dispatch_adaptive", "dispatch_hedged")}
    diff = res["dispatch_hedged"].total_time - res["dispatch_adaptive"].total_time
    assert diff.mean() < -3 * diff.std() / math.sqrt(len(diff))


def test_learning_the_task_profile_shortens_shifts(folder_assembly) -> None:
    """Where operators have their own task profiles (``sd_operator_task`` 0.1), the rule whose
    estimate learns them beats the same rule whose prior says there are none (the estimate of
    a pace only), on the same shifts (docs/populations.md §7)."""
    problem, inputs = _problem("shift", "scenario.operator_model.sd_operator_task=0.1",
                               "scenario.operator_model.task_log_sd=0.08")
    times = sample_folders(problem, 200, 13)
    means = registry.dispatch_means(inputs)
    profile = registry.build("dispatch_hedged", inputs)[0]
    flat = AdaptiveDispatchScheduler(PacePrior.from_model(problem.operator_model, 10, sd_task=0.0),
                                     hedge=True, operator_means=means, name="flat")
    diff = (run_scheduler(problem, profile, times, check_actions=True).total_time
            - run_scheduler(problem, flat, times, check_actions=True).total_time)
    assert diff.mean() < -4 * diff.std() / math.sqrt(len(diff))


def test_exploring_rules_reduce_to_dispatch_hedged_and_draw_one_profile_per_folder(
        folder_assembly) -> None:
    """``ExploringDispatchScheduler`` (benchmarks/pace_headroom.py ``--explore-*``): no optimism
    is ``dispatch_hedged`` exactly, and so is posterior sampling where the prior has no
    profile to sample; with one, each env plans every folder on one draw of the profile, a new
    one at every folder, the same for the same seed, and takes valid actions only."""
    problem, inputs = _problem("shift", "scenario.operator_model.sd_operator_task=0.1",
                               "scenario.operator_model.task_log_sd=0.08")
    times = sample_folders(problem, 8, 5)
    prior, means = registry.pace_prior(inputs), registry.dispatch_means(inputs)
    hedged = run_scheduler(problem, registry.build("dispatch_hedged", inputs)[0], times)
    none = ExploringDispatchScheduler(prior, explore="optimism", kappa=0.0, operator_means=means)
    assert np.array_equal(run_scheduler(problem, none, times).total_time, hedged.total_time)
    flat = dataclasses.replace(prior, sd_task=0.0)
    plain = AdaptiveDispatchScheduler(flat, hedge=True, operator_means=means, name="flat")
    sampled = ExploringDispatchScheduler(flat, explore="sample", operator_means=means)
    assert np.array_equal(run_scheduler(problem, sampled, times).total_time,
                          run_scheduler(problem, plain, times).total_time)

    class Recording(ExploringDispatchScheduler):
        def _follow(self):
            super()._follow()
            self.seen.append((self.env.state["iter_index"].clone(), self.profile.clone()))

    def run(seed):
        rule = Recording(prior, explore="sample", seed=seed, operator_means=means)
        rule.seen = []
        return run_scheduler(problem, rule, times, check_actions=True).total_time, rule.seen

    total, seen = run(0)
    assert np.array_equal(run(0)[0], total) and not np.array_equal(run(1)[0], total)
    folders = torch.stack([f for f, _ in seen])  # [decisions, N]
    profiles = torch.stack([p for _, p in seen])  # [decisions, N, T]
    ops = torch.tensor(problem.assembly.operator_tasks)
    for e in range(times.shape[0]):
        drawn = {}
        for f, p in zip(folders[:, e].tolist(), profiles[:, e], strict=True):
            drawn.setdefault(f, p)
            assert torch.equal(p, drawn[f])  # one draw for the whole folder
        assert len(drawn) == problem.iterations
        draws = torch.stack(list(drawn.values()))[:, ops]
        assert bool((draws[1:] != draws[:-1]).all())  # a new draw at every folder
    with pytest.raises(ValueError, match="explore must be one of"):
        ExploringDispatchScheduler(prior, explore="greedy")
    with pytest.raises(ValueError, match="kappa must be >= 0"):
        ExploringDispatchScheduler(prior, explore="optimism", kappa=-1.0)


@pytest.mark.parametrize("scenario", ["population", "shift", "stress_fatigue"])
def test_existing_rules_and_bounds_run_on_the_new_scenarios(scenario, folder_assembly) -> None:
    problem, inputs = _problem(scenario)
    times = sample_folders(problem, 6, 3)
    ran = []
    for name in registry.SCHEDULER_NAMES:
        # the look-aheads are tested in test_rollout.py (they simulate thousands of futures)
        if name in ("rl", "rollout", "rollout_hedged") or registry.not_applicable(name, problem,
                                                                                  False):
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


# ---- the adaptive observation and fatigue in the simulators ----------------------------------
def _adaptive_env(scenario: str, num_envs: int, *extra: str, log: bool = False):
    from hrc_torchrl.sim import HRCSchedulingEnv

    cfg = compose_config([f"scenario={scenario}", *extra])
    problem = problem_from_cfg(cfg, obs_mode="adaptive")
    return HRCSchedulingEnv(problem, num_envs=num_envs, seed=1, log_schedule=log)


def test_adaptive_observation_starts_at_the_prior_and_learns_from_completions(
        folder_assembly) -> None:
    from hrc_torchrl.sim.episodes import run_to_termination

    env = _adaptive_env("shift", 3, log=True)
    td = env.reset()
    prior = env.problem.pace_prior
    lay = env.obs_layout
    obs = td["observation"]
    assert obs.shape[-1] == lay["pace_count"].stop == env.obs_dim
    assert torch.allclose(obs[:, lay["pace"]][:, 0], prior.offsets[0].float())
    sd0 = math.sqrt(prior.sd_operator ** 2 + prior.sd_folder ** 2)
    assert torch.allclose(obs[:, lay["pace"]][:, 1], torch.tensor(sd0))
    assert (obs[:, lay["pace_count"]] == 0).all()
    run_to_termination(env, lambda td: env.rand_action(td))
    # the same estimate rebuilt from the logged schedule (operator rows: end - start, per folder)
    for e in range(3):
        ref = PaceEstimate(prior, 1)
        folder = 0
        rows = sorted((r for r in env.schedule(e) if r["agent"] == "operator"),
                      key=lambda r: (r["iteration"], r["end"]))
        for r in rows:
            while r["iteration"] > folder:
                ref.end_folder(torch.tensor([True]))
                folder += 1
            k = folder_assembly.index_of(r["task"])
            ref.observe(torch.tensor([True]), torch.tensor([k]),
                        torch.tensor([r["end"] - r["start"]], dtype=torch.float64))
        ref.end_folder(torch.tensor([True]))
        assert int(env.state["pace", "count"][e]) == len(rows)
        assert float(env.state["pace", "mean"][e, 0]) == pytest.approx(float(ref.mean[0, 0]),
                                                                       abs=1e-5)
        assert float(env.state["pace", "cov"][e, 0, 0]) == pytest.approx(
            float(ref.cov[0, 0, 0]), rel=1e-6)


def test_adaptive_planning_fields_use_this_operators_pace(folder_assembly) -> None:
    """The minutes left of a fresh folder scale with the estimated pace: after a slow folder the
    estimate of the next one is larger than the population's."""
    env = _adaptive_env("shift", 1)
    env.reset()
    before = float(env._left[0])
    env.pace.observe(torch.tensor([True]), torch.tensor([folder_assembly.operator_tasks[0]]),
                     torch.tensor([5.0], dtype=torch.float64))  # a very slow completion
    env.estimate.set_means(env.pace.expected())
    assert float(env.estimate()[0]) > before + 0.5


def test_checkpointless_export_layout_describes_the_adaptive_fields(folder_assembly) -> None:
    from hrc_torchrl.live.export import observation_layout

    layout = observation_layout(_adaptive_env("population", 1))
    assert layout["pace"]["columns"] == ["mean", "sd"] and "pace_count" in layout


def test_fatigue_lengthens_operator_tasks_with_stress(folder_assembly) -> None:
    env = _adaptive_env("stress_fatigue", 1, "scenario.operator_model.fatigue=2.0")
    td = env.reset()
    checked = 0
    while not bool(td["done"].all()) and checked < 5:
        action = env.rand_action(td)["action"]
        level = float(env.stress[0])
        is_op = int(env.agent[0]) == 1 and int(action[0]) > 0
        k, it = int(action[0]) - 1, int(env.iter_index[0])
        td = env.step(td.set("action", action))["next"]
        if is_op and level > 0:
            sampled = float(env.state["hidden", "op_times"][0, it, k])
            start = float(env.state["busy_start"][0, 1])
            end = float(env.state["hidden", "busy_end"][0, 1])
            if int(env.state["busy"][0, 1]) == k:
                assert end - start == pytest.approx(sampled * math.exp(2.0 * level), rel=1e-5)
                checked += 1
    assert checked > 0


def test_fatigue_same_trajectory_in_both_envs(folder_assembly) -> None:
    import sys

    from hrc_torchrl.config import make_env
    from hrc_torchrl.sim.gym_env import FolderAssemblyEnv

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from test_gym_env import POLICIES, lockstep

    ov = ["scenario.operator_model.fatigue=1.0"]
    problem = problem_from_cfg(compose_config(["scenario=stress_fatigue", *ov]), device="cpu")
    assert problem.fatigue == 1.0
    for name in ("random", "lowest"):
        batched = make_env("stress_fatigue", num_envs=1, seed=0, overrides=ov)
        batched.set_seed(3)
        finals = lockstep(batched, FolderAssemblyEnv(problem), 3, POLICIES[name], episodes=1)
        assert finals[0]["total_time"] > 0


def test_population_recipe_builds_an_adaptive_env(folder_assembly) -> None:
    from hrc_torchrl.config import make_env_from_cfg

    for scenario in ("population", "shift"):
        cfg = compose_config(["+experiment=population", f"scenario={scenario}"])
        env = make_env_from_cfg(cfg, num_envs=2, seed=0)
        assert env.obs_mode == "hedged" and env.shaping and env.pace is not None
        assert env.reset()["observation"].shape == (2, env.obs_dim)
        assert cfg.network.prior == "makespan"  # the residual on dispatch_hedged


def test_pace_headroom_benchmark_rows(folder_assembly, tmp_path) -> None:
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "pace_headroom.py"
    spec = importlib.util.spec_from_file_location("pace_headroom", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = {r["name"]: r for r in bench.headroom("population", 40, 7, resamples=100)}
    assert list(rows) == ["dispatch", "dispatch_adaptive", "dispatch_hedged",
                          "dispatch_pace_oracle", "dispatch_pace_oracle_hedged", "bound"]
    assert "vs_dispatch" not in rows["dispatch"] and "closes" in rows["dispatch_pace_oracle"]
    assert all(rows["bound"]["mean"] <= r["mean"] + 1e-6 for r in rows.values())
    gap = rows["dispatch"]["mean"] - rows["bound"]["mean"]
    oracle = rows["dispatch_pace_oracle"]
    assert oracle["closes"] == pytest.approx(-oracle["vs_dispatch"]["mean"] / gap)
    with pytest.raises(SystemExit, match="population operator model"):
        bench.headroom("high_variance", 5, 7, resamples=10)
    # other priors on the operator x task spread: the model's own is dispatch_hedged exactly
    rows = {r["name"]: r for r in bench.headroom(
        "shift", 8, 7, resamples=50, overrides=("scenario.operator_model.sd_operator_task=0.1",
                                                "scenario.operator_model.interruption_rate=0.05"),
        prior_sd_task=(0.1, 0.0), prior_outlier_rate=(0.05, 0.0), explore_sample=True,
        explore_optimism=(0.0, 1.0))}
    hedged = rows["dispatch_hedged"]["mean"]
    # the exploring variants, paired with dispatch_hedged: no optimism is it exactly
    assert rows["dispatch_hedged (explore: optimism 0)"]["mean"] == hedged
    for name in ("dispatch_hedged (explore: posterior sample)",
                 "dispatch_hedged (explore: optimism 1)"):
        assert rows[name]["mean"] != hedged and "vs_hedged" in rows[name]
    assert rows["dispatch_hedged (prior sd_task=0.1)"]["mean"] == hedged
    assert rows["dispatch_hedged (prior sd_task=0)"]["mean"] != hedged
    # and on the outlier rate: the model's interruption rate is the default
    assert rows["dispatch_hedged (prior outlier_rate=0.05)"]["mean"] == hedged
    assert rows["dispatch_hedged (prior outlier_rate=0)"]["mean"] != hedged
    # and on another population block: the scenario's own block is dispatch_hedged exactly
    import yaml

    from hrc_torchrl.config import compose_config, problem_from_cfg

    own = problem_from_cfg(compose_config(["scenario=shift"], config_name="evaluate")
                           ).operator_model.to_cfg()
    (tmp_path / "own.yaml").write_text(yaml.safe_dump(own))
    (tmp_path / "flat.yaml").write_text(yaml.safe_dump({**own, "sd_operator_task": 0.0}))
    rows = {r["name"]: r for r in bench.headroom(
        "shift", 8, 7, resamples=50,
        prior_population=(str(tmp_path / "own.yaml"), str(tmp_path / "flat.yaml")))}
    hedged = rows["dispatch_hedged"]["mean"]
    assert rows["dispatch_hedged (prior own.yaml)"]["mean"] == hedged
    assert rows["dispatch_hedged (prior flat.yaml)"]["mean"] != hedged
    assert "vs_hedged" in rows["dispatch_hedged (prior flat.yaml)"]
    with pytest.raises(SystemExit, match="missing.yaml"):
        bench.headroom("shift", 2, 7, resamples=10, prior_population=(str(tmp_path / "missing.yaml"),))


def test_adaptive_rules_report_the_prior_they_assume(folder_assembly) -> None:
    """The evaluation's record of each adaptive rule names its prior's spreads, the operator x
    task one included, and only ``dispatch_hedged`` says it ranks by the expected makespan."""
    _, inputs = _problem("shift", "scenario.operator_model.sd_operator_task=0.07",
                         "scenario.operator_model.interruption_rate=0.02")
    for name in ("dispatch_adaptive", "dispatch_hedged"):
        sched, info = registry.build(name, inputs)
        assert sched.name == name and sched.hedge == (name == "dispatch_hedged")
        assert info["prior"] == {"sd_operator": pytest.approx(0.10), "sd_folder": pytest.approx(0.08),
                                 "sd_operator_task": pytest.approx(0.07),
                                 "outlier_rate": pytest.approx(0.02)}
        assert ("estimate" in info) == (name == "dispatch_hedged")
