"""Shared test inputs: the cheapest training run that writes ``best.pt`` (a few seconds, for
tests that run ``python -m hrc_torchrl.train`` in a subprocess), the environment for such
subprocesses, and a small 6-task assembly for the custom-assembly tests."""

from __future__ import annotations

import os

TINY_TRAIN = [
    "train.episodes=40", "env.num_envs=8", "collector.frames_per_batch=64",
    "collector.init_random_frames=64", "buffer.batch_size=32", "optim.updates_per_frame=0.25",
    "train.eval_every_frames=256", "train.eval_episodes=8", "train.final_eval_episodes=8",
    "train.progress_bar=false", "checkpointing.every_frames=256", "logger=none",
    "train.num_threads=1",
]
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled",
                  "HYDRA_FULL_ERROR": "0"}

SIX_TASKS = """
name: six
tasks:
  - {id: 1, agents: [operator], operator_mean: 0.5, operator_sd: 0.08}
  - {id: 2, agents: [cobot], cobot_time: 0.4}
  - {id: 3, agents: [cobot, operator], cobot_time: 0.6, operator_mean: 0.5, operator_sd: 0.1}
  - {id: 4, agents: [cobot, operator], cobot_time: 0.3, operator_mean: 0.35, operator_sd: 0.05}
  - {id: 5, agents: [operator], operator_mean: 0.4, operator_sd: 0.06}
  - {id: 6, agents: [cobot], cobot_time: 0.7}
"""
