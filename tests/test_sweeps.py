"""Real Hydra multiruns of ``python -m hrc_torchrl.train -m`` with the project's launcher and
sweeper configs (``conf/hydra/``): joblib, submitit's local executor, and Optuna, whose trials
run in one process, each with its own offline W&B run. Each job trains for a few hundred frames."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from hrc_torchrl import compare

pytestmark = pytest.mark.slow  # long end-to-end runs (pyproject.toml's markers)

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "train.episodes=32", "env.num_envs=8", "collector.frames_per_batch=64",
    "collector.init_random_frames=64", "buffer.batch_size=32", "train.eval_every_frames=0",
    "train.final_eval_episodes=16", "train.eval_episodes=8", "train.num_threads=1",
]  # train.progress_bar stays `auto`: no bar in a multirun


def multirun(sweep_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "WANDB_API_KEY"}
    env.update(WANDB_MODE="offline", WANDB_SILENT="true", OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    proc = subprocess.run(
        [sys.executable, "-m", "hrc_torchrl.train", "-m", *TINY, *overrides,
         f"hydra.sweep.dir={sweep_dir}"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-4000:])
    return proc


def check_job(job_dir: Path, seed: int) -> dict:
    """The outputs of one training job; returns its eval_summary.json."""
    assert OmegaConf.load(job_dir / "config.yaml").seed == seed
    with open(job_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and int(rows[-1]["episodes"]) >= 32
    assert (job_dir / "checkpoints" / "final.pt").stat().st_size > 0
    summary = json.loads((job_dir / "eval_summary.json").read_text())
    assert summary["seed"] == seed and summary["episodes_evaluated"] == 16
    # no validation (train.eval_every_frames=0), so no best.pt: the final policy is evaluated
    assert summary["checkpoint"] == str(job_dir / "checkpoints" / "final.pt")
    assert summary["assembly"]["name"] == "folder" and (job_dir / "assembly.yaml").is_file()
    assert not list(job_dir.glob("*.log")), "an empty Hydra job log"
    return summary


def test_joblib_launcher_runs_two_seeds(tmp_path: Path) -> None:
    proc = multirun(tmp_path, "hydra/launcher=local_parallel", "logger=none", "seed=0,1")
    assert "Joblib.Parallel(n_jobs=2" in proc.stdout + proc.stderr
    assert "ep/s" not in proc.stderr, "progress bars of parallel jobs"
    assert "\x1b[" not in proc.stdout, "ANSI escapes (torchrl's INFO log lines)"
    for seed in (0, 1):
        check_job(tmp_path / f"{seed}-high_variance-folder-s{seed}", seed)
    # the multirun directory is what the cross-seed comparison reads
    rows = compare.compare(compare.load_records([tmp_path]))
    assert [(r.scheduler, r.source, r.runs, r.seeds) for r in rows] == \
        [("rl", "train", 2, ["s0", "s1"])]


def test_submitit_local_launcher_runs_two_seeds(tmp_path: Path) -> None:
    proc = multirun(tmp_path, "hydra/launcher=submitit_local_jobs", "logger=none", "seed=0,1")
    assert "Submitit 'local' sweep output dir" in proc.stdout + proc.stderr
    for seed in (0, 1):
        check_job(tmp_path / f"{seed}-high_variance-folder-s{seed}", seed)
    # one submitit job (own process, own folder) per Hydra job, each with a result
    results = list((tmp_path / ".submitit").glob("*/*_result.pkl"))
    assert len(results) == 2


def check_wandb_run(job_dir: Path, seed: int) -> str:
    """The job's one offline W&B run, named after its seed and holding its final metrics;
    returns the run's id."""
    runs = list((job_dir / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, runs
    record = b"".join(p.read_bytes() for p in runs[0].glob("run-*.wandb"))
    assert f"high_variance-ddqn-s{seed}-".encode() in record  # the run name carries the seed
    assert b"eval_total_time_mean" in record
    return runs[0].name.rsplit("-", 1)[-1]


def test_optuna_sweeper_reports_best_value_with_one_wandb_run_per_trial(tmp_path: Path) -> None:
    """Optuna's trials run one after the other in one process (the basic launcher): each gets
    its own offline W&B run."""
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper",
                        reason="hydra-optuna-sweeper is not installed")
    proc = multirun(tmp_path, "hydra/sweeper=optuna_ddqn", "hydra.sweeper.n_trials=2",
                    "logger=wandb")
    best = yaml.safe_load((tmp_path / "optimization_results.yaml").read_text())
    trials = sorted(tmp_path.glob("[0-9]*-high_variance-folder-s0"))
    assert len(trials) == 2
    values = [check_job(t, 0)["eval_total_time_mean"] for t in trials]
    # the objective is train.main's return value: the final greedy mean total time (minimised)
    assert best["best_value"] == pytest.approx(min(values))
    assert set(best["best_params"]) == {"optim.lr", "loss.tau", "network.num_cells",
                                        "optim.updates_per_frame"}
    assert re.search(r"Best value: [0-9.]+", proc.stdout + proc.stderr)
    lrs = {OmegaConf.load(t / "config.yaml").optim.lr for t in trials}
    assert len(lrs) == 2 and all(1e-4 <= lr <= 3e-3 for lr in lrs)
    assert len({check_wandb_run(t, 0) for t in trials}) == 2
