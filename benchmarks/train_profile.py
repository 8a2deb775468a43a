"""Where training time goes: a cProfile of one full training run, split by pipeline stage.

    python benchmarks/train_profile.py                       # default high_variance run
    python benchmarks/train_profile.py scenario=stress       # any Hydra override of conf/config.yaml

Prints total wall time and the cumulative time of each stage (collection = env + policy inside the
Collector, replay sampling, loss forward, backward, optimizer step, soft target update, greedy
validation evaluation, checkpoint writes, logging). Stages are measured by the cumulative time of
the functions that implement them, so they may overlap slightly (the report says what is left).
"""

from __future__ import annotations

import cProfile
import pstats
import sys
import tempfile
import time

STAGES = {
    "collection (env + policy)": [("collectors/_single.py", "iterator")],
    "replay sampling": [("replay_buffers/replay_buffers/tensordict.py", "sample")],
    "loss forward (DQNLoss / fused)": [("objectives/dqn.py", "forward"),
                                       ("hrc_torchrl/learn/dqn.py", "forward")],
    "backward": [("torch/_tensor.py", "backward")],
    "optimizer step (+ grad clip)": [("torch/optim/optimizer.py", "wrapper"),
                                     ("torch/nn/utils/clip_grad.py", "clip_grad_norm_")],
    "target update (SoftUpdate)": [("objectives/utils.py", "step"),
                                   ("hrc_torchrl/learn/dqn.py", "step")],
    "replay extend": [("replay_buffers/replay_buffers/tensordict.py", "extend")],
    "validation evaluation": [("hrc_torchrl/learn/validator.py", "__call__")],
    "checkpoint writes": [("hrc_torchrl/learn/checkpoint.py", "atomic_torch_save")],
    "logging (CSV, W&B)": [("hrc_torchrl/run_logger.py", "log")],
    "final evaluation": [("hrc_torchrl/train.py", "final_summary")],
}


def _cumulative(stats: pstats.Stats, file_part: str, func: str) -> float:
    best = 0.0
    for (filename, _line, name), (_cc, _nc, _tt, ct, _callers) in stats.stats.items():
        if name == func and filename.replace("\\", "/").endswith(file_part):
            best = max(best, ct)  # the outermost frame of a recursive or nested call
    return best


def main(argv: list[str]) -> None:
    from hrc_torchrl.config import compose_config
    from hrc_torchrl.train import train

    overrides = ["logger=none", "train.progress_bar=false", *argv]
    cfg = compose_config(overrides)
    prof = cProfile.Profile()
    with tempfile.TemporaryDirectory() as run_dir:
        t0 = time.perf_counter()
        prof.enable()
        summary = train(cfg, run_dir)
        prof.disable()
        wall = time.perf_counter() - t0
    stats = pstats.Stats(prof)
    print(f"training run: {' '.join(overrides)}")
    print(f"frames {summary['frames']}, episodes {summary['train_episodes']}, updates "
          f"{summary['updates']}, final greedy mean total time "
          f"{summary['eval_total_time_mean']:.3f} min")
    print("\n| stage | seconds | share |\n|---|---|---|")
    accounted = 0.0
    for stage, funcs in STAGES.items():
        sec = sum(_cumulative(stats, f, n) for f, n in funcs)
        accounted += sec
        print(f"| {stage} | {sec:.2f} | {sec / wall:.1%} |")
    print(f"| other (Python loop, setup) | {max(wall - accounted, 0):.2f} | "
          f"{max(wall - accounted, 0) / wall:.1%} |")
    print(f"| **total (profiled wall time)** | {wall:.2f} | 100% |")
    print("\n(cProfile adds overhead to every Python call; absolute times are higher than an "
          "unprofiled run, shares are what this is for)")


if __name__ == "__main__":
    main(sys.argv[1:])
