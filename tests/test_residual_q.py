"""network.prior=makespan: a Q-network on top of the dispatch rule (ResidualQNet)."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from tensordict import TensorDict

from hrc_torchrl.config import make_env
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.learn.checkpoint import load_policy, read_checkpoint
from hrc_torchrl.learn.dqn import ResidualQNet, make_loss, make_qvalue_actor
from hrc_torchrl.learn.settings import TrainSettings
from hrc_torchrl.schedulers import DispatchScheduler
from hrc_torchrl.train import train
from tests.test_train import tiny_cfg

RESIDUAL = {"num_cells": [16, 16], "prior": "makespan", "tie_break": 1e-5}


def _planning_env(scenario: str, shaping: str, num_envs: int = 1, seed: int = 0):
    return make_env(scenario, num_envs=num_envs, seed=seed, obs_mode="planning",
                    overrides=[f"reward.shaping={shaping}"])


def _decisions_unlike_dispatch(env, actor, rule=None) -> tuple[int, int]:
    """Step ``env`` with ``rule`` (default: the dispatch rule) to the end; (decisions, those
    where ``actor``'s greedy action differs from the rule's)."""
    rule = rule or DispatchScheduler(operator_means=env.estimate.mu.tolist())
    td = env.reset()
    rule.reset(env)
    decisions = differ = 0
    while not bool(td["done"].all()):
        live = ~td["done"].squeeze(-1)
        want = rule.act(td)
        with torch.no_grad():
            differ += int((actor(td.clone())["action"] != want)[live].sum())
        decisions += int(live.sum())
        td = env.step(td.set("action", want))["next"]
    return decisions, differ


@pytest.mark.parametrize(("scenario", "shaping", "dueling"), [
    ("high_variance", "makespan", False), ("high_variance", "none", False),
    ("bimodal", "makespan", False), ("bimodal", "none", False), ("high_variance", "makespan", True),
])
def test_untrained_residual_policy_takes_the_dispatch_actions(scenario, shaping, dueling):
    """The zero-initialised residual's greedy action is dispatch's at every decision."""
    env = _planning_env(scenario, shaping, num_envs=128, seed=5)
    torch.manual_seed(0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched,
                              {**RESIDUAL, "dueling": dueling}, env=env)
    assert isinstance(actor.module[0].module, ResidualQNet)
    decisions, differ = _decisions_unlike_dispatch(env, actor)
    assert differ == 0 and decisions >= 128 * env.T


def test_without_the_tie_break_the_actions_are_not_dispatch():
    """The tie-break is what makes the prior's argmax the rule's choice (not the lowest index)."""
    env = _planning_env("high_variance", "makespan", num_envs=128, seed=5)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched,
                              {**RESIDUAL, "tie_break": 0.0}, env=env)
    decisions, differ = _decisions_unlike_dispatch(env, actor)
    assert 0 < differ < decisions


def test_prior_is_minus_the_regret_plus_the_tie_break():
    env = _planning_env("high_variance", "makespan", num_envs=4)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, RESIDUAL, env=env)
    td = env.reset()
    obs = td["observation"]
    q = actor.module[0](TensorDict({"observation": obs}, [4]))["action_value"]
    net = actor.module[0].module
    regret = torch.nn.functional.pad(obs[:, env.obs_layout["candidate_regret"]], (1, 0))
    tie = net.tie_break[td["agent"]]
    torch.testing.assert_close(q, tie - regret)
    assert float(tie.max()) <= 3e-5 and float(tie[:, 0].abs().max()) == 0.0


def test_residual_needs_the_planning_observation():
    env = make_env("high_variance", num_envs=1, obs_mode="extended")
    with pytest.raises(ConfigError, match=r"env.obs_mode in \['planning', 'adaptive', 'hedged'\]"):
        make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, RESIDUAL, env=env)
    with pytest.raises(ConfigError, match="network.prior"):
        make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, {"prior": "heuristic"})


def _perturbed_residual(scale: float):
    """A residual actor on a planning env, its weights moved off zero by ``scale`` (seeded)."""
    env = _planning_env("high_variance", "makespan")
    torch.manual_seed(1)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, RESIDUAL, env=env)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(scale * torch.randn_like(p))
    return env, actor


@pytest.mark.parametrize("impl", ["fused", "torchrl"])
def test_residual_loss_gradients_reach_the_mlp_only(impl):
    """Both loss implementations train the residual MLP (the prior has no parameters) and agree."""
    env, actor = _perturbed_residual(0.1)
    names = [n for n, _ in actor.named_parameters()]
    assert names and all(".mlp." in n for n in names)
    cfg = {"gamma": 1.0, "double_dqn": True, "tau": 0.05, "loss_function": "l2"}
    ref, _ = make_loss(actor, {**cfg, "impl": "torchrl"})
    mod, _ = make_loss(actor, {**cfg, "impl": impl})
    g = torch.Generator().manual_seed(2)
    B, A = 32, env.A
    obs = torch.rand(B, env.obs_dim, generator=g)
    term = torch.rand(B, 1, generator=g) < 0.2
    batch = TensorDict({
        "observation": obs, "action_mask": torch.ones(B, A, dtype=torch.bool),
        "action": torch.randint(0, A, (B,), generator=g),
        "next": {"observation": torch.rand(B, env.obs_dim, generator=g),
                 "action_mask": torch.rand(B, A, generator=g) < 0.5,
                 "reward": torch.randn(B, 1, generator=g), "done": term, "terminated": term},
    }, [B])
    batch["next", "action_mask"][:, 1] = True
    losses = []
    for module in (ref, mod):
        actor.zero_grad(set_to_none=True)
        loss = module(batch.clone())["loss"]
        loss.backward()
        losses.append((loss.detach(), [p.grad.clone() for p in actor.parameters()]))
    torch.testing.assert_close(losses[1][0], losses[0][0], rtol=1e-6, atol=1e-7)
    for a, b in zip(losses[0][1], losses[1][1], strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-7)
    assert all(float(gr.abs().sum()) > 0 for gr in losses[1][1][-2:])


def test_rule_bootstrap_targets_the_rules_next_action():
    """loss.bootstrap=rule: the TD target is r + Q_target(s', the prior's masked argmax), the
    rule's choice, not the online argmax; and it is refused where there is no rule."""
    env, actor = _perturbed_residual(0.3)
    cfg = {"gamma": 1.0, "double_dqn": True, "tau": 0.05, "loss_function": "l2", "impl": "fused"}
    rule_loss, _ = make_loss(actor, {**cfg, "bootstrap": "rule"})
    greedy_loss, _ = make_loss(actor, cfg)
    g = torch.Generator().manual_seed(2)
    B, A = 64, env.A
    term = torch.zeros(B, 1, dtype=torch.bool)
    nxt = torch.rand(B, env.obs_dim, generator=g)
    mask = torch.rand(B, A, generator=g) < 0.6
    mask[:, 1] = True
    batch = TensorDict({
        "observation": torch.rand(B, env.obs_dim, generator=g),
        "action_mask": torch.ones(B, A, dtype=torch.bool),
        "action": torch.randint(0, A, (B,), generator=g),
        "next": {"observation": nxt, "action_mask": mask, "reward": torch.randn(B, 1, generator=g),
                 "done": term, "terminated": term},
    }, [B])
    net = actor.module[0].module
    with torch.no_grad():
        low = torch.finfo(torch.float32).min
        q_sa = net(batch["observation"]).gather(-1, batch["action"].view(B, 1)).squeeze(-1)
        q_next = net(nxt)  # the target network equals the online one before any update
        want = {}
        for name, pick in (("rule", net.prior(nxt)), ("greedy", q_next)):
            a = torch.where(mask, pick, low).argmax(-1, keepdim=True)
            want[name] = batch["next", "reward"].view(B) + q_next.gather(-1, a).squeeze(-1)
    assert not torch.equal(want["rule"], want["greedy"])  # the two targets differ here
    for name, module in (("rule", rule_loss), ("greedy", greedy_loss)):
        td = batch.clone()
        loss = module(td)["loss"]
        torch.testing.assert_close(loss, (q_sa - want[name]).pow(2).mean(), rtol=1e-5, atol=1e-6)
    plain = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, {"num_cells": [8]})
    with pytest.raises(ConfigError, match="network.prior=makespan"):
        make_loss(plain, {**cfg, "bootstrap": "rule"})
    with pytest.raises(ConfigError, match="loss.impl=fused"):
        make_loss(actor, {**cfg, "impl": "torchrl", "bootstrap": "rule"})
    with pytest.raises(ConfigError, match="loss.bootstrap"):
        make_loss(actor, {**cfg, "bootstrap": "target"})
    for bad, match in ((["loss.bootstrap=rule"], "network.prior=makespan"),
                       (["loss.bootstrap=sarsa"], "loss.bootstrap"),
                       (["loss.bootstrap=rule", "network.prior=makespan", "env.obs_mode=planning",
                         "loss.impl=torchrl"], "loss.impl=fused")):
        with pytest.raises(ConfigError, match=match):
            TrainSettings.from_cfg(tiny_cfg(*bad))  # at start-up, before anything is written


@pytest.mark.parametrize("gate", ["auto", "mean"])
def test_residual_training_checkpoint_reloads_the_same_q(tmp_path, gate):
    """A tiny run with the prior trains, and its checkpoint rebuilds the same residual Q; with
    the paired gate (``auto`` here), best.pt keeps frame 0 unless a network beats it clearly."""
    cfg = tiny_cfg("env.obs_mode=planning", "reward.shaping=makespan", "network.prior=makespan",
                   f"checkpointing.best_gate={gate}")
    train(cfg, tmp_path)
    policy, train_cfg = load_policy(tmp_path / "checkpoints" / "final.pt")
    assert train_cfg.network.prior == "makespan"
    net = policy.module[0].module
    assert isinstance(net, ResidualQNet)
    env = _planning_env("high_variance", "makespan", num_envs=8, seed=3)
    td = env.reset()
    with torch.no_grad():
        q = policy.module[0](td.clone())["action_value"]
        prior = net.prior(td["observation"])
    assert not torch.equal(q, prior)  # the residual was trained away from zero
    torch.testing.assert_close(q - prior, net.mlp(td["observation"]))
    # the untrained policy (here: dispatch) was validated at frame 0 and is a best.pt candidate
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["frames"] == "0" and rows[0]["eval_return_mean"] != ""
    best = read_checkpoint(tmp_path / "checkpoints" / "best.pt")["counters"]
    evals = [float(r["eval_return_mean"]) for r in rows if r["eval_return_mean"]]
    assert best["best_return"] >= float(rows[0]["eval_return_mean"]) - 1e-6
    summary = json.loads((tmp_path / "eval_summary.json").read_text())
    if gate == "mean":
        assert best["best_return"] == pytest.approx(max(evals), abs=1e-6)
        assert best["reference_returns"] is None and summary["best_gate"] == "mean"
    else:  # the first validation's per-folder returns are the reference
        assert summary["best_gate"] == "paired"
        assert len(best["reference_returns"]) == cfg.train.eval_episodes
        assert sum(best["reference_returns"]) / cfg.train.eval_episodes == pytest.approx(
            float(rows[0]["eval_return_mean"]), abs=1e-4)
        assert any(best["best_return"] == pytest.approx(e, abs=1e-6) for e in evals)


def test_paired_gate_keeps_the_reference_unless_beaten_clearly(tmp_path, monkeypatch):
    """``keep_if_best`` with per-folder returns: the first validation is the reference; a later
    one with a higher mean replaces it only with a paired 95 % interval above 0."""
    from hrc_torchrl.learn.checkpointer import Checkpointer, paired_gain_is_significant
    from hrc_torchrl.learn.state import TrainState

    saved = []
    ckpt = Checkpointer.__new__(Checkpointer)
    monkeypatch.setattr(ckpt, "save", lambda name, state, **kw: saved.append(state.frames),
                        raising=False)
    state = TrainState()
    gen = torch.Generator().manual_seed(0)
    ref = -6.0 + 0.3 * torch.randn(200, generator=gen, dtype=torch.float64)

    def offer(frames, returns):
        state.frames = frames
        return ckpt.keep_if_best({"eval_return_mean": float(returns.mean())}, state,
                                 returns=returns)

    assert offer(0, ref) and saved == [0] and state.reference_returns == ref.tolist()
    noise = 0.3 * torch.randn(200, generator=gen, dtype=torch.float64)
    lucky = ref + noise - noise.mean() + 0.01  # a higher mean, well inside the noise
    assert not paired_gain_is_significant(lucky - ref)
    assert not offer(1, lucky) and saved == [0] and state.best_frames == 0
    assert not offer(2, ref.clone())  # the rule's own actions: all differences 0
    clear = ref + 0.05 + 0.01 * noise  # a small, consistent gain
    assert paired_gain_is_significant(clear - ref)
    assert offer(3, clear) and saved == [0, 3] and state.best_frames == 3
    # later candidates must beat the best mean too, and still the reference clearly
    assert not offer(4, ref + 0.04)
    assert offer(5, ref + 0.06) and state.best_frames == 5
    assert not paired_gain_is_significant(torch.tensor([1.0]))  # one folder: no interval
    # without returns (checkpointing.best_gate=mean) the mean alone decides
    state2 = TrainState()
    assert ckpt.keep_if_best({"eval_return_mean": -6.0}, state2)
    assert ckpt.keep_if_best({"eval_return_mean": -5.999}, state2)
    assert state2.reference_returns is None


def test_bad_best_gate_is_refused():
    from hrc_torchrl.learn.settings import TrainSettings

    with pytest.raises(ConfigError, match=r"checkpointing.best_gate: expected one of \['auto', "
                                          r"'mean', 'paired'\], got 'best'"):
        TrainSettings.from_cfg(tiny_cfg("checkpointing.best_gate=best"))
    prior = TrainSettings.from_cfg(tiny_cfg("env.obs_mode=planning", "network.prior=makespan"))
    assert prior.best_gate == "paired" and TrainSettings.from_cfg(tiny_cfg()).best_gate == "mean"


def test_resume_of_a_checkpoint_from_before_network_prior():
    """A checkpoint config without ``network.prior`` is a ``prior=none`` run."""
    from omegaconf import OmegaConf

    from hrc_torchrl.learn.checkpoint import validate_resume

    cfg = tiny_cfg()
    old = OmegaConf.to_container(cfg, resolve=True)
    del old["network"]["prior"]
    validate_resume({"path": "old.pt", "config": old}, cfg)
    with pytest.raises(ConfigError, match="network.prior"):
        validate_resume({"path": "old.pt", "config": old}, tiny_cfg("network.prior=makespan"))


def test_residual_on_the_adaptive_observation_reads_this_operators_regret():
    """``obs_mode=adaptive`` carries the rule's regret on this operator's estimated times: the
    residual prior accepts it (training and loading check the same list) and starts at it."""
    from hrc_torchrl.config import compose_config
    from hrc_torchrl.learn.settings import TrainSettings

    env = make_env("population", num_envs=4, obs_mode="adaptive")
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, RESIDUAL, env=env)
    td = env.reset()
    obs = td["observation"]
    q = actor.module[0](TensorDict({"observation": obs}, [4]))["action_value"]
    regret = torch.nn.functional.pad(obs[:, env.obs_layout["candidate_regret"]], (1, 0))
    torch.testing.assert_close(q, actor.module[0].module.tie_break[td["agent"]] - regret)
    TrainSettings.from_cfg(compose_config(["scenario=population", "env.obs_mode=adaptive",
                                           "network.prior=makespan"]))


@pytest.mark.parametrize(("scenario", "obs_mode"), [
    ("population", "adaptive"), ("population", "hedged"), ("shift", "adaptive"),
    ("shift", "hedged"), ("stress_fatigue", "hedged")])
def test_untrained_residual_on_the_pace_layouts_is_the_adaptive_rule(scenario, obs_mode):
    """On ``adaptive`` / ``hedged`` the zero-initialised residual's greedy action is that of
    ``dispatch_adaptive`` / ``dispatch_hedged``. In one folder at every decision; in a shift the
    env observes every completion at its time, while the rule, reading the state at its
    decisions only, knows some of them (an operator finishing with nothing to start) only to an
    interval, so the two pace estimates drift apart slightly and a few near-ties differ (the
    more so as the operator x task term lets one task's time move that task's estimate: 1 of
    12 800 decisions without it, 36 with the default ``sd_operator_task`` 0.05, 51 with 0.1).
    With rests (``stress_fatigue``) the rule rests ahead as ``dispatch_rest_ahead`` does."""
    from hrc_torchrl.schedulers.adaptive import AdaptiveDispatchScheduler

    env = make_env(scenario, num_envs=8 if scenario == "stress_fatigue" else 64, seed=3,
                   obs_mode=obs_mode)
    torch.manual_seed(0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, RESIDUAL, env=env)
    rule = AdaptiveDispatchScheduler(env.pace.prior, hedge=obs_mode == "hedged",
                                     rest_ahead="stress_gain" in env.obs_layout,
                                     operator_means=env.estimate.mu.tolist())
    decisions, differ = _decisions_unlike_dispatch(env, actor, rule)
    assert decisions >= env.num_envs * env.T * env.iterations // 2
    assert differ == 0 if env.iterations == 1 else differ <= 5e-3 * decisions


def test_untrained_residual_with_rests_rests_ahead_as_dispatch_rest_ahead():
    """With rests (the paper's ``stress`` scenario) the planning layout ends with
    ``stress_gain`` (the next folder's expected stress gain, the anticipating rest rule's), and
    the zero-initialised residual takes ``dispatch_rest_ahead``'s action at every decision, its
    rests included (``stress_fatigue``, on the pace layouts: the test above)."""
    from hrc_torchrl.problem.pace import PacePrior
    from hrc_torchrl.schedulers.adaptive import RestAheadDispatchScheduler

    env = make_env("stress", num_envs=16, seed=3, obs_mode="planning")
    assert list(env.obs_layout)[-1] == "stress_gain"
    assert "stress_gain" not in make_env("high_variance", obs_mode="planning").obs_layout
    rule = RestAheadDispatchScheduler(PacePrior.from_model(env.problem.operator_model,
                                                           env.iterations),
                                      operator_means=env.estimate.mu.tolist())
    td = env.reset()
    rule.reset(env)
    gain = td["observation"][:, env.obs_layout["stress_gain"]].squeeze(-1)
    torch.testing.assert_close(gain, rule.estimate.stress_gain(env.stress_cfg).float())
    torch.manual_seed(0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, RESIDUAL, env=env)
    rests = decisions = 0
    while not bool(td["done"].all()):
        live = ~td["done"].squeeze(-1)
        want = rule.act(td)
        with torch.no_grad():
            assert torch.equal(actor(td.clone())["action"][live], want[live])
        rests += int(((want == 0) & live).sum())
        decisions += int(live.sum())
        td = env.step(td.set("action", want))["next"]
    assert rests >= env.num_envs * 5 and decisions > rests  # the rule rests, and works


def test_summary_says_when_the_kept_policy_is_the_untrained_residual():
    from hrc_torchrl.train import format_summary

    base = {"run_dir": "/r", "checkpoint": "/r/checkpoints/best.pt",
            "best_is_weight_average": False,
            "assembly": {"name": "folder", "num_tasks": 20, "hash": "x"}, "train_episodes": 1,
            "frames": 1, "updates": 1, "wall_s": 1.0, "scenario": "shift", "episodes_evaluated": 1,
            "eval_seed": 1, "eval_total_time_mean": 1.0, "eval_total_time_p95": 1.0}
    text = format_summary({**base, "best_checkpoint_frames": 0, "network_prior": "makespan",
                           "obs_mode": "hedged"})
    assert "frame 0: the untrained residual, i.e. dispatch_hedged; no trained network" in text
    rests = format_summary({**base, "best_checkpoint_frames": 0, "network_prior": "makespan",
                            "obs_mode": "hedged", "observes_stress_gain": True})
    assert ("i.e. dispatch_hedged with the anticipating rest rule of dispatch_rest_ahead; no"
            in rests)
    for other in ({"best_checkpoint_frames": 5120, "network_prior": "makespan"},
                  {"best_checkpoint_frames": 0, "network_prior": "none"}):
        assert "untrained residual" not in format_summary({**base, "obs_mode": "hedged", **other})


def test_the_suggested_evaluation_carries_the_problem_overrides():
    """A run on a fitted population (or another assembly) is compared with the baselines on
    that problem: the printed evaluate command repeats those overrides, not the learner's."""
    from hrc_torchrl.train import format_summary, problem_overrides

    keep = problem_overrides(["scenario=shift", "population@scenario.operator_model=site",
                              "+experiment=population", "train.episodes=60", "seed=3",
                              "scenario.operator_model.sd_operator=0.2", "assembly=a.yaml",
                              "logger=none"])
    assert keep == ["population@scenario.operator_model=site",
                    "scenario.operator_model.sd_operator=0.2", "assembly=a.yaml"]
    base = {"run_dir": "/r", "checkpoint": "/r/checkpoints/final.pt",
            "best_is_weight_average": False, "best_checkpoint_frames": None,
            "assembly": {"name": "folder", "num_tasks": 20, "hash": "x"}, "train_episodes": 1,
            "frames": 1, "updates": 1, "wall_s": 1.0, "scenario": "shift", "episodes_evaluated": 1,
            "eval_seed": 1, "eval_total_time_mean": 1.0, "eval_total_time_p95": 1.0}
    assert format_summary(base, keep).endswith(
        "python -m hrc_torchrl.evaluate scenario=shift population@scenario.operator_model=site "
        "scenario.operator_model.sd_operator=0.2 assembly=a.yaml checkpoint=/r")


def _policy_vs_rule_benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "policy_vs_rule.py"
    spec = importlib.util.spec_from_file_location("policy_vs_rule", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_policy_vs_rule_benchmark_counts_where_the_network_departs():
    """benchmarks/policy_vs_rule.py: the untrained residual never departs from its rule; one
    whose output favours one task departs where that task is valid and not the rule's choice,
    with the estimate's regret of that choice as the margin."""
    bench = _policy_vs_rule_benchmark()
    env = make_env("population", num_envs=16, seed=3, obs_mode="hedged")
    torch.manual_seed(0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, RESIDUAL, env=env)
    r = bench.compare(actor, env)
    assert r["decisions"] >= 16 * env.T // 2 and r["differ"] == 0 and r["margin"] == []
    favoured = 1 + env.problem.assembly.common_tasks[0]  # a task both agents may take
    with torch.no_grad():
        actor.module[0].module.mlp[-1].bias[favoured] = 1.0  # +1 min for that action
    r = bench.compare(actor, make_env("population", num_envs=16, seed=3, obs_mode="hedged"))
    assert r["differ"] > 0 and set(r["task"]) == {favoured}
    assert len(r["margin"]) == r["differ"] and min(r["margin"]) >= -1e-9  # the rule: least regret
    plain = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, {"num_cells": [8]})
    with pytest.raises(SystemExit, match="network.prior=makespan"):
        bench.compare(plain, env)


def test_policy_vs_rule_margins_depart_only_above_the_margin():
    """benchmarks/policy_vs_rule.py --margins: margin 0 is the network's own greedy policy; a
    margin above the network's largest gain over the rule is the rule (no departure, the same
    total times); the untrained residual departs nowhere."""
    from hrc_torchrl.learn.validator import folder_bank, greedy_episodes

    bench = _policy_vs_rule_benchmark()

    def fresh():
        return make_env("population", num_envs=16, seed=3, obs_mode="hedged")

    times = folder_bank(fresh(), 16, 5)
    torch.manual_seed(0)
    actor = make_qvalue_actor(fresh().obs_dim, fresh().action_spec_unbatched, RESIDUAL, env=fresh())
    untrained = bench.margin_table(actor, fresh, times, [0.0])
    assert untrained[0]["departures"] == 0.0 and untrained[0]["diff"]["mean"] == 0.0
    favoured = 1 + fresh().problem.assembly.common_tasks[0]
    with torch.no_grad():
        actor.module[0].module.mlp[-1].bias[favoured] = 1.0  # +1 min for that action
    rows = bench.margin_table(actor, fresh, times, [0.0, 0.5, 2.0])
    by = {row["margin"]: row for row in rows}
    own = greedy_episodes(actor, fresh(), times)["total_time"].double()
    assert by[0.0]["mean"] == pytest.approx(float(own.mean()), abs=1e-9)
    assert by[0.0]["departures"] > 0 and by[0.5]["departures"] > 0  # gains of ~1 min
    assert by[2.0]["departures"] == 0.0 and by[2.0]["diff"]["mean"] == 0.0
    assert by[2.0]["mean"] == pytest.approx(by[float("inf")]["mean"], abs=1e-12)
    assert by[float("inf")]["diff"] is None


def test_policy_vs_rule_refuses_a_negative_margin(tmp_path, monkeypatch):
    bench = _policy_vs_rule_benchmark()
    monkeypatch.setattr("sys.argv", ["policy_vs_rule.py", str(tmp_path), "--margins", "0",
                                     "-0.5"])
    with pytest.raises(SystemExit) as info:
        bench.main()  # before any checkpoint is looked for
    assert info.value.code == "error: --margins: expected minutes >= 0, got -0.5"
