"""Replay of recorded folders (docs/populations.md §5): recorded executions become the
evaluation's operator times ``[E, I, T]``, so every scheduler runs on the same real folders.

Episodes: with ``I = 1`` (setup 1) one episode per recorded folder; with ``I = K > 1`` (``shift``)
one episode per ``K`` consecutive recorded folders of one operator (an operator's folders that do
not fill a last block of ``K`` are left out and counted). Operators come in the order of their
first row in the file, each operator's folders in increasing folder index (their recorded order).
A recorded folder is an ``(operator, folder)`` pair with at least one row.

Imputation: an operator-task entry of a replayed folder that the operator did not record
(a missing row, or a row done by the cobot) gets, in this order of preference,

1. ``own``: from that operator's recorded durations of that task (all its folders);
2. ``population``: from every operator's recorded durations of that task;
3. ``model``: the scenario's operator model's expected duration of that task.

``imputation="mean"`` (the default) takes the mean of those recorded durations;
``imputation="draw"`` one of them drawn uniformly (numpy generator ``seed``; entries in the
order of the episodes, folders and tasks), which keeps the recorded spread of the folders'
loads where a mean would shrink it. Rule 3 has nothing recorded to draw from and gives the
expected duration in both. The counts of each kind are reported (``results.json``
``meta.replay``, the printed header).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from hrc_torchrl.errors import ConfigError
from hrc_torchrl.problem.operator_models import expected_durations
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.problem.recordings import RecordingError, Recordings, load_recordings

IMPUTATION = ("own", "population", "model")
IMPUTATION_MODES = ("mean", "draw")
IMPUTATION_POLICY = {
    "mean": ("a missing operator entry gets that operator's own mean on that task, else every "
             "operator's recorded mean on that task, else the scenario model's expected duration"),
    "draw": ("a missing operator entry gets a uniform draw of that operator's own recorded "
             "durations of that task, else of every operator's, else the scenario model's "
             "expected duration"),
}


@dataclass(frozen=True)
class ReplayedFolders:
    """The replayed episodes: ``times [E, I, T]`` float32 (minutes, NaN where the operator cannot
    work), ``episodes`` (one ``(operator id, [folder indices])`` per episode), the number of
    operator-task ``entries`` replayed and how many were ``imputed`` by each rule, the recorded
    folders left out (``left_out``: a last block of fewer than ``I`` folders) and the file."""

    times: torch.Tensor
    episodes: tuple[tuple[str, tuple[int, ...]], ...]
    entries: int
    imputed: dict[str, int]
    left_out: int
    source: str
    imputation: str = "mean"

    @property
    def num_episodes(self) -> int:
        return int(self.times.shape[0])

    @property
    def num_imputed(self) -> int:
        return int(sum(self.imputed.values()))

    def info(self) -> dict:
        """The ``meta.replay`` block of ``results.json``."""
        return {"file": self.source, "episodes": self.num_episodes,
                "iterations": int(self.times.shape[1]),
                "operators": sorted({op for op, _ in self.episodes}),
                "entries": self.entries, "imputed": self.num_imputed,
                "imputed_by": dict(self.imputed), "imputation_mode": self.imputation,
                "imputation": IMPUTATION_POLICY[self.imputation],
                "left_out_folders": self.left_out,
                "episode_folders": [[op, list(f)] for op, f in self.episodes]}


def replay_folders(rec: Recordings, iterations: int, fallback: Sequence[float], *,
                   imputation: str = "mean", seed: int = 0) -> ReplayedFolders:
    """The episodes of ``rec`` for ``iterations`` folders per episode (see the module docstring);
    ``fallback [T]`` are the expected durations of imputation rule 3 (minutes); ``imputation``
    one of :data:`IMPUTATION_MODES` (``seed``: the draws of ``"draw"``). Raises
    :class:`ConfigError` when no episode can be formed."""
    if imputation not in IMPUTATION_MODES:
        raise ConfigError(f"replay_imputation: expected one of {list(IMPUTATION_MODES)}, got "
                          f"{imputation!r}")
    rng = np.random.default_rng(seed) if imputation == "draw" else None
    asm = rec.assembly
    T = asm.num_tasks
    op_tasks = np.asarray(asm.operator_tasks, dtype=np.int64)
    x = rec.operator_times().double().numpy()  # [O, F, T], NaN = not recorded by the operator
    seen = np.isfinite(x)
    n_own = seen.sum(axis=1)  # [O, T]
    own = np.where(n_own > 0, np.where(seen, x, 0.0).sum(axis=1) / np.maximum(n_own, 1), np.nan)
    n_pop = seen.sum(axis=(0, 1))  # [T]
    pop = np.where(n_pop > 0, np.where(seen, x, 0.0).sum(axis=(0, 1)) / np.maximum(n_pop, 1),
                   np.nan)
    fb = np.asarray(list(fallback), dtype=np.float64)
    blocks, episodes = [], []
    counts = dict.fromkeys(IMPUTATION, 0)
    left_out = 0
    for e, name in enumerate(rec.operators):
        folders = [int(f) for f in rec.folders(e)]
        n_full = len(folders) // iterations
        left_out += len(folders) - n_full * iterations
        for b in range(n_full):
            fs = folders[b * iterations:(b + 1) * iterations]
            block = np.full((iterations, T), np.nan)
            for i, f in enumerate(fs):
                row = x[e, f, op_tasks]
                missing = ~np.isfinite(row)
                fill = np.where(np.isfinite(own[e, op_tasks]), own[e, op_tasks],
                                np.where(np.isfinite(pop[op_tasks]), pop[op_tasks],
                                         fb[op_tasks]))
                kind = np.where(np.isfinite(own[e, op_tasks]), 0,
                                np.where(np.isfinite(pop[op_tasks]), 1, 2))
                for j, k in enumerate(IMPUTATION):
                    counts[k] += int((missing & (kind == j)).sum())
                if rng is not None:  # a recorded duration instead of the mean
                    for j in np.flatnonzero(missing & (kind < 2)):
                        col = x[e, :, op_tasks[j]] if kind[j] == 0 else x[:, :, op_tasks[j]]
                        pool = col[np.isfinite(col)]
                        fill[j] = pool[rng.integers(pool.size)]
                block[i, op_tasks] = np.where(missing, fill, row)
            blocks.append(block)
            episodes.append((name, tuple(fs)))
    if not blocks:
        raise ConfigError(f"replay: {rec.source} has no operator with {iterations} recorded "
                          f"folders (an episode of this scenario replays {iterations} consecutive "
                          "folders of one operator)")
    times = torch.from_numpy(np.stack(blocks)).to(torch.float32)
    return ReplayedFolders(times=times, episodes=tuple(episodes),
                           entries=len(blocks) * iterations * len(op_tasks), imputed=counts,
                           left_out=left_out, source=rec.source, imputation=imputation)


def load_replay(path: str, problem: Problem, *, imputation: str = "mean", seed: int = 0
                ) -> ReplayedFolders:
    """Load and validate the recordings at ``path`` against ``problem``'s assembly and turn them
    into episodes of ``problem.iterations`` folders (``imputation``, ``seed``: as
    :func:`replay_folders`). Any problem with the file is one :class:`ConfigError` line
    (``replay: <file> line <n>, column <c>: ...``)."""
    try:
        rec = load_recordings(path, problem.assembly)
    except RecordingError as exc:
        raise ConfigError(f"replay: {exc}") from None
    fallback = expected_durations(problem.operator_model)
    return replay_folders(rec, problem.iterations, fallback, imputation=imputation, seed=seed)
