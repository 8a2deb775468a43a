"""Faults: the real CLIs killed with SIGKILL at random (seeded) moments lose nothing.

- ``python -m hrc_torchrl.train`` is killed several times and resumed with ``resume=<run dir>``
  each time; at every kill ``last.pt`` is loadable, and the finished run reaches the episode
  target of an uninterrupted run with ``final.pt`` written and a ``metrics.csv`` that has every
  row once, in order, with the rows from before each checkpoint kept byte-for-byte. A kill
  before the first checkpoint makes ``resume`` fail clearly and a fresh start works; SIGTERM
  saves ``last.pt`` and exits 130; a torn metrics row or an already-finished checkpoint does
  not break the resume.
- ``python -m hrc_torchrl.evaluate`` killed at random moments, and killed in the middle of
  writing ``results.json`` (deterministically, through the real pipeline), never leaves a
  half-written results file: it is absent, the previous complete one, or the new complete one.
  (``tests/test_evaluation.py::test_killed_write_never_leaves_half_file`` covers
  ``atomic_write`` alone; this goes through ``evaluate``.)
"""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from hrc_torchrl.config import compose_config
from hrc_torchrl.learn.checkpoint import CheckpointError, read_checkpoint
from hrc_torchrl.train import train

pytestmark = pytest.mark.slow  # long end-to-end runs (pyproject.toml's markers)

# tiny training (tests/test_train.py's TINY, longer, with a small replay buffer so that the
# frequent checkpoints stay small): 200 episodes = 4096 frames, a checkpoint every 256 frames
FAULT_TINY = [
    "train.episodes=200", "env.num_envs=8", "collector.frames_per_batch=64",
    "collector.init_random_frames=128", "buffer.batch_size=32", "buffer.size=2000",
    "optim.updates_per_frame=0.25", "train.eval_every_frames=256", "train.eval_episodes=16",
    "train.final_eval_episodes=16", "train.progress_bar=false", "checkpointing.every_frames=256",
    "logger=none", "train.num_threads=1",
]
EVAL_EVERY = 256
KILLS = 2
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "WANDB_MODE": "disabled"}


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _stat(path: Path):
    try:
        st = path.stat()
        return st.st_ino, st.st_mtime_ns, st.st_size
    except FileNotFoundError:
        return None


def _start(args: list[str], log: Path) -> subprocess.Popen:
    out = open(log, "w")
    try:
        return subprocess.Popen([sys.executable, "-m", *args], stdout=out,
                                stderr=subprocess.STDOUT, env=ENV, cwd=log.parent)
    finally:
        out.close()


def _kill_after_start(proc: subprocess.Popen, watch: Path, delay: float,
                      timeout: float = 60.0) -> bool:
    """Wait until ``proc`` has (re)opened ``watch`` (the run logger exists: training is about to
    start), then SIGKILL it after ``delay`` s. False if it finished first."""
    before = _stat(watch)
    t0 = time.monotonic()
    while _stat(watch) == before and proc.poll() is None:
        assert time.monotonic() - t0 < timeout, "training did not start"
        time.sleep(0.02)
    t1 = time.monotonic()
    while time.monotonic() - t1 < delay and proc.poll() is None:
        time.sleep(0.01)
    if proc.poll() is not None:
        return False
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    return True


def test_sigkilled_training_resumes_to_the_same_target_and_loses_nothing(tmp_path: Path) -> None:
    reference = train(compose_config(FAULT_TINY), tmp_path / "reference")

    run = tmp_path / "run"
    ckpt_path = run / "checkpoints" / "last.pt"
    rng = random.Random(20240613)
    kept: list[tuple[int, list[dict]]] = []  # (checkpoint frames, metric rows up to them)
    kills = fresh_starts = 0
    for attempt in range(KILLS + 3):
        resume = ckpt_path.exists()
        args = ["hrc_torchrl.train", *FAULT_TINY]
        if resume:
            args += [f"resume={run}", f"hydra.run.dir={tmp_path / f'hydra{attempt}'}"]
        else:
            fresh_starts += 1
            args += [f"hydra.run.dir={run}"]
        log = tmp_path / f"attempt{attempt}.log"
        proc = _start(args, log)
        delay = rng.uniform(0.0, 2.5)
        if kills < KILLS and _kill_after_start(proc, run / "metrics.csv", delay=delay):
            kills += 1
            print(f"attempt {attempt} ({'resume' if resume else 'fresh'}): SIGKILL after "
                  f"{delay:.2f} s; last.pt at frame "
                  f"{read_checkpoint(run)['counters']['frames'] if ckpt_path.exists() else None}")
            if not ckpt_path.exists():
                # killed before the first checkpoint: resuming fails clearly, a fresh start is fine
                with pytest.raises(CheckpointError, match="no checkpoint"):
                    train(compose_config([*FAULT_TINY, f"resume={run}"]), tmp_path / "nowhere")
                assert not (tmp_path / "nowhere").exists()
                continue
            ckpt = read_checkpoint(run)  # never corrupt
            for other in ("best.pt", "final.pt"):
                if (run / "checkpoints" / other).exists():
                    read_checkpoint(run / "checkpoints" / other)
            frames = ckpt["counters"]["frames"]
            rows = [r for r in read_rows(run / "metrics.csv") if int(r["frames"]) <= frames]
            kept.append((frames, rows))
            continue
        assert proc.wait(120) == 0, log.read_text()[-3000:]
        print(f"attempt {attempt} ({'resume' if resume else 'fresh'}): finished")
        break
    else:
        pytest.fail("the run did not finish")
    assert kills == KILLS

    final = read_checkpoint(run / "checkpoints" / "final.pt")
    last = read_checkpoint(run)
    summary = json.loads((run / "eval_summary.json").read_text())
    # the same target as the uninterrupted run; the frames of episodes in flight at each kill
    # are spent again (the env state is not checkpointed), so frames may only be larger
    assert final["counters"]["episodes"] == reference["train_episodes"] == \
        summary["train_episodes"]
    assert final["counters"]["frames"] >= reference["frames"]
    assert last["counters"] == final["counters"]

    rows = read_rows(run / "metrics.csv")
    frames = [int(r["frames"]) for r in rows]
    assert frames == sorted(set(frames)), "metrics rows duplicated or out of order"
    assert frames[-1] == final["counters"]["frames"]
    # a row at every evaluation (frame 0 of the fresh start, every EVAL_EVERY frames, resumed
    # runs included) and at the end: none lost, none repeated
    assert frames == [0, *range(EVAL_EVERY, frames[-1], EVAL_EVERY), frames[-1]]
    by_frames = {int(r["frames"]): r for r in rows}
    for ckpt_frames, before in kept:
        assert before and int(before[-1]["frames"]) == ckpt_frames
        assert [by_frames[int(r["frames"])] for r in before] == before, \
            f"rows up to the checkpoint at frame {ckpt_frames} changed across a resume"
    assert fresh_starts >= 1


def test_kill_before_the_first_checkpoint_then_a_fresh_start(tmp_path: Path) -> None:
    run = tmp_path / "run"
    no_ckpt = [*FAULT_TINY, "checkpointing.every_frames=100000000"]  # no periodic last.pt
    proc = _start(["hrc_torchrl.train", *no_ckpt, f"hydra.run.dir={run}"], tmp_path / "log")
    assert _kill_after_start(proc, run / "metrics.csv", delay=0.5), "finished before the kill"
    assert not (run / "checkpoints" / "last.pt").exists()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(compose_config([*no_ckpt, f"resume={run}"]), tmp_path / "nowhere")
    assert not (tmp_path / "nowhere").exists()
    # starting afresh in the same folder replaces the partial files
    summary = train(compose_config([*FAULT_TINY, "train.episodes=16"]), run)
    frames = [int(r["frames"]) for r in read_rows(run / "metrics.csv")]
    assert frames == sorted(set(frames)) and frames[-1] == summary["frames"]
    read_checkpoint(run / "checkpoints" / "final.pt")


def test_sigterm_saves_last_pt_exits_130_and_resumes(tmp_path: Path) -> None:
    run = tmp_path / "run"
    no_ckpt = [*FAULT_TINY, "checkpointing.every_frames=100000000"]  # only the stop writes one
    log = tmp_path / "log"
    proc = _start(["hrc_torchrl.train", *no_ckpt, f"hydra.run.dir={run}"], log)
    before = _stat(run / "metrics.csv")
    t0 = time.monotonic()
    while _stat(run / "metrics.csv") == before and proc.poll() is None:
        assert time.monotonic() - t0 < 60
        time.sleep(0.02)
    time.sleep(1.0)
    assert proc.poll() is None, "finished before SIGTERM"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 130, log.read_text()[-3000:]
    assert "resume with resume=" in log.read_text()
    ckpt = read_checkpoint(run)
    stopped = ckpt["counters"]["frames"]
    assert 0 < stopped and ckpt["counters"]["episodes"] < 200
    assert not (run / "checkpoints" / "final.pt").exists()
    rows = read_rows(run / "metrics.csv")
    assert int(rows[-1]["frames"]) <= stopped
    summary = train(compose_config([*no_ckpt, f"resume={run}"]), tmp_path / "elsewhere")
    assert summary["train_episodes"] == 200 and summary["frames"] > stopped
    frames = [int(r["frames"]) for r in read_rows(run / "metrics.csv")]
    assert frames == sorted(set(frames)) and frames[-1] == summary["frames"]


def test_resume_of_a_finished_checkpoint_does_not_train_further(tmp_path: Path) -> None:
    """A kill after the final last.pt but before final.pt: resuming must only finish up."""
    run = tmp_path / "run"
    done = train(compose_config(FAULT_TINY + ["train.episodes=32"]), run)
    (run / "checkpoints" / "final.pt").unlink()
    (run / "eval_summary.json").unlink()
    again = train(compose_config(FAULT_TINY + ["train.episodes=32", f"resume={run}"]),
                  tmp_path / "elsewhere")
    assert (run / "checkpoints" / "final.pt").is_file()
    assert again["frames"] == done["frames"], \
        f"{again['frames'] - done['frames']} frames collected after the target was reached"
    assert again["train_episodes"] == done["train_episodes"]
    assert again["updates"] == done["updates"]


@pytest.mark.parametrize("torn", ["4", "abc,1"])
def test_resume_after_a_torn_metrics_row(tmp_path: Path, torn: str) -> None:
    """A crash that tears the last metrics row (power loss, full disk) must not break resume."""
    run = tmp_path / "run"
    train(compose_config(FAULT_TINY + ["train.episodes=16"]), run)
    (run / "checkpoints" / "final.pt").unlink()
    with open(run / "metrics.csv", "a") as f:
        f.write(torn)  # no newline: the row was cut
    summary = train(compose_config(FAULT_TINY + ["train.episodes=32", f"resume={run}"]),
                    tmp_path / "elsewhere")
    frames = [int(float(r["frames"])) for r in read_rows(run / "metrics.csv")]
    assert frames == sorted(set(frames)) and frames[-1] == summary["frames"]


# ---- evaluation -------------------------------------------------------------------------------
EVAL_ARGS = ["hrc_torchrl.evaluate", "scenario=high_variance", "episodes=400",
             "schedulers=[static,dispatch,random]", "scheduler.dispatch.samples=2000", "logger=none"]


def _complete_results(path: Path) -> dict:
    res = json.loads(path.read_text())  # raises on a half-written file
    assert set(res) >= {"meta", "stats"} and set(res["stats"]) == {"static", "dispatch", "random"}
    return res


def test_sigkilled_evaluate_leaves_no_half_written_results(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    t0 = time.monotonic()
    first = subprocess.run([sys.executable, "-m", *EVAL_ARGS, f"hydra.run.dir={out}"],
                           env=ENV, capture_output=True, text=True, timeout=300)
    duration = time.monotonic() - t0
    assert first.returncode == 0, first.stderr[-3000:]
    _complete_results(out / "results.json")
    rng = random.Random(7)
    for k in range(2):
        # into the same folder (the previous results must survive) and into a fresh one
        target = out if k % 2 == 0 else tmp_path / f"fresh{k}"
        proc = subprocess.Popen([sys.executable, "-m", *EVAL_ARGS, f"hydra.run.dir={target}"],
                                env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.6, 1.05) * duration)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        res = target / "results.json"
        if res.exists():
            _complete_results(res)  # the previous one or the new one, complete either way
        else:
            assert target != out, "the previous complete results.json vanished"


def test_evaluate_killed_in_the_middle_of_writing_results(tmp_path: Path) -> None:
    """Deterministic: the real pipeline, SIGKILLed after half of results.json has been written."""
    script = textwrap.dedent("""
        import os, signal, sys
        from hrc_torchrl import files as io
        real = io.atomic_write
        def dying(path, write, **kw):
            if os.path.basename(str(path)) != "results.json":
                return real(path, write, **kw)
            def half(f):
                class Half:
                    def write(self, s):
                        f.write(s[: len(s) // 2]); f.flush(); os.fsync(f.fileno())
                        os.kill(os.getpid(), signal.SIGKILL)
                write(Half())
            return real(path, half, **kw)
        io.atomic_write = dying
        import runpy
        runpy.run_module("hrc_torchrl.evaluate", run_name="__main__", alter_sys=True)
    """)
    out = tmp_path / "eval"
    overrides = [*EVAL_ARGS[1:], "episodes=40", "output.figures=false"]
    args = [*overrides, f"hydra.run.dir={out}"]
    proc = subprocess.run([sys.executable, "-c", script, *args], env=ENV, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert not (out / "results.json").exists()
    assert (out / "episodes.csv").is_file()  # written before results.json, complete
    # with a previous complete results.json in place (the same evaluation, in this process),
    # it survives the killed rewrite
    from hrc_torchrl.evaluate import evaluate

    evaluate(compose_config(overrides, config_name="evaluate"), out, log=lambda s: None)
    before = (out / "results.json").read_bytes()
    proc = subprocess.run([sys.executable, "-c", script, *args], env=ENV, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert (out / "results.json").read_bytes() == before
    _complete_results(out / "results.json")
