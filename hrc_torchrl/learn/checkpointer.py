"""Saving and restoring a training run: ``last.pt`` / ``final.pt`` / ``best.pt`` /
``averaged.pt`` (format: :mod:`hrc_torchrl.learn.checkpoint`), the RNG states and the replay
buffer, so that a resumed run continues where the saved one stopped.

Every write is atomic (temporary file + rename): a kill mid-write leaves the previous file.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.data import TensorDictReplayBuffer

from hrc_torchrl.evaluation.metrics import paired_difference
from hrc_torchrl.learn.checkpoint import atomic_torch_save, read_checkpoint, validate_resume
from hrc_torchrl.learn.state import TrainState


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (network init, ε-greedy, replay
    sampling); the env has its own generator."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def paired_gain_is_significant(diff: torch.Tensor) -> bool:
    """Whether per-folder return differences ``diff [n]`` (candidate minus reference, the same
    validation folders) have a 95 % interval above 0: the evaluation's paired bootstrap
    interval (:func:`~hrc_torchrl.evaluation.metrics.paired_difference`; fewer than 2 folders:
    False). A candidate that takes the reference's action everywhere (all differences 0) is
    not significant."""
    d = diff.detach().double().cpu().flatten().numpy()
    if d.size < 2:
        return False
    return paired_difference(d, np.zeros_like(d))["ci_low"] > 0


def rng_state(env) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "env": env.rng.get_state(),
            "python": random.getstate(), "numpy": np.random.get_state()}


def set_rng_state(state: dict[str, Any], env) -> None:
    torch.set_rng_state(state["torch"])
    env.rng.set_state(state["env"])
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])


def buffer_contents(buffer: TensorDictReplayBuffer):
    """The stored transitions, oldest first (only the filled part, not the whole storage), so
    that ``extend`` on an empty buffer restores the same contents and eviction order."""
    n = len(buffer)
    data = buffer.storage[:n]
    if n == buffer.storage.max_size:
        cursor = int(buffer._writer._cursor) % n
        data = torch.cat([data[cursor:], data[:cursor]]) if cursor else data
    return data.clone()


def open_resume(resume: str | None, cfg, run_dir: Path) -> tuple[dict[str, Any] | None, Path]:
    """``(checkpoint, run directory)``: with ``resume``, its ``last.pt`` (validated against
    ``cfg``) and the directory of the run it belongs to (a resumed run continues there, so
    metrics and checkpoints stay in one place); else ``(None, run_dir)``."""
    if not resume:
        return None, Path(run_dir)
    ckpt = read_checkpoint(resume, prefer=("last.pt",))
    validate_resume(ckpt, cfg)
    path = Path(ckpt["path"])
    return ckpt, path.parent.parent if path.parent.name == "checkpoints" else path.parent


class Checkpointer:
    """Writes the run's checkpoints into ``<run_dir>/checkpoints``.

    ``header`` is the part that does not change during the run (format, shape signature,
    config, assembly); ``actor``, ``loss_module``, ``optim``, ``buffer`` and the optional
    ``weight_average`` (a ``torch.optim.swa_utils.AveragedModel``) are read at each save.
    """

    def __init__(self, run_dir: Path, header: dict[str, Any], env, actor, loss_module, optim,
                 buffer: TensorDictReplayBuffer, weight_average=None):
        self.dir = Path(run_dir) / "checkpoints"
        self.header, self.env, self.actor, self.loss_module = header, env, actor, loss_module
        self.optim, self.buffer, self.weight_average = optim, buffer, weight_average

    def prepare(self) -> None:
        """Create the folder and drop temporary files left by a kill during a write."""
        self.dir.mkdir(parents=True, exist_ok=True)
        for stale in self.dir.glob(".*.pt.*.tmp"):
            stale.unlink(missing_ok=True)

    @property
    def averaged_snapshots(self) -> int:
        """How many online snapshots the weight average holds (0 when averaging is off)."""
        return 0 if self.weight_average is None else int(self.weight_average.n_averaged)

    def save(self, name: str, state: TrainState, *, with_buffer: bool = False,
             policy=None) -> Path:
        """Write ``checkpoints/<name>``; its ``actor`` is ``policy`` (default: the online
        network). Returns the path."""
        snapshot = {
            **self.header,
            "actor": (policy or self.actor).state_dict(),
            "loss": self.loss_module.state_dict(),
            "weight_average": self.weight_average.state_dict() if self.averaged_snapshots
            else None,
            "optim": self.optim.state_dict(), "counters": state.as_dict(),
            "rng": rng_state(self.env),
            "buffer": buffer_contents(self.buffer) if with_buffer and len(self.buffer) else None,
        }
        path = self.dir / name
        atomic_torch_save(snapshot, path)
        return path

    def keep_if_best(self, result: dict[str, float], state: TrainState, policy=None, *,
                     returns: torch.Tensor | None = None) -> bool:
        """Write ``best.pt`` (with ``policy``, default the online network) if ``result``'s greedy
        validation return beats the best so far (ties keep the earlier); update ``state``.

        ``returns [n]``: the per-folder validation returns, for the paired gate
        (``checkpointing.best_gate=paired``): the first validation's become
        ``state.reference_returns``; a later one is kept only if, in addition, its returns minus
        the reference have a paired 95 % interval above 0 (:func:`paired_gain_is_significant`).
        """
        if returns is not None:
            r = returns.detach().double().cpu().flatten()
            if state.reference_returns is None:
                state.reference_returns = r.tolist()
            elif not paired_gain_is_significant(r - torch.tensor(state.reference_returns,
                                                                   dtype=torch.float64)):
                return False
        if result["eval_return_mean"] <= state.best_return:
            return False
        state.best_return = result["eval_return_mean"]
        state.best_frames = state.frames
        state.best_is_average = policy is not None
        self.save("best.pt", state, policy=policy)
        return True

    def restore(self, ckpt: dict[str, Any]) -> TrainState:
        """Load a checkpoint's networks, optimizer, weight average, RNG states and buffer into
        the run's objects; return its counters."""
        self.actor.load_state_dict(ckpt["actor"])
        if self.weight_average is not None and ckpt.get("weight_average") is not None:
            self.weight_average.load_state_dict(ckpt["weight_average"])
        self.loss_module.load_state_dict(ckpt["loss"])
        self.optim.load_state_dict(ckpt["optim"])
        state = TrainState.from_dict(ckpt["counters"])
        set_rng_state(ckpt["rng"], self.env)
        if ckpt.get("buffer") is not None:
            self.buffer.extend(ckpt["buffer"])
        return state
