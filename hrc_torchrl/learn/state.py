"""The training loop's counters (saved in and restored from every checkpoint) and the moving
averages of the recent training episodes (not saved: they restart empty on resume)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np


@dataclass
class TrainState:
    """Where a training run is. A checkpoint's ``counters`` entry is :meth:`as_dict`."""

    frames: int = 0               # env steps collected (all parallel envs)
    episodes: int = 0             # training episodes finished
    updates: int = 0              # gradient steps taken
    batches: int = 0              # collector batches
    wall_s: float = 0.0           # training wall time, seconds (resumed runs included)
    update_credit: float = 0.0    # fractional gradient steps owed (optim.updates_per_frame)
    last_eval_frames: int = 0     # frames at the last validation
    last_ckpt_frames: int = 0     # frames at the last periodic last.pt
    last_log_frames: int = 0      # frames at the last metrics row
    best_return: float = -math.inf  # best greedy validation return so far (best.pt)
    best_frames: int | None = None  # frames of best.pt
    best_is_average: bool = False   # best.pt holds the weight average, not the online network
    # checkpointing.best_gate=paired: the first validation's per-folder returns, the reference
    # a later best.pt must beat with a paired 95 % interval above 0 (None: not yet validated)
    reference_returns: list[float] | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, counters: dict[str, Any]) -> TrainState:
        """The state saved as ``counters``; keys it lacks keep their initial value."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in counters.items() if k in names})


class RecentEpisodes:
    """Means over the last ``window`` finished training episodes (the train_* metrics)."""

    def __init__(self, window: int = 200):
        self.total_time: deque[float] = deque(maxlen=window)     # minutes
        self.episode_return: deque[float] = deque(maxlen=window)
        self.above_share: deque[float] = deque(maxlen=window)    # one value per batch

    def add(self, episode: Any) -> None:
        """``episode``: the ``episode`` statistics ``[n]`` of the episodes a batch finished."""
        self.total_time.extend(episode["total_time"].tolist())
        self.episode_return.extend(episode["episode_return"].tolist())
        steps = episode["num_steps"].sum().clamp(min=1)
        self.above_share.append(float(episode["steps_above_threshold"].sum() / steps))

    def metrics(self) -> dict[str, float]:
        return {"train_total_time_mean": _mean(self.total_time),
                "train_return_mean": _mean(self.episode_return),
                "train_stress_above_share": _mean(self.above_share)}


def _mean(xs) -> float:
    return float(np.mean(list(xs))) if xs else math.nan

