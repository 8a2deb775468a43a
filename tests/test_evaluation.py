"""Evaluation statistics (docs/model.md §6), atomic result files and the evaluate entry point."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib import cbook
from omegaconf import OmegaConf
from tiny_runs import SIX_TASKS

from hrc_torchrl import files as eio
from hrc_torchrl.config import compose_config
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation import metrics

pytestmark = pytest.mark.slow  # long end-to-end runs (pyproject.toml's markers)

REPO = Path(__file__).resolve().parents[1]


# ---- statistics -------------------------------------------------------------------------------
def test_cvar_hand_computed() -> None:
    assert metrics.cvar(np.arange(1, 11), 0.9) == pytest.approx(10.0)
    assert metrics.cvar(np.arange(1, 21), 0.9) == pytest.approx(19.5)
    # 15 values: the worst 1.5 observations = 15 and half of 14
    assert metrics.cvar(np.arange(1, 16), 0.9) == pytest.approx((15 + 0.5 * 14) / 1.5)
    assert metrics.cvar([4, 1, 3, 2], 0.5) == pytest.approx(3.5)
    assert metrics.cvar([1, 2, 3], 0.0) == pytest.approx(2.0)  # alpha 0: the mean
    x = np.random.default_rng(0).normal(size=1000)  # 1000 * 0.1 = 100 worst exactly
    assert metrics.cvar(x, 0.9) == pytest.approx(np.sort(x)[-100:].mean())
    with pytest.raises(ValueError):
        metrics.cvar([1.0, 2.0], 1.0)


def test_outliers_hand_computed_and_match_matplotlib() -> None:
    x = [1, 2, 3, 4, 5, 100]  # Q1 2.25, Q3 4.75, IQR 2.5: fences -1.5 and 8.5
    assert metrics.boxplot_outliers(x) == 1
    assert metrics.boxplot_outliers([1, 2, 3, 4, 5]) == 0
    y = np.random.default_rng(1).standard_t(3, size=500)
    fliers = cbook.boxplot_stats(y, whis=1.5)[0]["fliers"]
    assert metrics.boxplot_outliers(y) == len(fliers) > 0


def test_summary_fields() -> None:
    x = np.arange(1, 101, dtype=float)
    s = metrics.summary(x)
    assert s["n"] == 100 and s["mean"] == pytest.approx(50.5)
    assert s["median"] == pytest.approx(50.5)
    assert s["p90"] == pytest.approx(np.percentile(x, 90)) == pytest.approx(90.1)
    assert s["p95"] == pytest.approx(95.05) and s["p99"] == pytest.approx(99.01)
    assert s["max"] == 100 and s["cvar90"] == pytest.approx(95.5) and s["outliers"] == 0
    with pytest.raises(ValueError, match="finite"):
        metrics.summary([1.0, float("nan")])


def test_paired_difference_and_bootstrap() -> None:
    rng = np.random.default_rng(2)
    base = rng.normal(6.0, 0.5, size=400)
    x = base - 0.3 + rng.normal(0, 0.1, size=400)  # the folder effect cancels in the pairs
    d = metrics.paired_difference(x, base, resamples=4000, seed=7)
    assert d["ci_low"] < -0.3 < d["ci_high"]
    assert d["ci_high"] - d["ci_low"] < 0.05  # paired: the CI reflects the 0.1 noise only
    assert d["better_share"] > 0.99
    assert d == metrics.paired_difference(x, base, resamples=4000, seed=7)  # seeded
    # frequentist coverage on a synthetic case with a known mean difference
    covered = 0
    for r in range(100):
        g = np.random.default_rng(100 + r)
        diff = g.exponential(1.0, size=200) - 1.0 + 0.25  # skewed, true mean 0.25
        lo, hi = metrics.bootstrap_mean_ci(diff, resamples=1000, seed=r)
        covered += lo <= 0.25 <= hi
    assert covered >= 88
    with pytest.raises(ValueError, match="same folders"):
        metrics.paired_difference([1.0, 2.0], [1.0])


def test_paired_quantile_difference() -> None:
    rng = np.random.default_rng(3)
    base = rng.normal(6.0, 0.5, size=1000)
    shifted = metrics.paired_quantile_difference(base + 0.2, base, resamples=500, seed=1)
    assert shifted["diff"] == pytest.approx(0.2)  # a constant shift moves every tail by it
    assert shifted["ci_low"] == pytest.approx(0.2) and shifted["ci_high"] == pytest.approx(0.2)
    # only the slowest 10 % of folders get 1 min faster: the p95 drops, the median does not
    slow = base >= np.percentile(base, 90)
    x = np.where(slow, base - 1.0, base)
    d = metrics.paired_quantile_difference(x, base, resamples=2000, seed=1)
    assert d["diff"] == pytest.approx(np.percentile(x, 95) - np.percentile(base, 95))
    assert d["ci_high"] < 0 and d["ci_low"] <= d["diff"] <= d["ci_high"]
    assert metrics.paired_quantile_difference(x, base, q=50, resamples=2000, seed=1)["ci_high"] <= 0
    assert d == metrics.paired_quantile_difference(x, base, resamples=2000, seed=1)  # seeded
    same = metrics.paired_quantile_difference(base, base, resamples=200)
    assert same["diff"] == same["ci_low"] == same["ci_high"] == 0.0
    with pytest.raises(ValueError, match="same folders"):
        metrics.paired_quantile_difference([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="percentile"):
        metrics.paired_quantile_difference([1.0], [1.0], q=101)


def test_clairvoyant_gap_and_profile() -> None:
    g = metrics.clairvoyant_gap([6.0, 7.0], [5.0, 7.0])
    assert g["mean"] == pytest.approx(0.5) and g["pct"] == pytest.approx(10.0)
    assert g["pct_of_means"] == pytest.approx(100 * (6.5 / 6.0 - 1))
    v = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0], [5.0, 50.0]])
    p = metrics.iteration_profile(v)
    assert p["median"] == [3.0, 30.0] and p["q1"] == [2.0, 20.0] and p["iqr"] == [2.0, 20.0]


# ---- atomic writes ----------------------------------------------------------------------------
def test_failed_write_leaves_previous_file(tmp_path: Path) -> None:
    target = tmp_path / "results.json"
    eio.write_json(target, {"a": 1, "nan": float("nan")})
    assert json.loads(target.read_text()) == {"a": 1, "nan": None}

    def half_then_fail(f):
        f.write('{"a": 2, "partial": ')
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        eio.atomic_write(target, half_then_fail)
    assert json.loads(target.read_text()) == {"a": 1, "nan": None}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # temp file removed
    with pytest.raises(TypeError):  # an unserialisable object fails before touching the file
        eio.write_json(target, {"a": object()})
    assert json.loads(target.read_text())["a"] == 1


def test_killed_write_never_leaves_half_file(tmp_path: Path) -> None:
    """SIGKILL in the middle of a write: the target keeps its old, complete content."""
    target = tmp_path / "results.json"
    target.write_text('{"complete": true}\n')
    script = textwrap.dedent(f"""
        import importlib.util, os, signal
        spec = importlib.util.spec_from_file_location("eio", {str(REPO / 'hrc_torchrl/files.py')!r})
        eio = importlib.util.module_from_spec(spec); spec.loader.exec_module(eio)
        def writer(f):
            f.write('{{"complete": fal')
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        eio.atomic_write({str(target)!r}, writer)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == -9
    assert json.loads(target.read_text()) == {"complete": True}
    assert importlib.util.find_spec("hrc_torchrl.files") is not None


# ---- evaluate entry point ---------------------------------------------------------------------
def _eval_cfg(*overrides: str):
    return compose_config(["episodes=40", *overrides], config_name="evaluate")


def test_validate_errors() -> None:
    from hrc_torchrl.evaluation.settings import validate

    with pytest.raises(ConfigError, match="episodes"):
        validate(_eval_cfg("episodes=0"))
    with pytest.raises(ConfigError, match=r"unknown scheduler\(s\) \['fifo'\]"):
        validate(_eval_cfg("schedulers=[static,fifo]"))
    with pytest.raises(ConfigError, match=r"checkpoint: file or run directory not found"):
        validate(_eval_cfg("checkpoint=/nonexistent/policy.pt"))
    assert validate(_eval_cfg("schedulers=[static,static,random]")) == ["static", "random"]
    with pytest.raises(ConfigError, match=r"paired_with: expected a list of scheduler names"):
        validate(_eval_cfg("paired_with=[static,fifo]"))
    # each scheduler's settings live in the scheduler group: errors name the full key
    with pytest.raises(ConfigError, match=r"scheduler\.dispatch\.rule: expected one of \['replan', "
                                          r"'greedy'\], got 'fifo'"):
        validate(_eval_cfg("scheduler.dispatch.rule=fifo"))
    with pytest.raises(ConfigError, match=r"scheduler\.dispatch\.expected_times"):
        validate(_eval_cfg("scheduler.dispatch.expected_times=mean"))
    with pytest.raises(ConfigError, match=r"scheduler\.static_saa\.samples"):
        validate(_eval_cfg("scheduler.static_saa.samples=0"))
    with pytest.raises(ConfigError, match=r"scheduler\.clairvoyant\.time_limit_s"):
        validate(_eval_cfg("scheduler.clairvoyant.time_limit_s=-1"))
    with pytest.raises(ConfigError, match=r"env\.obs_mode: expected one of"):
        validate(_eval_cfg("env.obs_mode=full"))


def test_scheduler_settings_group_keeps_the_defaults() -> None:
    """conf/scheduler/<block>.yaml composed at scheduler.<block>, with the values the flat keys
    had (static_saa.samples=2000, dispatch.rule=replan, ...)."""
    from hrc_torchrl.schedulers.registry import SETTINGS_BLOCKS

    cfg = _eval_cfg()
    assert set(cfg.scheduler) == set(SETTINGS_BLOCKS)
    for block in SETTINGS_BLOCKS:
        assert (REPO / "conf" / "scheduler" / f"{block}.yaml").is_file(), block
        assert block not in cfg, f"{block}: still a top-level key"
    assert OmegaConf.to_container(cfg.scheduler) == {
        "static_saa": {"samples": 2000, "seed": 20000, "max_candidates": 256},
        "dispatch": {"rule": "replan", "expected_times": "model", "samples": 20000,
                     "seed": 25000},
        "rollout": {"samples": 64, "z": 2.0, "seed": 50000, "max_envs": 16384,
                    "max_tries": 128},
        "random": {"seed": 30000},
        "clairvoyant": {"time_limit_s": 10.0}}
    assert _eval_cfg("scheduler.dispatch.rule=greedy").scheduler.dispatch.rule == "greedy"


def test_evaluate_cli_end_to_end(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "hrc_torchrl.evaluate", "scenario=high_variance", "episodes=60",
         "scheduler.static_saa.samples=300", "bootstrap.resamples=500",
         "paired_with=[static,dispatch]",
         f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, cwd=REPO, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| scheduler | mean |" in proc.stdout and "| static |" in proc.stdout
    # the header names scenario and assembly; logging goes to stdout only (no empty log file)
    assert "high_variance on assembly folder (20 tasks, hash " in proc.stdout
    assert not list(tmp_path.glob("*.log"))
    for name in ("results.json", "episodes.csv", "config.yaml", "boxplot_total_time.png",
                 "gantt_static.png", "gantt_dispatch.png", ".hydra/config.yaml"):
        assert (tmp_path / name).is_file(), name
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["meta"]["episodes"] == 60 and res["meta"]["eval_seed"] == 10000
    from hrc_torchrl.problem.assembly import load_assembly

    assert res["meta"]["assembly"] == load_assembly("folder").identity
    assert res["meta"]["checkpoint_files"] == [] and res["meta"]["rl_obs_mode"] is None
    assert set(res["stats"]) == {"static", "static_saa", "dispatch", "dispatch_greedy", "random",
                                 "clairvoyant"}
    assert res["meta"]["skipped"].keys() == {"static_rest", "rl"}
    st = res["stats"]
    assert st["static"]["total_time"]["n"] == 60
    assert "vs_static" in st["dispatch"] and "vs_static" not in st["static"]
    assert st["dispatch"]["vs_clairvoyant"]["below_bound"] == 0
    assert st["clairvoyant"]["not_optimal"] == 0
    with open(tmp_path / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 * 60
    static_rows = [float(r["total_time"]) for r in rows if r["scheduler"] == "static"]
    assert np.mean(static_rows) == pytest.approx(st["static"]["total_time"]["mean"], abs=1e-5)
    # paired_with=[static,dispatch]: a vs_dispatch entry and table column, from the same folders
    by = {n: np.array([float(r["total_time"]) for r in rows if r["scheduler"] == n])
          for n in ("random", "dispatch")}
    d = st["random"]["vs_dispatch"]
    assert d["mean"] == pytest.approx(float((by["random"] - by["dispatch"]).mean()), abs=1e-5)
    assert d["ci_low"] <= d["mean"] <= d["ci_high"] and "vs_dispatch" not in st["dispatch"]
    assert st["dispatch_greedy"]["rule"] == "greedy" and st["dispatch"]["rule"] == "replan"
    assert "Δ vs static [95% CI] | Δ vs dispatch [95% CI]" in proc.stdout
    tail = d["p95"]  # the tails compared on the same folders, in results.json and the table
    assert tail["diff"] == pytest.approx(np.percentile(by["random"], 95)
                                         - np.percentile(by["dispatch"], 95), abs=1e-5)
    assert tail["ci_low"] <= tail["diff"] <= tail["ci_high"]
    assert "Δ p95 vs static [95% CI] | Δ p95 vs dispatch [95% CI]" in proc.stdout
    assert OmegaConf.load(tmp_path / "config.yaml").episodes == 60
    with open(tmp_path / "boxplot_total_time.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_evaluate_stress_with_policy(tmp_path: Path) -> None:
    from torchrl.data import Categorical
    from torchrl.modules import MLP, QValueActor

    from hrc_torchrl.evaluate import evaluate

    torch.manual_seed(0)
    policy = QValueActor(MLP(in_features=75, out_features=21, num_cells=[16]),
                         in_keys=["observation"], spec=Categorical(21),
                         action_mask_key="action_mask")
    cfg = _eval_cfg("scenario=stress", "episodes=24", "scheduler.static_saa.samples=200",
                    "bootstrap.resamples=300", "output.gantt=[static_rest,rl]")
    lines: list[str] = []
    out = evaluate(cfg, tmp_path, policy=policy, policy_obs_mode="extended", log=lines.append)
    st = out["stats"]
    assert list(st) == ["static", "static_rest", "static_saa", "dispatch", "dispatch_greedy",
                        "random", "rl"]
    assert out["meta"]["skipped"] == {"clairvoyant": "clairvoyant is defined for setup 1 (one "
                                                     "folder per episode) only"}
    for name in ("iteration_time.png", "iteration_stress.png", "gantt_rl.png",
                 "gantt_static_rest.png", "results.json", "episodes.csv"):
        assert (tmp_path / name).is_file(), name
    rest = st["static_rest"]
    assert rest["num_rests"]["mean"] > 0 and st["static"]["num_rests"]["max"] == 0
    assert len(rest["iteration_stress"]["median"]) == 15
    assert rest["steps_above_threshold"]["share"] < st["static"]["steps_above_threshold"]["share"]
    # eq. 3 penalises time above the threshold: resting pays off in return
    assert rest["return"]["mean"] > st["static"]["return"]["mean"]
    assert "rests" in out["table"] and "| rl |" in out["table"]
    with open(tmp_path / "episodes.csv") as f:
        header = next(csv.reader(f))
    assert "iter_time_15" in header and "iter_stress_15" in header


def test_dispatch_greedy_is_the_greedy_rule_beside_replanning(tmp_path: Path) -> None:
    """``dispatch_greedy`` is DispatchScheduler(rule="greedy") on the scenario's expected times,
    in the same table as ``dispatch``."""
    from hrc_torchrl.config import problem_from_cfg
    from hrc_torchrl.evaluate import evaluate
    from hrc_torchrl.evaluation.runner import run_scheduler, sample_folders
    from hrc_torchrl.problem.operator_models import expected_durations
    from hrc_torchrl.schedulers import DispatchScheduler

    # bimodal: the model's expected times differ from the nominal ones (task 14 by 0.1 min),
    # which changes the greedy rule's "longest first" order
    cfg = _eval_cfg("scenario=bimodal", "episodes=1000", "output.figures=false",
                    "output.print_table=false", "schedulers=[dispatch,dispatch_greedy]")
    stats = evaluate(cfg, tmp_path, log=lambda s: None)["stats"]
    problem = problem_from_cfg(cfg)
    means = expected_durations(problem.operator_model, samples=int(cfg.scheduler.dispatch.samples),
                               seed=int(cfg.scheduler.dispatch.seed))
    times = sample_folders(problem, 1000, int(cfg.eval_seed))
    ref = run_scheduler(problem, DispatchScheduler(rule="greedy", operator_means=means), times)
    assert stats["dispatch_greedy"]["total_time"]["mean"] == pytest.approx(
        float(ref.total_time.mean()), abs=1e-9)
    assert stats["dispatch_greedy"]["rule"] == "greedy" and stats["dispatch"]["rule"] == "replan"
    assert stats["dispatch"]["total_time"]["mean"] != stats["dispatch_greedy"]["total_time"]["mean"]



def test_results_and_table_name_the_assembly_actually_used(tmp_path: Path) -> None:
    from hrc_torchrl.evaluate import evaluate
    from hrc_torchrl.problem.assembly import load_assembly

    path = tmp_path / "six.yaml"
    path.write_text(SIX_TASKS)
    lines: list[str] = []
    cfg = _eval_cfg(f"assembly={path}", "episodes=8", "logger=none", "output.figures=false",
                    "schedulers=[static,dispatch]", "bootstrap.resamples=100")
    res = evaluate(cfg, tmp_path / "run", log=lines.append)
    ident = load_assembly(str(path)).identity
    assert ident["num_tasks"] == 6 and ident["hash"] != load_assembly("folder").content_hash()
    assert res["meta"]["assembly"] == ident
    assert json.loads((tmp_path / "run" / "results.json").read_text())["meta"]["assembly"] == ident
    header = next(line for line in lines if "folders, eval_seed" in line)
    assert f"high_variance on assembly six (6 tasks, hash {ident['hash']})" in header


REFUSED = [
    ("+scheduler.dispatch.rulez=greedy", "unknown key 'scheduler.dispatch.rulez'"),
    ("+episode=3", "unknown key 'episode'"),
    ("episodes=0", "episodes: expected an integer"),
    ("scheduler.dispatch.rule=fifo", "scheduler.dispatch.rule"),
    ("checkpoint=missing.pt", "checkpoint: file or run directory not found"),
]


@pytest.fixture(scope="module")
def refused_runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """``python -m hrc_torchrl.evaluate logger=none <override>`` for each of ``REFUSED``, in one
    interpreter (tests/cli_batch.py); each run in its own (absent) run directory."""
    from cli_batch import run_cli_batch

    root = tmp_path_factory.mktemp("refused")
    dirs = [root / f"run{k}" for k in range(len(REFUSED))]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    procs = run_cli_batch("hrc_torchrl.evaluate",
                          [["logger=none", o, f"hydra.run.dir={d}"]
                           for (o, _), d in zip(REFUSED, dirs, strict=True)], cwd=root, env=env)
    return {o: (p, d) for (o, _), p, d in zip(REFUSED, procs, dirs, strict=True)}


@pytest.mark.parametrize("override, match", REFUSED)
def test_refused_cli_runs_leave_nothing_behind(refused_runs, override: str, match: str) -> None:
    proc, run = refused_runs[override]
    assert proc.returncode == 2, proc.stderr[-2000:]
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and match in err[0], proc.stderr
    assert not run.exists(), sorted(p.name for p in run.rglob("*"))


def test_scheduler_block_that_is_not_a_mapping_is_one_clear_error() -> None:
    from hrc_torchrl.evaluation.settings import validate

    with pytest.raises(ConfigError, match=r"scheduler\.random: expected a mapping of settings, "
                                          r"got 7"):
        validate(_eval_cfg("scheduler.random=7"))
