"""Seed ensembles of trained Q-networks: ``checkpoint=[run_a,run_b]`` in evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tiny_runs import SIX_TASKS
from torch import nn

from hrc_torchrl.compare import _checkpoint_seed, _records_from_results
from hrc_torchrl.config import compose_config, make_env
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluate import evaluate
from hrc_torchrl.evaluation.policies import load_checkpoint_policy
from hrc_torchrl.evaluation.settings import EvalSettings, checkpoint_paths, eval_problem, validate
from hrc_torchrl.learn.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    load_ensemble_policy,
    load_policy,
    read_checkpoint,
)
from hrc_torchrl.learn.dqn import MeanQNet, make_ensemble_actor
from hrc_torchrl.train import train
from tests.test_schedulers import tiny_policy
from tests.test_train import tiny_cfg

pytestmark = pytest.mark.slow  # long end-to-end runs (pyproject.toml's markers)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two tiny trained runs that differ only in the seed, and a copy of the first whose config
    says another reward (so its Q is on another scale)."""
    out = {}
    for seed in (0, 1):
        run = tmp_path_factory.mktemp(f"run{seed}")
        train(tiny_cfg(f"seed={seed}"), run)
        out[f"s{seed}"] = run
    ckpt = read_checkpoint(out["s0"], prefer=("best.pt",))
    ckpt["config"]["reward"]["kind"] = "task_duration"
    other = tmp_path_factory.mktemp("other") / "best.pt"
    atomic_torch_save(ckpt, other)
    out["other_reward"] = other
    return out


def _obs(num_envs: int = 64, seed: int = 5):
    env = make_env("high_variance", num_envs=num_envs, seed=seed)
    return env, env.reset()


def test_ensemble_acts_on_the_masked_argmax_of_the_mean_q() -> None:
    env, td = _obs()
    members = [tiny_policy(env.obs_dim, env.A, seed=s) for s in (0, 1, 2)]
    actor = make_ensemble_actor(members, env.action_spec_unbatched)
    mask = torch.rand(td["action_mask"].shape, generator=torch.Generator().manual_seed(0)) < 0.5
    mask[:, 0] = True
    td["action_mask"] = mask
    with torch.no_grad():
        qs = torch.stack([m.module[0](td.clone())["action_value"] for m in members])
        out = actor(td.clone())
    mean = qs.mean(0)
    # QValueModule writes the masked values: the mean where valid, the dtype's minimum elsewhere
    torch.testing.assert_close(out["action_value"][mask], mean[mask])
    assert (out["action_value"][~mask] < -1e30).all()
    expected = mean.masked_fill(~mask, float("-inf")).argmax(-1)
    assert torch.equal(out["action"], expected)
    # the ensemble is not just one of its members on these states
    single = [q.masked_fill(~mask, float("-inf")).argmax(-1) for q in qs]
    assert any(not torch.equal(expected, s) for s in single)


def test_mean_q_net_needs_a_member() -> None:
    with pytest.raises(ValueError, match="at least one"):
        MeanQNet([])
    net = MeanQNet([nn.Linear(3, 2)])
    x = torch.randn(4, 3)
    torch.testing.assert_close(net(x), net.nets[0](x))


def test_ensemble_of_trained_checkpoints(runs) -> None:
    single, _ = load_policy(runs["s0"])
    twice, cfgs = load_ensemble_policy([runs["s0"], runs["s0"]])
    pair, _ = load_ensemble_policy([runs["s0"], runs["s1"]])
    other, _ = load_policy(runs["s1"])
    assert [c.seed for c in cfgs] == [0, 0]
    _, td = _obs()
    with torch.no_grad():
        q0 = single(td.clone())["action_value"]
        q1 = other(td.clone())["action_value"]
        torch.testing.assert_close(twice(td.clone())["action_value"], q0)
        assert torch.equal(twice(td.clone())["action"], single(td.clone())["action"])
        valid = td["action_mask"]
        torch.testing.assert_close(pair(td.clone())["action_value"][valid], ((q0 + q1) / 2)[valid])


def test_ensemble_members_must_share_the_q_scale(runs) -> None:
    with pytest.raises(CheckpointError, match=r"reward\.kind='task_duration'.*'elapsed'"):
        load_ensemble_policy([runs["s0"], runs["other_reward"]])
    with pytest.raises(CheckpointError, match="at least one checkpoint"):
        load_ensemble_policy([])


def test_evaluate_with_an_ensemble_checkpoint_list(runs, tmp_path) -> None:
    cfg = compose_config(["episodes=16", "logger=none", "schedulers=[dispatch,rl]",
                          "paired_with=[dispatch]",
                          f"checkpoint=[{runs['s0']},{runs['s1']}]"], config_name="evaluate")
    assert checkpoint_paths(cfg) == [str(runs["s0"]), str(runs["s1"])]
    validate(cfg)
    lines: list[str] = []
    settings = EvalSettings.from_cfg(cfg)
    loaded = load_checkpoint_policy(settings, eval_problem(cfg, settings), log=lines.append)
    policy, obs_mode = loaded.module, loaded.obs_mode
    assert isinstance(policy.module[0].module, MeanQNet) and len(policy.module[0].module.nets) == 2
    assert loaded.files == tuple(str((r / "checkpoints" / "best.pt").resolve())
                                 for r in (runs["s0"], runs["s1"]))
    assert any("mean Q of 2 checkpoints" in line for line in lines)
    evaluate(cfg, tmp_path, policy=policy, policy_obs_mode=obs_mode, log=lambda s: None)
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["meta"]["checkpoint"] == [str(runs["s0"]), str(runs["s1"])]
    assert res["meta"]["schedulers"] == ["dispatch", "rl"]
    assert set(res["stats"]["rl"]["vs_dispatch"]) >= {"mean", "ci_low", "ci_high"}
    # compare labels the ensemble by its members' training seeds
    rl = [r for r in _records_from_results(tmp_path / "results.json") if r.scheduler == "rl"]
    assert [r.seed for r in rl] == ["e10000,ensemble s0+s1"]
    assert _checkpoint_seed([str(runs["s1"])]) == _checkpoint_seed(str(runs["s1"])) == "s1"


def test_checkpoint_list_errors(runs, tmp_path) -> None:
    def cfg(value: str):
        return compose_config(["episodes=4", f"checkpoint={value}"], config_name="evaluate")

    with pytest.raises(ConfigError, match="non-empty list"):
        validate(cfg("[]"))
    with pytest.raises(ConfigError, match="not found: '/nonexistent/b.pt'"):
        validate(cfg(f"[{runs['s0']},/nonexistent/b.pt]"))
    with pytest.raises(ConfigError, match=r"reward\.kind"):
        evaluate(cfg(f"[{runs['s0']},{runs['other_reward']}]"), tmp_path, log=lambda s: None)
    assert not (tmp_path / "results.json").exists()


# ---- a checkpoint carries what it was trained on ------------------------------------------------
REPO = Path(__file__).resolve().parents[1]



def _cli(run_dir: Path, *overrides: str):
    """``python -m hrc_torchrl.evaluate logger=none episodes=4 <overrides>`` into ``run_dir``."""
    return _cli_batch((run_dir, list(overrides)))[0]


def _cli_batch(*runs: tuple[Path, list[str]]):
    """``_cli(run_dir, *overrides)`` for each ``(run_dir, overrides)`` of ``runs``, in one
    interpreter (tests/cli_batch.py)."""
    import os

    from cli_batch import run_cli_batch

    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    return run_cli_batch("hrc_torchrl.evaluate",
                         [["logger=none", "episodes=4", *o, f"hydra.run.dir={d}"]
                          for d, o in runs], cwd=REPO, env=env)


def _refused(proc, run_dir: Path) -> str:
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-2000:]
    assert not run_dir.exists(), sorted(p.name for p in run_dir.rglob("*"))  # nothing written
    return lines[0]


def test_checkpoint_of_another_assembly_or_obs_mode_is_refused_at_start_up(runs, tmp_path):
    six = tmp_path / "six.yaml"
    six.write_text(SIX_TASKS)
    from hrc_torchrl.problem.assembly import load_assembly

    folder, other = load_assembly("folder").identity, load_assembly(str(six)).identity
    # a checkpoint whose own entries name another assembly than its config's
    ckpt = read_checkpoint(runs["s0"], prefer=("best.pt",))
    ckpt["assembly"] = load_assembly(str(six)).to_dict()
    ckpt["assembly_identity"], ckpt["scenario"] = other, "high_variance"
    tagged = tmp_path / "tagged" / "best.pt"
    atomic_torch_save(ckpt, tagged)
    dirs = [tmp_path / k for k in "abc"]
    a, b, c = _cli_batch((dirs[0], [f"checkpoint={runs['s0']}", f"assembly={six}"]),
                         (dirs[1], [f"checkpoint={tagged}"]),
                         (dirs[2], [f"checkpoint={runs['s0']}", "env.obs_mode=extended"]))
    # the run's checkpoints predate the assembly entries: the assembly comes from its config
    line = _refused(a, dirs[0])
    assert f"trained on assembly 'folder' (hash {folder['hash']}, 20 tasks)" in line
    assert f"uses 'six' (hash {other['hash']}, 6 tasks); pass assembly=folder" in line
    # the checkpoint's own entries win over its config
    line = _refused(b, dirs[1])
    assert f"trained on assembly 'six' (hash {other['hash']}, 6 tasks)" in line
    assert f"this evaluation uses 'folder' (hash {folder['hash']}" in line
    # env.obs_mode must be the checkpoint's (rl runs with it)
    line = _refused(c, dirs[2])
    assert "env.obs_mode=extended but checkpoint" in line and "obs_mode=paper" in line


def test_unreadable_checkpoint_is_one_line_naming_the_path_once(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    line = _refused(_cli(tmp_path / "run", f"checkpoint={bad}"), tmp_path / "run")
    assert line.count(str(bad)) == 1 and "unreadable" in line
    assert "http" not in line and "torch.load" not in line


def test_results_record_the_checkpoint_files_and_obs_mode(runs, tmp_path) -> None:
    cfg = compose_config(["episodes=8", "logger=none", "output.figures=false",
                          "schedulers=[static,rl]", "bootstrap.resamples=100",
                          f"checkpoint={runs['s0']}"], config_name="evaluate")
    lines: list[str] = []
    res = evaluate(cfg, tmp_path, log=lines.append)
    best = str((runs["s0"] / "checkpoints" / "best.pt").resolve())
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["checkpoint_files"] == res["meta"]["checkpoint_files"] == [best]
    assert meta["checkpoint"] == str(runs["s0"]) and meta["rl_obs_mode"] == "paper"
    assert res["stats"]["rl"]["obs_mode"] == "paper"
    assert any(best in line and "obs_mode=paper" in line for line in lines)


def test_custom_assembly_checkpoint_evaluates_with_its_assembly_only(tmp_path) -> None:
    """A policy trained on a 6-task assembly: refused without that assembly (was a late
    'mat1 and mat2 shapes cannot be multiplied' crash), evaluated with it."""
    six = tmp_path / "six.yaml"
    six.write_text(SIX_TASKS)
    run = tmp_path / "train_six"
    train(tiny_cfg(f"assembly={six}", "train.episodes=32"), run)
    line = _refused(_cli(tmp_path / "refused", f"checkpoint={run}"), tmp_path / "refused")
    assert "trained on assembly 'six'" in line and f"pass assembly={six}" in line
    cfg = compose_config(["episodes=6", "logger=none", "output.figures=false",
                          "schedulers=[static,rl]", "bootstrap.resamples=50",
                          f"assembly={six}", f"checkpoint={run}"], config_name="evaluate")
    res = evaluate(cfg, tmp_path / "eval", log=lambda s: None)
    assert res["meta"]["assembly"]["name"] == "six" and res["meta"]["assembly"]["num_tasks"] == 6
    assert res["stats"]["rl"]["total_time"]["n"] == 6


def test_extended_checkpoint_runs_rl_in_its_obs_mode(tmp_path) -> None:
    """rl's env takes the checkpoint's layout (recorded in results.json and config.yaml); asking
    for another one is refused before anything is written."""
    from omegaconf import OmegaConf

    run = tmp_path / "train_ext"
    train(tiny_cfg("env.obs_mode=extended", "train.episodes=32"), run)
    cfg = compose_config(["episodes=6", "logger=none", "output.figures=false",
                          "schedulers=[static,rl]", "bootstrap.resamples=50",
                          f"checkpoint={run}"], config_name="evaluate")
    res = evaluate(cfg, tmp_path / "eval", log=lambda s: None)
    assert res["meta"]["rl_obs_mode"] == "extended" == res["stats"]["rl"]["obs_mode"]
    assert OmegaConf.load(tmp_path / "eval" / "config.yaml").env.obs_mode == "extended"
    line = _refused(_cli(tmp_path / "refused", f"checkpoint={run}", "env.obs_mode=paper"),
                    tmp_path / "refused")
    assert "env.obs_mode=paper but checkpoint" in line and "obs_mode=extended" in line


def test_waiting_checkpoint_is_evaluated_with_waiting_only(runs, tmp_path) -> None:
    """A policy trained with the wait action is refused where waiting is off (it would run with
    its wait masked), and a paper-MDP policy where waiting is on; one line, nothing written."""
    run = tmp_path / "train_wait"
    train(tiny_cfg("env.waiting=true", "train.episodes=32"), run)
    a, b = _cli_batch((tmp_path / "a", [f"checkpoint={runs['s0']}", "env.waiting=true"]),
                      (tmp_path / "b", [f"checkpoint={run}"]))
    line = _refused(a, tmp_path / "a")
    assert "was trained with env.waiting=false" in line and "pass env.waiting=false" in line
    line = _refused(b, tmp_path / "b")
    assert "was trained with env.waiting=true" in line and "pass env.waiting=true" in line
    cfg = compose_config(["episodes=6", "logger=none", "output.figures=false",
                          "schedulers=[static,rl]", "bootstrap.resamples=50", "env.waiting=true",
                          f"checkpoint={run}"], config_name="evaluate")
    res = evaluate(cfg, tmp_path / "eval", log=lambda s: None)
    assert res["stats"]["rl"]["total_time"]["n"] == 6
