"""Double DQN pipeline: target masking, determinism, W&B offline, resume, bad input."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from hrc_torchrl.config import compose_config, make_env
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.learn.checkpoint import CheckpointError, read_checkpoint
from hrc_torchrl.learn.dqn import epsilon_at, make_loss, make_qvalue_actor
from hrc_torchrl.train import train

pytestmark = pytest.mark.slow  # long end-to-end runs (pyproject.toml's markers)

TINY = [
    "train.episodes=64", "env.num_envs=8", "collector.frames_per_batch=64",
    "collector.init_random_frames=128", "buffer.batch_size=32", "optim.updates_per_frame=0.25",
    "train.eval_every_frames=256", "train.eval_episodes=16", "train.final_eval_episodes=32",
    "train.progress_bar=false", "checkpointing.every_frames=256", "logger=none",
    "train.num_threads=1",
]


def tiny_cfg(*extra: str):
    return compose_config(TINY + list(extra))


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- masking in target
def test_double_dqn_target_uses_best_valid_action_of_online_net():
    torch.manual_seed(0)
    env = make_env("high_variance", num_envs=1)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, {"num_cells": [16]})
    loss_module, _ = make_loss(actor, {"gamma": 1.0, "double_dqn": True, "tau": 1e-3})
    # make the target net differ from the online net, so "online argmax, target value" is testable
    with torch.no_grad():
        for p in loss_module.target_value_network_params.values(True, True):
            p.add_(0.5 * torch.randn_like(p))
    B, A = 64, env.A
    obs, next_obs = torch.randn(B, env.obs_dim), torch.randn(B, env.obs_dim)

    def q_values(params, x):
        with params.to_module(actor):
            return actor.module[0](TensorDict({"observation": x}, [B]))["action_value"]

    with torch.no_grad():
        q_online_next = q_values(loss_module.value_network_params, next_obs)
        q_target_next = q_values(loss_module.target_value_network_params, next_obs)
    # the unmasked online argmax is always forbidden in the next state
    next_mask = torch.rand(B, A) < 0.5
    next_mask[torch.arange(B), q_online_next.argmax(-1)] = False
    next_mask[torch.arange(B), (q_online_next.argmax(-1) + 1) % A] = True
    reward = torch.randn(B, 1)
    done = torch.zeros(B, 1, dtype=torch.bool)
    done[:8] = True
    action = torch.randint(0, A, (B,))
    batch = TensorDict({
        "observation": obs, "action_mask": torch.ones(B, A, dtype=torch.bool), "action": action,
        "next": {"observation": next_obs, "action_mask": next_mask, "reward": reward,
                 "done": done, "terminated": done},
    }, [B])
    loss = loss_module(batch)["loss"]

    masked = q_online_next.masked_fill(~next_mask, -math.inf)
    best_valid = masked.argmax(-1)
    assert not next_mask[torch.arange(B), q_online_next.argmax(-1)].any()
    next_v = q_target_next.gather(1, best_valid[:, None]).squeeze(-1)
    target = reward.squeeze(-1) + (~done.squeeze(-1)).float() * next_v
    with torch.no_grad():
        q_sa = q_values(loss_module.value_network_params, obs).gather(1, action[:, None]).squeeze(-1)
    expected = ((q_sa - target) ** 2).mean()
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    # and it is NOT the unmasked version
    unmasked_v = q_target_next.gather(1, q_online_next.argmax(-1)[:, None]).squeeze(-1)
    wrong = ((q_sa - (reward.squeeze(-1) + (~done.squeeze(-1)).float() * unmasked_v)) ** 2).mean()
    assert not torch.isclose(loss, wrong)


def _batch_for(env, B: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    A = env.A
    next_mask = torch.rand(B, A, generator=g) < 0.4
    next_mask[:, 1] = True
    term = torch.rand(B, 1, generator=g) < 0.2
    return TensorDict({
        "observation": torch.randn(B, env.obs_dim, generator=g),
        "action_mask": torch.ones(B, A, dtype=torch.bool), "action": torch.randint(0, A, (B,), generator=g),
        "next": {"observation": torch.randn(B, env.obs_dim, generator=g), "action_mask": next_mask,
                 "reward": torch.randn(B, 1, generator=g), "done": term, "terminated": term},
    }, [B])


@pytest.mark.parametrize(("loss_function", "dueling"),
                         [("l2", False), ("smooth_l1", False), ("l2", True)])
def test_fused_loss_and_target_update_equal_torchrl(loss_function, dueling):
    """loss.impl=fused computes TorchRL's DQNLoss (Double DQN, masked) and SoftUpdate exactly."""
    env = make_env("high_variance", num_envs=1)
    torch.manual_seed(3)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched,
                              {"num_cells": [16, 16], "dueling": dueling})
    cfg = {"gamma": 0.9, "double_dqn": True, "tau": 0.05, "loss_function": loss_function}
    ref, ref_upd = make_loss(actor, {**cfg, "impl": "torchrl"})
    fused, fused_upd = make_loss(actor, {**cfg, "impl": "fused"})
    assert type(fused).__name__ == "FusedDoubleDQNLoss" and type(ref).__name__ == "DQNLoss"
    with torch.no_grad():  # same (distinct) target nets in both
        for p_ref, p_fused in zip(ref.target_value_network_params.values(True, True),
                                  fused.target_value_network_params.values(True, True),
                                  strict=True):
            p_ref.add_(0.3 * torch.randn_like(p_ref))
            p_fused.copy_(p_ref)
    for seed in range(3):
        batch = _batch_for(env, 64, seed)
        grads = []
        for module in (ref, fused):
            module.zero_grad(set_to_none=True)
            b = batch.clone()
            loss = module(b)["loss"]
            loss.backward()
            grads.append([p.grad.clone() for p in actor.parameters()])
            if module is ref:
                ref_loss, ref_err = loss.detach(), b["td_error"]
            else:
                torch.testing.assert_close(loss.detach(), ref_loss, rtol=1e-6, atol=1e-7)
                torch.testing.assert_close(b["td_error"], ref_err, rtol=1e-6, atol=1e-7)
        for g_ref, g_fused in zip(*grads, strict=True):
            torch.testing.assert_close(g_fused, g_ref, rtol=1e-5, atol=1e-7)
    # the target updates move the targets identically, and the state dicts have the same keys
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(1.0)
    ref_upd.step()
    fused_upd.step()
    for p_ref, p_fused in zip(ref.target_value_network_params.values(True, True),
                              fused.target_value_network_params.values(True, True), strict=True):
        torch.testing.assert_close(p_fused, p_ref)
    assert ref.state_dict().keys() == fused.state_dict().keys()


def test_dueling_q_is_value_plus_centred_advantage():
    from hrc_torchrl.learn.dqn import DuelingQNet

    env = make_env("high_variance", num_envs=1)
    torch.manual_seed(0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched,
                              {"num_cells": [16, 8], "dueling": True})
    net = actor.module[0].module
    assert isinstance(net, DuelingQNet) and net.advantage.out_features == env.A
    obs = torch.randn(5, env.obs_dim)
    h = net.trunk(obs)
    assert h.shape == (5, 8) and bool((h >= 0).all())  # the shared features are activated
    adv = net.advantage(h)
    torch.testing.assert_close(net(obs), net.value(h) + adv - adv.mean(-1, keepdim=True))


def test_lr_decays_linearly_to_lr_end(tmp_path):
    train(tiny_cfg("optim.lr_end=0.0001"), tmp_path)
    ckpt = read_checkpoint(tmp_path / "checkpoints" / "final.pt")
    assert ckpt["optim"]["param_groups"][0]["lr"] == pytest.approx(1e-4)
    with pytest.raises(ConfigError, match="optim.lr_end"):
        train(tiny_cfg("optim.lr_end=-1"), tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_loss_impl_is_validated():
    with pytest.raises(ConfigError, match="loss.impl"):
        train(tiny_cfg("loss.impl=fast"), Path("/nonexistent/never-written"))


def test_epsilon_schedule_is_linear_then_flat():
    assert epsilon_at(0, 1.0, 0.05, 1000) == 1.0
    assert epsilon_at(500, 1.0, 0.05, 1000) == pytest.approx(0.525)
    assert epsilon_at(1000, 1.0, 0.05, 1000) == pytest.approx(0.05)
    assert epsilon_at(10**6, 1.0, 0.05, 1000) == pytest.approx(0.05)


@pytest.mark.parametrize(("scenario", "episodes", "anneal"), [
    ("high_variance", 6000, 2600), ("low_variance", 6000, 2600), ("measured", 6000, 2600),
    ("bimodal", 6000, 3000), ("stress", 500, 2600)])
def test_each_setup_trains_its_budget_from_the_stage_groups(scenario, episodes, anneal):
    """The budget is in `train`, ε in `collector`; a scenario only names the problem, and its
    setup's own values come from conf/{train,collector}/scenario/<name>.yaml."""
    cfg = compose_config([f"scenario={scenario}"])
    assert "train" not in cfg.scenario
    assert cfg.train.episodes == episodes and cfg.collector.eps_anneal_iterations == anneal
    assert (cfg.collector.eps_init, cfg.collector.eps_end) == (1.0, 0.05)
    assert "eps_init" not in cfg.train
    # the command line wins, and the evaluation config (no train/collector) composes the same
    assert compose_config([f"scenario={scenario}", "train.episodes=5"]).train.episodes == 5
    assert compose_config([f"scenario={scenario}"], config_name="evaluate").scenario.name == \
        scenario


# ----------------------------------------------------------------------------- end to end
def test_tiny_training_writes_outputs_and_is_deterministic(tmp_path):
    s1 = train(tiny_cfg(), tmp_path / "a")
    s2 = train(tiny_cfg(), tmp_path / "b")
    for d in ("a", "b"):
        run = tmp_path / d
        for f in ("config.yaml", "metrics.csv", "timings.csv", "eval_summary.json",
                  "checkpoints/last.pt", "checkpoints/final.pt"):
            assert (run / f).is_file(), f
    assert (tmp_path / "a/metrics.csv").read_text() == (tmp_path / "b/metrics.csv").read_text()
    assert s1["eval_total_time_mean"] == s2["eval_total_time_mean"]
    assert s1["train_episodes"] == 64 and s1["updates"] > 0
    rows = read_rows(tmp_path / "a/metrics.csv")
    frames = [int(r["frames"]) for r in rows]
    assert frames == sorted(set(frames))
    assert any(r["eval_total_time_mean"] for r in rows)
    # a different seed gives a different run
    s3 = train(tiny_cfg("seed=1"), tmp_path / "c")
    assert (tmp_path / "c/metrics.csv").read_text() != (tmp_path / "a/metrics.csv").read_text()
    assert s3["seed"] == 1


def test_stress_scenario_trains_with_stress_metrics(tmp_path):
    s = train(tiny_cfg("scenario=stress", "train.episodes=8", "train.eval_episodes=4",
                       "train.final_eval_episodes=4", "train.eval_every_frames=1024"),
              tmp_path)
    assert s["scenario"] == "stress"
    assert s["eval_total_time_mean"] > 15 * 5.0  # 15 folders of at least ~6 minutes
    assert 0.0 <= s["eval_steps_above_share"] <= 1.0


def test_wandb_offline_run_holds_metrics(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    train(tiny_cfg("logger=wandb"), tmp_path)
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    data = b"".join(p.read_bytes() for p in runs[0].glob("run-*.wandb"))
    for key in (b"eval_total_time_mean", b"loss", b"epsilon"):
        assert key in data


# ----------------------------------------------------------------------------- budget, records
@pytest.mark.parametrize(("overrides", "episodes"), [
    (("train.episodes=64",), 64),  # 8 envs: several episodes end in each batch of 64 frames
    (("scenario=stress", "train.episodes=5", "train.eval_episodes=4",
      "train.final_eval_episodes=4", "train.eval_every_frames=1024"), 5),  # 8 end together
])
def test_training_stops_at_exactly_the_episode_budget(tmp_path, overrides, episodes):
    s = train(tiny_cfg(*overrides), tmp_path)
    assert s["train_episodes"] == episodes
    final = read_checkpoint(tmp_path / "checkpoints/final.pt")
    rows = read_rows(tmp_path / "metrics.csv")
    assert final["counters"]["episodes"] == int(rows[-1]["episodes"]) == episodes
    assert int(rows[-1]["frames"]) == s["frames"] == final["counters"]["frames"]


def test_epsilon_anneal_follows_a_shortened_budget(tmp_path, capsys):
    from hrc_torchrl.learn.settings import TrainSettings

    # the documented setups are not capped: 2600 (3000) folders <= half of 6000
    for scenario, folders in (("high_variance", 2600), ("bimodal", 3000), ("stress", 2600)):
        cfg = compose_config([f"scenario={scenario}"])
        assert TrainSettings.from_cfg(cfg).eps_anneal_folders(cfg.scenario.iterations) == folders
    short = TrainSettings.from_cfg(compose_config(["train.episodes=600"]))
    assert short.eps_anneal_folders(1) == 300
    # a short run ends at eps_end (ε over the first 32 of 64 folders), and says so
    train(tiny_cfg(), tmp_path)
    assert "ε anneals over 32 folders" in capsys.readouterr().out
    rows = read_rows(tmp_path / "metrics.csv")
    assert float(rows[-1]["epsilon"]) == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="collector.eps_anneal_fraction"):
        TrainSettings.from_cfg(compose_config(["collector.eps_anneal_fraction=0"]))


def test_run_records_the_assembly_and_the_evaluated_checkpoint(tmp_path):
    import json

    import yaml

    from hrc_torchrl.learn.checkpoint import load_policy
    from hrc_torchrl.problem.assembly import Assembly, load_assembly

    custom = tmp_path / "six.yaml"
    folder = load_assembly("folder").to_dict()
    custom.write_text(yaml.safe_dump({**folder, "name": "six", "tasks": folder["tasks"][:6]}))
    s = train(tiny_cfg(f"assembly={custom}"), tmp_path / "run")
    run = tmp_path / "run"
    asm = Assembly.from_dict(yaml.safe_load((run / "assembly.yaml").read_text()))
    assert asm.num_tasks == 6 and asm.identity == s["assembly"]
    assert json.loads((run / "eval_summary.json").read_text())["assembly"]["name"] == "six"
    for name in ("last.pt", "final.pt", "best.pt"):
        ckpt = read_checkpoint(run / "checkpoints" / name)
        assert ckpt["assembly"] == asm.to_dict() and ckpt["assembly_identity"] == asm.identity
        assert ckpt["scenario"] == "high_variance"
    # the summary evaluates what `evaluate checkpoint=<run>` loads: best.pt, read back
    assert s["checkpoint"] == str(run / "checkpoints/best.pt")
    assert s["final_checkpoint"] == str(run / "checkpoints/final.pt")
    assert s["run_dir"] == str(run)
    actor, _ = load_policy(run)
    best = read_checkpoint(run / "checkpoints/best.pt")["actor"]
    assert all(torch.equal(v, best[k]) for k, v in actor.state_dict().items())
    # without weight averaging, no eval_avg_* columns
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "eval_total_time_mean" in header and not any(c.startswith("eval_avg_") for c in header)


def test_assembly_name_resolver_names_run_directories():
    from omegaconf import OmegaConf

    from hrc_torchrl.config import assembly_label

    assert assembly_label("folder") == "folder"
    assert assembly_label("some/dir/my line.yaml") == "my_line"
    assert assembly_label(OmegaConf.create({"name": "inline", "tasks": []})) == "inline"
    assert assembly_label({"tasks": []}) == "custom"
    cfg = OmegaConf.create({"assembly": "x/six.yml", "d": "${assembly_name:${assembly}}-s0"})
    assert cfg.d == "six-s0"


def test_progress_bar_auto_shows_only_when_interactive(tmp_path, capsys):
    train(tiny_cfg("train.progress_bar=auto", "train.episodes=16"), tmp_path / "a",
          interactive=False)
    assert "ep/s" not in capsys.readouterr().err
    train(tiny_cfg("train.progress_bar=auto", "train.episodes=16"), tmp_path / "b",
          interactive=True)
    assert "16/16" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="train.progress_bar"):
        train(tiny_cfg("train.progress_bar=sometimes"), tmp_path / "c")


def test_cli_refuses_typos_leaves_nothing_behind_and_ends_with_a_summary(tmp_path):
    import os
    import subprocess
    import sys

    from cli_batch import run_cli_batch

    env = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    tiny = [o for o in TINY if o != "train.progress_bar=false"]
    # two refusals and a run in one interpreter (tests/cli_batch.py), the resume in its own
    typo, bad_lr, ok = run_cli_batch(
        "hrc_torchrl.train", [[*tiny, "+optim.lrr=0.01"], [*tiny, "optim.lr=-1",
                                                           "hydra.run.dir=refused"],
                              [*tiny, "train.episodes=16"]], cwd=tmp_path, env=env)
    # an appended typo: rc 2, one line naming it, no run directory (the run's is the only one)
    assert typo.returncode == 2, typo.stderr[-2000:]
    assert typo.stderr.strip().splitlines() == [typo.stderr.strip()]
    assert "optim.lrr" in typo.stderr
    assert bad_lr.returncode == 2 and not (tmp_path / "refused").exists()
    # a run: a human-readable ending, no ANSI escapes, no empty log file, the assembly in the name
    assert ok.returncode == 0, ok.stderr[-2000:]
    (run,) = (tmp_path / "outputs/train/high_variance").iterdir()
    assert run.name.endswith("-folder-s0")
    assert f"run directory: {run}" in ok.stdout
    assert "checkpoint:    checkpoints/best.pt" in ok.stdout and "total time mean" in ok.stdout
    assert "\x1b[" not in ok.stdout + ok.stderr and "{" not in ok.stdout
    assert not list(run.glob("*.log"))
    # a resume continues in the original directory and leaves no new one
    again = subprocess.run([sys.executable, "-m", "hrc_torchrl.train", *tiny, "train.episodes=32",
                            f"resume={run}"], cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert list((tmp_path / "outputs/train/high_variance").iterdir()) == [run]
    assert f"run directory: {run}" in again.stdout


# ----------------------------------------------------------------------------- resume
def test_interrupted_run_resumes_and_ends_where_uninterrupted_would(tmp_path, monkeypatch):
    full = train(tiny_cfg("train.episodes=96"), tmp_path / "full")

    import hrc_torchrl.learn.validator as validator

    real_eval = validator.greedy_episodes
    calls = {"n": 0}

    def interrupt_on_second_eval(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_eval(*a, **kw)

    monkeypatch.setattr(validator, "greedy_episodes", interrupt_on_second_eval)
    with pytest.raises(SystemExit):
        train(tiny_cfg("train.episodes=96"), tmp_path / "cut")
    monkeypatch.setattr(validator, "greedy_episodes", real_eval)
    ckpt = read_checkpoint(tmp_path / "cut")
    stopped_at = ckpt["counters"]["frames"]
    assert 0 < stopped_at < full["frames"]
    assert not (tmp_path / "cut/checkpoints/final.pt").exists()

    resumed = train(tiny_cfg("train.episodes=96", f"resume={tmp_path / 'cut'}"),
                    tmp_path / "elsewhere")
    assert resumed["train_episodes"] == full["train_episodes"]
    assert resumed["frames"] >= full["frames"]
    assert resumed["updates"] > ckpt["counters"]["updates"]
    assert (tmp_path / "cut/checkpoints/final.pt").is_file()
    rows = read_rows(tmp_path / "cut/metrics.csv")
    frames = [int(r["frames"]) for r in rows]
    assert frames == sorted(set(frames)), "metrics rows duplicated or out of order after resume"
    assert frames[-1] == resumed["frames"]


# ----------------------------------------------------------------------------- weight averaging
VALIDATION_FOLDERS = 16  # TINY's train.eval_episodes (the final evaluation uses 32)


def _record_greedy_evals(monkeypatch) -> list[tuple[int, dict]]:
    """Every greedy validation during training (not the final evaluation): (id of the network,
    a copy of its weights)."""
    import hrc_torchrl.learn.validator as validator

    real_eval, calls = validator.greedy_episodes, []

    def recording(actor, env, times, **kw):
        if times.shape[0] == VALIDATION_FOLDERS:
            calls.append((id(actor), {k: v.clone() for k, v in actor.state_dict().items()}))
        return real_eval(actor, env, times, **kw)

    monkeypatch.setattr(validator, "greedy_episodes", recording)
    return calls


def test_weight_average_is_the_mean_of_the_online_weights_at_each_validation(tmp_path,
                                                                            monkeypatch):
    calls = _record_greedy_evals(monkeypatch)
    s = train(tiny_cfg("train.episodes=96", "train.weight_average_from=0.5"), tmp_path)
    online_id = calls[0][0]
    online = [w for i, w in calls if i == online_id]  # one per validation row
    rows = [r for r in read_rows(tmp_path / "metrics.csv") if r["eval_total_time_mean"]]
    assert len(online) == len(rows)
    folded = [k for k, r in enumerate(rows) if r["eval_avg_total_time_mean"]]
    # folding starts at the first validation at or after half the training episodes
    assert folded == [k for k, r in enumerate(rows) if int(r["episodes"]) >= 48]
    assert len(folded) >= 2 and s["weight_average_snapshots"] == len(folded)
    averaged = read_checkpoint(tmp_path / "checkpoints/averaged.pt")["actor"]
    final = read_checkpoint(tmp_path / "checkpoints/final.pt")["actor"]
    for key, value in averaged.items():
        if value.is_floating_point():
            expected = torch.stack([online[k][key] for k in folded]).mean(0)
            torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-6)
    assert any(not torch.equal(averaged[k], final[k]) for k in averaged)
    # the average is evaluated as a policy of its own (a second network, never trained)
    assert sum(i != online_id for i, _ in calls) == len(folded)
    # and averaging does not change the training run: the same online network without it
    train(tiny_cfg("train.episodes=96"), tmp_path / "plain")
    plain = read_checkpoint(tmp_path / "plain/checkpoints/final.pt")["actor"]
    assert all(torch.equal(plain[k], final[k]) for k in final)


def test_weight_average_becomes_best_pt_when_it_validates_best(tmp_path, monkeypatch):
    import hrc_torchrl.learn.validator as validator
    from hrc_torchrl.learn.checkpoint import load_policy

    real_eval, online, averages = validator.greedy_episodes, {}, []
    onlines = []  # the online weights at each validation, up to best.pt's

    def average_always_wins(actor, env, times, **kw):
        out = real_eval(actor, env, times, **kw)
        if times.shape[0] != VALIDATION_FOLDERS:  # the final evaluation (of best.pt)
            return out
        online.setdefault("id", id(actor))  # the first evaluation (frame 0) is the online network
        weights = {k: v.clone() for k, v in actor.state_dict().items()}
        if id(actor) == online["id"]:
            if len(averages) < 2:
                onlines.append(weights)
            return out
        averages.append(weights)
        # from the second fold on, when the mean of two snapshots differs from the online weights
        if len(averages) >= 2:
            out = out.clone()
            out["episode_return"].fill_(1e9)
        return out

    monkeypatch.setattr(validator, "greedy_episodes", average_always_wins)
    s = train(tiny_cfg("train.episodes=96", "train.weight_average_from=0.5"), tmp_path)
    assert s["best_is_weight_average"] is True
    assert s["checkpoint"] == str(tmp_path / "checkpoints/best.pt")  # what evaluate uses
    best = read_checkpoint(tmp_path / "checkpoints/best.pt")
    averaged = read_checkpoint(tmp_path / "checkpoints/averaged.pt")
    # ties go to the earlier snapshot, so best.pt is the average at its second fold...
    assert best["weight_average"]["n_averaged"] == 2
    assert best["counters"]["best_frames"] == s["best_checkpoint_frames"]
    # ... holds that average's weights as its policy (not the online ones of that moment), and
    # loads like any greedy checkpoint
    assert all(torch.equal(best["actor"][k], averages[1][k]) for k in averages[1])
    assert any(not torch.equal(best["actor"][k], onlines[-1][k]) for k in averages[1])
    loaded, _ = load_policy(tmp_path / "checkpoints/best.pt")
    assert all(torch.equal(v, averages[1][k]) for k, v in loaded.state_dict().items())
    assert averaged["weight_average"]["n_averaged"] == s["weight_average_snapshots"] >= 2
    assert all(torch.equal(averaged["actor"][k], averages[-1][k]) for k in averages[-1])


def test_interrupted_weight_average_resumes_with_its_snapshots(tmp_path, monkeypatch):
    import hrc_torchrl.learn.validator as validator

    cfg = ("train.episodes=96", "train.weight_average_from=0.5")
    real_eval, calls = validator.greedy_episodes, {"n": 0}

    def interrupt_late(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 9:  # after two folds: 0, 256, 512, 768, 1024 (+avg), 1280 (+avg), ...
            raise KeyboardInterrupt
        return real_eval(*a, **kw)

    monkeypatch.setattr(validator, "greedy_episodes", interrupt_late)
    with pytest.raises(SystemExit):
        train(tiny_cfg(*cfg), tmp_path / "cut")
    monkeypatch.setattr(validator, "greedy_episodes", real_eval)
    cut = read_checkpoint(tmp_path / "cut")
    assert cut["weight_average"] is not None and cut["weight_average"]["n_averaged"] >= 1
    resumed = train(tiny_cfg(*cfg, f"resume={tmp_path / 'cut'}"), tmp_path / "elsewhere")
    rows = [r for r in read_rows(tmp_path / "cut/metrics.csv") if r["eval_avg_total_time_mean"]]
    # the resumed run went on with the saved average: every fold of both parts counts
    assert resumed["weight_average_snapshots"] == len(rows) > cut["weight_average"]["n_averaged"]


def test_resumed_run_appends_under_its_files_header(tmp_path):
    from hrc_torchrl.run_logger import METRIC_COLUMNS, RunLogger

    old_columns = [c for c in METRIC_COLUMNS if c != "eval_rests_mean"]  # an older file
    (tmp_path / "metrics.csv").write_text(",".join(old_columns) + "\n" + "1" + "," * (
        len(old_columns) - 1) + "\n")
    log = RunLogger(tmp_path, {"backend": "none"}, {}, "r", resume=True, average_columns=True)
    log.log({"frames": 2, "eval_total_time_mean": 6.1, "eval_avg_total_time_mean": 6.0,
             "eval_rests_mean": 0.0})
    log.close()
    rows = read_rows(tmp_path / "metrics.csv")
    assert list(rows[0]) == old_columns and [r["frames"] for r in rows] == ["1", "2"]
    assert rows[1]["eval_total_time_mean"] == "6.1"


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("override, match", [
    ("optim.lr=0", "optim.lr"),
    ("optim.lr=-1e-3", "optim.lr"),
    ("buffer.batch_size=0", "buffer.batch_size"),
    ("env.num_envs=0", "env.num_envs"),
    ("collector.frames_per_batch=60", "multiple of env.num_envs"),
    ("loss.tau=2", "loss.tau"),
    ("train.eval_seed=0", "disjoint"),
    ("scenario=stress scenario.stress.eta=1.5", "eta"),
    ("scenario=stress scenario.stress.rate=0", "rate"),
    ("network.prior=makespan", r"env.obs_mode in \['planning', 'adaptive', 'hedged'\]"),
    ("network.prior=learned", "network.prior"),
    ("network.dueling=maybe", "network.dueling"),
    ("env.obs_mode=planning network.prior=makespan network.tie_break=-1", "network.tie_break"),
    ("train.weight_average_from=1.0", "train.weight_average_from"),
    ("train.weight_average_from=-0.1", "train.weight_average_from"),
    ("train.weight_average_from=half", "train.weight_average_from"),
    ("train.weight_average_from=0.5 train.eval_every_frames=0", "train.eval_every_frames > 0"),
])
def test_bad_config_fails_before_training(tmp_path, override, match):
    with pytest.raises(ConfigError, match=match):
        train(tiny_cfg(*override.split()), tmp_path)
    assert not (tmp_path / "checkpoints" / "last.pt").exists()


def test_unknown_scenario_or_reward_is_a_clear_error():
    with pytest.raises(ConfigError, match="unknown scenario"):
        compose_config(["scenario=nope"])
    with pytest.raises(ConfigError, match="unknown reward"):
        compose_config(["reward=nope"])


def test_resume_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        train(tiny_cfg(f"resume={tmp_path / 'missing.pt'}"), tmp_path)
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(b"PK\x03\x04 not really a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable"):
        train(tiny_cfg(f"resume={bad}"), tmp_path)
    run = tmp_path / "run"
    train(tiny_cfg("train.episodes=16"), run)
    before = (run / "checkpoints/last.pt").read_bytes()
    with pytest.raises(ConfigError, match="obs_mode"):
        train(tiny_cfg("env.obs_mode=extended", f"resume={run}"), tmp_path / "x")
    with pytest.raises(ConfigError, match="scenario.name"):
        train(tiny_cfg("scenario=bimodal", f"resume={run}"), tmp_path / "y")
    with pytest.raises(ConfigError, match="weight_average_from"):
        train(tiny_cfg("train.weight_average_from=0.5", f"resume={run}"), tmp_path / "z")
    assert (run / "checkpoints/last.pt").read_bytes() == before, "a refused resume wrote files"


def test_non_finite_loss_stops_with_frame_and_saves(tmp_path, monkeypatch):
    from hrc_torchrl.learn.dqn import FusedDoubleDQNLoss

    real_forward = FusedDoubleDQNLoss.forward

    def nan_forward(self, td):
        out = real_forward(self, td)
        out.set("loss", out["loss"] * float("nan"))
        return out

    monkeypatch.setattr(FusedDoubleDQNLoss, "forward", nan_forward)
    with pytest.raises(FloatingPointError, match="at frame"):
        train(tiny_cfg(), tmp_path)
    ckpt = read_checkpoint(tmp_path)
    assert all(torch.isfinite(v).all() for v in ckpt["actor"].values())
