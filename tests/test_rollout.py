"""The ``rollout`` scheduler (one-step Monte Carlo look-ahead over ``dispatch``) and the env's
state (``env.state``) it copies to simulate from."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from hrc_torchrl.config import compose_config, make_env_from_cfg, problem_from_cfg
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation.runner import (
    make_eval_env,
    run_bound,
    run_scheduler,
    sample_folders,
)
from hrc_torchrl.problem.assembly import OPERATOR
from hrc_torchrl.problem.operator_models import expected_durations
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers import Clairvoyant, DispatchScheduler
from hrc_torchrl.schedulers.lookahead import RolloutScheduler
from hrc_torchrl.sim import HRCSchedulingEnv
from hrc_torchrl.sim.episodes import run_to_folder_end, run_to_termination


def _setup(scenario: str = "high_variance", episodes: int = 24):
    cfg = compose_config([f"scenario={scenario}", f"episodes={episodes}"],
                         config_name="evaluate")
    problem = problem_from_cfg(cfg)
    model = problem.operator_model
    means = expected_durations(model, samples=int(cfg.scheduler.dispatch.samples),
                               seed=int(cfg.scheduler.dispatch.seed))
    return problem, model, means, sample_folders(problem, episodes, int(cfg.eval_seed))


def _dispatch_to_end(env: HRCSchedulingEnv, means, td) -> torch.Tensor:
    rule = DispatchScheduler(operator_means=means)
    rule.reset(env)
    return run_to_termination(env, lambda t: t.set("action", rule.act(t)), td=td)["total_time"]


def _action_td(action: torch.Tensor, env: HRCSchedulingEnv) -> TensorDict:
    """``action [N]`` as a step input (terminated envs get the placeholder 0)."""
    action = torch.where(env.terminated, torch.zeros_like(action), action)
    return TensorDict({"action": action}, batch_size=[env.num_envs])


def test_state_holds_every_per_env_tensor_and_is_never_replaced() -> None:
    """Every per-env tensor of the env is an entry of ``env.state`` (a copy of the state is a copy
    of the simulation), its attributes are views of those entries, and stepping updates them in
    place: the locked state refuses a replacement."""
    env = make_env_from_cfg(compose_config(["scenario=stress"]), num_envs=7, log_schedule=True)
    leaves = dict(env.state.items(include_nested=True, leaves_only=True))
    ptrs = {k: v.data_ptr() for k, v in leaves.items()}
    td = env.reset()
    for _ in range(30):
        td = env.step(env.rand_action(td))["next"]
    per_env = {k for k, v in vars(env).items()
               if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == 7}
    views = {k for k in per_env if any(getattr(env, k) is v for v in leaves.values())}
    assert per_env - views == {"_arange"}  # (a static table)
    assert len(views) == len(leaves)  # each entry has its attribute, e.g. env.clock
    assert set(env.state["hidden"].keys()) == {"op_times", "busy_end"}
    assert {k: v.data_ptr() for k, v in env.state.items(True, True)} == ptrs
    with pytest.raises(RuntimeError, match="locked"):
        env.state["clock"] = torch.zeros(7)


def test_copy_with_hidden_state_replays_dispatch_exactly() -> None:
    """At every decision of a dispatch run, an exact copy (hidden state too) continued by the
    rule ends every folder at the same minute as the run itself."""
    cfg, model, means, times = _setup(episodes=16)
    rule = DispatchScheduler(operator_means=means)
    env = make_eval_env(cfg, rule, times)
    td = env.reset()
    rule.reset(env)
    ref = _dispatch_to_end(make_eval_env(cfg, rule, times), means, None)
    steps = 0
    while not bool(env.terminated.all()):
        sim = HRCSchedulingEnv(Problem(env.assembly, model), num_envs=env.num_envs, seed=0)
        sim.state.update_(env.state)  # indexing picks envs: env.state[index]
        first = _action_td(rule.act(td), env)
        out = sim.step(first.clone())["next"]
        assert torch.equal(_dispatch_to_end(sim, means, out), ref)
        td = env.step(first)["next"]
        steps += 1
    assert steps >= env.T


def _mid_episode(cfg, means, times, decisions: int):
    """The eval env after ``decisions`` dispatch steps, and its current observation."""
    rule = DispatchScheduler(operator_means=means)
    env = make_eval_env(cfg, rule, times)
    td = env.reset()
    rule.reset(env)
    for _ in range(decisions):
        td = env.step(_action_td(rule.act(td), env))["next"]
    return env, td


def test_rollout_never_reads_the_sampled_durations() -> None:
    """Scrambling the folder's hidden draws (unstarted durations, the end of the operator's task
    in progress) changes none of the look-ahead's decisions."""
    cfg, model, means, times = _setup(episodes=32)
    env, td = _mid_episode(cfg, means, times, decisions=4)
    r = RolloutScheduler(model, operator_means=means, samples=8, z=0.0)
    r.reset(env)
    first = r.act(td)
    assert r.counts["looked_ahead"] > 0 and r.counts["switched"] > 0
    env.op_times.uniform_(0.1, 3.0)
    busy = env.busy[:, OPERATOR] >= 0
    env.busy_end[busy, OPERATOR] += 5.0
    r.reset(env)  # re-seeds the look-ahead's generator
    assert torch.equal(r.act(td), first)


def test_rollout_futures_on_a_population_are_independent_operators() -> None:
    """On a population model each of a state's ``K`` futures is a folder of its own operator
    (the population's spread of paces), not ``K`` folders of one operator (the spread of one
    operator's days only: about 0.008 here against 0.020)."""
    problem, model, means, times = _setup("population", episodes=2)
    r = RolloutScheduler(model, operator_means=means, samples=4000, max_envs=4000)
    env = make_eval_env(problem, r, times)
    env.reset()
    r.reset(env)
    future, _ = r._futures(torch.tensor([0, 1]), torch.tensor([-1, -1]), torch.zeros(2))
    op = torch.isfinite(future[0, 0])

    def pace_spread(draws: torch.Tensor) -> float:  # variance of each draw's mean log duration
        return float(torch.log(draws[:, op]).mean(1).var())

    gen = torch.Generator().manual_seed(0)
    population = pace_spread(model.sample((4000,), gen))
    one_operator = pace_spread(model.sample((1, 4000), gen)[0])
    assert one_operator < 0.6 * population
    for state in future:
        assert abs(pace_spread(state) - population) < 0.15 * population


def test_infinite_caution_is_dispatch_and_never_beats_clairvoyant() -> None:
    """With a gate no gain passes, the look-ahead is exactly ``dispatch``; with the default gate
    it overrides the rule, takes valid actions only, and no folder beats its clairvoyant optimum.
    (Its gain over ``dispatch`` is measured on 1000 folders, docs/tuning.md: on a few dozen folders
    one folder's luck outweighs it.)"""
    cfg, model, means, times = _setup(episodes=12)
    ref = run_scheduler(cfg, DispatchScheduler(operator_means=means), times).total_time
    cautious = RolloutScheduler(model, operator_means=means, samples=8, z=1e9)
    same = run_scheduler(cfg, cautious, times).total_time
    assert (same == ref).all()
    assert cautious.counts["looked_ahead"] > 0 and cautious.counts["switched"] == 0
    r = RolloutScheduler(model, operator_means=means, samples=8)
    ours = run_scheduler(cfg, r, times, check_actions=True).total_time
    assert r.counts["switched"] > 0 and (ours != ref).any()
    bound = run_bound(cfg, Clairvoyant(), times).total_time
    assert (ours >= bound - 1e-4).all()


def test_the_gate_takes_the_best_significant_gain(monkeypatch) -> None:
    """Given look-ahead totals, the rule's action is replaced by the candidate of least mean
    total among those whose paired gain exceeds z standard errors, and only then."""
    cfg, model, means, times = _setup(episodes=4)
    env, td = _mid_episode(cfg, means, times, decisions=2)
    r = RolloutScheduler(model, operator_means=means, samples=4, z=2.0)
    r.reset(env)
    base = r.base.act(td)
    rows_seen = []

    def fake_q(rows, cand):
        rows_seen.append(rows)
        n, K = rows.numel(), r.samples
        q = torch.full((n, env.T, K), 6.0, dtype=torch.float64)
        other = [torch.nonzero(cand[i] & (torch.arange(env.T) != base[rows[i]] - 1))[:, 0]
                 for i in range(n)]
        for i in range(n):
            sure, noisy = other[i][0], other[i][1]
            q[i, sure] = 5.9  # gain 0.1 on every draw: se 0, passes
            q[i, noisy] = torch.tensor([4.0, 8.0, 4.0, 7.0], dtype=torch.float64)  # mean 5.75
        return q

    monkeypatch.setattr(r, "_q_values", fake_q)
    action = r.act(td)
    rows = rows_seen[0].tolist()
    assert rows

    def others(e: int) -> list[int]:  # valid common tasks other than the rule's choice
        c = torch.nonzero(r.env.mask[e, 1:] & r.base.common)[:, 0].tolist()
        return [j for j in c if j != int(base[e]) - 1]

    assert all(int(action[e]) - 1 == others(e)[0] for e in rows)  # the sure gain wins
    r.z = 0.0  # plain argmin: the noisy candidate's larger mean gain wins
    action = r.act(td)
    assert all(int(action[e]) - 1 == others(e)[1] for e in rows)
    untouched = torch.ones(env.num_envs, dtype=torch.bool)
    untouched[rows] = False
    assert torch.equal(action[untouched], base[untouched])


def test_in_progress_draws_are_conditional(folder_assembly) -> None:
    """D | D > e for the operator's task in progress: E[D | D > mu] = mu + sigma * phi(0) / 0.5
    for N(mu, sigma) (the truncation at 10% of mu is far below); past every draw -> ends now."""
    cfg, model, _, _ = _setup()
    r = RolloutScheduler(model, samples=20000, max_envs=20000)
    r.gen = torch.Generator().manual_seed(0)
    task = folder_assembly.index_of(4)  # operator mean 1.029, sigma 0.2 (high_variance)
    mu, sigma = 1.029, 0.2
    d = r._in_progress_draws(torch.tensor([task]), torch.tensor([mu]))
    assert (d > mu).all()
    assert float(d.double().mean()) == pytest.approx(mu + sigma * 2 / math.sqrt(2 * math.pi),
                                                     abs=0.005)
    r.max_tries = 3
    d = r._in_progress_draws(torch.tensor([task]), torch.tensor([mu + 10 * sigma]))
    assert (d == torch.tensor(mu + 10 * sigma)).all()
    assert r.counts["conditional_fallbacks"] == 20000


def test_rollout_arguments_and_setup(folder_assembly) -> None:
    _, model, _, _ = _setup()
    for kw, match in (({"samples": 1}, "rollout.samples"), ({"z": -1.0}, "rollout.z"),
                      ({"z": math.inf}, "rollout.z"), ({"max_envs": 8}, "rollout.max_envs"),
                      ({"seed": "x"}, "rollout.seed")):
        with pytest.raises(ValueError, match=match):
            RolloutScheduler(model, **kw)
    env = HRCSchedulingEnv(Problem(folder_assembly, model, iterations=3), num_envs=2)
    with pytest.raises(ValueError, match="setup 1 only"):
        RolloutScheduler(model).reset(env)


def test_evaluate_runs_rollout_and_validates_its_config(tmp_path: Path) -> None:
    from hrc_torchrl.evaluate import evaluate
    from hrc_torchrl.evaluation.settings import validate

    base = ["episodes=12", "output.figures=false", "output.print_table=false", "logger=none"]
    with pytest.raises(ConfigError, match="rollout.samples"):
        validate(compose_config([*base, "schedulers=[rollout]", "scheduler.rollout.samples=1"],
                                config_name="evaluate"))
    cfg = compose_config([*base, "schedulers=[dispatch,rollout]", "paired_with=[dispatch]",
                          "scheduler.rollout.samples=8"], config_name="evaluate")
    stats = evaluate(cfg, tmp_path, log=lambda s: None)["stats"]
    info = stats["rollout"]
    assert info["samples"] == 8 and info["looked_ahead"] > 0 and info["rollouts"] > 0
    assert "vs_dispatch" in info
    notes = []
    cfg = compose_config([*base, "scenario=stress", "schedulers=[dispatch,rollout]"],
                         config_name="evaluate")
    evaluate(cfg, tmp_path / "stress", log=notes.append)
    assert any("skipping rollout" in n and "setup 1" in n for n in notes)
    cfg = compose_config([*base, "episodes=6", "scenario=population",
                          "schedulers=[dispatch_hedged,rollout_hedged]",
                          "paired_with=[dispatch_hedged]", "scheduler.rollout.samples=4"],
                         config_name="evaluate")
    info = evaluate(cfg, tmp_path / "population", log=lambda s: None)["stats"]["rollout_hedged"]
    assert info["base"] == "dispatch_hedged" and info["samples"] == 4 and info["rollouts"] > 0
    assert "vs_dispatch_hedged" in info


# ---- rollout_hedged: the look-ahead over dispatch_hedged, the future from its pace posterior --
def _hedged_setup(episodes: int, samples: int, z: float = 2.0, *extra: str,
                  scenario: str = "population"):
    from omegaconf import OmegaConf

    from hrc_torchrl.schedulers import registry
    from hrc_torchrl.schedulers.solver import nominal_schedule

    cfg = compose_config([f"scenario={scenario}", f"scheduler.rollout.samples={samples}",
                          f"scheduler.rollout.z={z}", *extra], config_name="evaluate")
    problem = problem_from_cfg(cfg)
    inputs = registry.BuildInputs(problem, nominal_schedule(problem.assembly),
                                  registry.check_settings(OmegaConf.to_container(cfg.scheduler)))
    return problem, inputs, registry, sample_folders(problem, episodes, int(cfg.eval_seed))


def test_posterior_level_draws_have_the_estimate_s_moments() -> None:
    """``PaceEstimate.sample_task_levels``: after some completions, 100 000 draws of each
    task's level have the posterior's mean and variance (``task_theta``), the levels of two
    tasks are correlated (the shared pace), and tasks the operator cannot do are NaN."""
    from hrc_torchrl.problem.pace import PaceEstimate, PacePrior

    problem, *_ = _hedged_setup(1, 2)
    prior = PacePrior.from_model(problem.operator_model, 1)
    est = PaceEstimate(prior, num_envs=3)
    op = torch.isfinite(prior.base)
    k0, k1 = torch.nonzero(op)[:2, 0].tolist()
    est.observe(torch.tensor([True, True, False]), torch.tensor([k0, k1, 0]),
                torch.tensor([0.5, 2.0, 1.0], dtype=torch.float64))
    draws = est.sample_task_levels(torch.tensor([0, 1, 2]), 100_000, torch.Generator().manual_seed(0))
    mean, var = est.task_theta()
    assert draws.shape == (3, 100_000, problem.assembly.num_tasks)
    assert torch.isnan(draws[:, :, ~op]).all() and torch.isfinite(draws[:, :, op]).all()
    assert torch.allclose(draws[:, :, op].mean(1), mean[:, op], atol=0.002)
    assert torch.allclose(draws[:, :, op].var(1), var[:, op], rtol=0.02)
    assert float(torch.corrcoef(draws[2, :, [k0, k1]].T)[0, 1]) > 0.5


@pytest.mark.parametrize(("scenario", "episodes", "folders"),
                         [("population", 16, 1), ("shift", 2, 3)])
def test_rollout_hedged_continuations_replay_dispatch_hedged_exactly(scenario, episodes,
                                                                     folders) -> None:
    """At every decision of a ``dispatch_hedged`` run, a continuation of the look-ahead fed the
    folder's own hidden draws (its posterior copied, its completion tracker primed with the
    action) ends the folder at the same minute as the run itself. In a shift that is the
    folder the decision is in, with the posterior carried over from the folders before."""
    problem, inputs, registry, times = _hedged_setup(
        episodes, 2, 2.0, f"scenario.iterations={folders}", scenario=scenario)
    run = run_scheduler(problem, registry.build("dispatch_hedged", inputs)[0], times)
    folder_end = torch.as_tensor(run.iteration_times).cumsum(1)  # [E, I] the clock at each end
    assert torch.allclose(folder_end[:, -1], torch.as_tensor(run.total_time), atol=1e-4)
    r = registry.build("rollout_hedged", inputs)[0]
    env = make_eval_env(problem, r, times)
    td = env.reset()
    r.reset(env)
    steps = 0
    while not bool(env.terminated.all()):
        base = r.base.act(td)
        rows = (~env.terminated).nonzero().squeeze(-1)
        it = env.state["iter_index"][rows]
        hidden = env.state["hidden"]
        future = hidden["op_times"][rows, it].unsqueeze(1).expand(-1, 2, -1)
        end = hidden["busy_end"][rows]
        clock = r._simulate(rows, torch.arange(rows.numel()), base[rows] - 1, future,
                            end[:, 0], end[:, OPERATOR].unsqueeze(1).expand(-1, 2))
        assert torch.allclose(clock[:, 0], folder_end[rows, it].to(clock.dtype), atol=1e-4)
        assert (clock[:, 1] == clock[:, 0]).all()
        td = env.step(_action_td(base, env))["next"]
        steps += 1
    assert steps >= env.T * env.iterations


def test_rollout_hedged_future_is_conditioned_on_the_task_in_progress() -> None:
    """The drawn durations of the operator's task in progress exceed its elapsed minutes (but
    for the counted draws that found none within ``max_tries`` and end now), and the draws
    kept are of a slower operator (the levels are redrawn with the task, not only its noise):
    their mean level is above the posterior's."""
    problem, inputs, registry, times = _hedged_setup(1, 4000)
    r = registry.build("rollout_hedged", inputs)[0]
    env = make_eval_env(problem, r, times)
    env.reset()
    r.reset(env)
    k = int(torch.nonzero(torch.isfinite(r.base.pace.prior.base))[0, 0])
    elapsed = torch.tensor([float(r.base.pace.expected()[0, k]) * 1.3])
    r.gen = torch.Generator().manual_seed(1)
    future, d = r._futures(torch.tensor([0]), torch.tensor([k]), elapsed)
    ends_now = d == elapsed
    assert future.shape == (1, 4000, env.T) and ((d > elapsed) | ends_now).all()
    assert int(ends_now.sum()) == r.counts["conditional_fallbacks"] < 10
    assert torch.equal(d[~ends_now], future[:, :, k][~ends_now])
    log_ratio = torch.log(future[0, :, k]).mean() - r.base.pace.prior.base[k]
    prior_level = float(r.base.pace.theta()[0][0])
    assert float(log_ratio) > prior_level + 0.1  # the noise and the level are both shifted up
    idle, _ = r._futures(torch.tensor([0]), torch.tensor([-1]), elapsed)
    assert (idle[0, :, k] <= elapsed).any()  # idle: nothing to condition on


def test_rollout_hedged_gate_validity_and_what_it_never_reads() -> None:
    """With a gate no gain passes, ``rollout_hedged`` is exactly ``dispatch_hedged``; with
    ``z = 0`` it overrides the rule, takes valid actions only and no folder beats its
    clairvoyant optimum; scrambling the folders' hidden draws changes none of its look-ahead
    values. Interruptions and the stress setup are refused by name."""
    problem, inputs, registry, times = _hedged_setup(8, 8, 1e9)
    ref = run_scheduler(problem, registry.build("dispatch_hedged", inputs)[0], times).total_time
    cautious = registry.build("rollout_hedged", inputs)[0]
    assert cautious.name == "rollout_hedged"
    assert (run_scheduler(problem, cautious, times).total_time == ref).all()
    assert cautious.counts["looked_ahead"] > 0 and cautious.counts["switched"] == 0
    r = registry.build("rollout_hedged", inputs)[0]
    r.z = 0.0
    ours = run_scheduler(problem, r, times, check_actions=True).total_time
    assert r.counts["switched"] > 0 and (ours != ref).any()
    assert (ours >= run_bound(problem, Clairvoyant(), times).total_time - 1e-4).all()
    env = make_eval_env(problem, r, times)
    td = env.reset()
    r.reset(env)
    for _ in range(3):
        td = env.step(_action_td(r.act(td), env))["next"]
    r.base.act(td)  # the rule's estimate takes in this state's completions
    cand = env.mask[:, 1:] & r.base.common
    rows = torch.arange(env.num_envs)

    def looked_ahead() -> torch.Tensor:
        r.gen.manual_seed(r.seed)
        return r._q_values(rows, cand)

    q = looked_ahead()
    assert (q[cand] > 0).all() and bool((env.busy[:, OPERATOR] >= 0).any())
    env.op_times.uniform_(0.1, 3.0)
    env.busy_end[env.busy[:, OPERATOR] >= 0, OPERATOR] += 5.0
    assert torch.equal(looked_ahead(), q)
    interrupted, told, _, folders = _hedged_setup(1, 2, 2.0,
                                                  "scenario.operator_model.interruption_rate=0.03")
    assert "interruption" in registry.not_applicable("rollout_hedged", interrupted, False)
    refused = registry.build("rollout_hedged", told)[0]
    with pytest.raises(ValueError, match="rollout_hedged: operator models with interruptions"):
        refused.reset(make_eval_env(interrupted, refused, folders))
    stress, told, _, folders = _hedged_setup(1, 2, 2.0, scenario="stress_fatigue")
    assert "stress setup" in registry.not_applicable("rollout_hedged", stress, False)
    refused = registry.build("rollout_hedged", told)[0]
    stress_env = make_eval_env(stress, refused, folders)
    with pytest.raises(ValueError, match="rollout_hedged: the stress setup is not supported"):
        refused.reset(stress_env)
    with pytest.raises(ValueError, match="rests between folders are not supported"):
        run_to_folder_end(stress_env, lambda t: t, stress_env.reset())


def test_rollout_hedged_in_a_shift_is_valid_and_gated() -> None:
    """In a shift (one operator, here 3 folders, the posterior carried across them) an
    impassable gate is exactly ``dispatch_hedged``; ``z = 0`` overrides it in later folders
    too, with valid actions only, and no folder ends before its clairvoyant optimum."""
    problem, inputs, registry, times = _hedged_setup(2, 8, 1e9, "scenario.iterations=3",
                                                     scenario="shift")
    assert registry.not_applicable("rollout_hedged", problem, False) is None
    ref = run_scheduler(problem, registry.build("dispatch_hedged", inputs)[0], times)
    cautious = registry.build("rollout_hedged", inputs)[0]
    assert (run_scheduler(problem, cautious, times).total_time == ref.total_time).all()
    assert cautious.counts["looked_ahead"] > 0 and cautious.counts["switched"] == 0
    r = registry.build("rollout_hedged", inputs)[0]
    r.z, r.samples = 0.0, 2
    ours = run_scheduler(problem, r, times, check_actions=True)
    assert r.counts["switched"] > 0
    changed = ours.iteration_times != ref.iteration_times  # [E, I]
    assert changed[:, 1:].any()  # not only in the first folder
    E, folders, T = times.shape
    per_folder, _ = Clairvoyant().solve(problem.assembly, times.reshape(E * folders, 1, T))
    assert (ours.iteration_times.reshape(-1) >= per_folder - 1e-4).all()
