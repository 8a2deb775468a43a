"""Checkpoints: atomic writes, validated reads, and loading a trained greedy policy.

A checkpoint is one ``torch.save`` file (``last.pt`` during training, ``final.pt`` at the end) with
``format``, the shape signature (``obs_dim``, ``num_actions``, ``obs_mode``, ``num_tasks``), the
resolved training config, the actor and loss (online + target) parameters, the optimizer, the
counters, the RNG states and optionally the replay buffer. Writes go to a temporary file in the
same directory followed by ``os.replace``, so a kill mid-write never leaves a corrupt file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from hrc_torchrl.assembly import ConfigError

FORMAT = "hrc_torchrl/ddqn-v1"
REQUIRED_KEYS = ("format", "obs_dim", "num_actions", "obs_mode", "config", "actor", "loss",
                 "optim", "counters", "rng")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit the run; the message says which."""


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to ``path`` through a temp file + ``os.replace`` (atomic on POSIX)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def resolve_checkpoint_path(path: str | Path, prefer: tuple[str, ...] = ("last.pt", "final.pt")
                            ) -> Path:
    """A checkpoint file, or a run directory (then the first of ``prefer`` found in it or in its
    ``checkpoints/`` folder)."""
    p = Path(path)
    if p.is_dir():
        for folder in (p / "checkpoints", p):
            for name in prefer:
                if (folder / name).is_file():
                    return folder / name
        raise CheckpointError(f"no checkpoint ({' or '.join(prefer)}) in run directory "
                              f"{str(p)!r}")
    if not p.is_file():
        raise CheckpointError(f"checkpoint not found: {str(p)!r} (expected a .pt file or a run "
                              "directory)")
    return p


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    prefer: tuple[str, ...] = ("last.pt", "final.pt")) -> dict[str, Any]:
    """Load and structurally validate a checkpoint; raise :class:`CheckpointError` otherwise."""
    p = resolve_checkpoint_path(path, prefer)
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=False)
    except Exception as exc:  # truncated, not a torch file, ...
        raise CheckpointError(f"checkpoint {str(p)!r} is unreadable ({type(exc).__name__}: "
                              f"{exc}); is it truncated or not a hrc_torchrl checkpoint?") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {str(p)!r} is not a {FORMAT} checkpoint")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"checkpoint {str(p)!r} lacks {missing}")
    ckpt["path"] = str(p)
    return ckpt


def check_compatible(ckpt: dict[str, Any], obs_dim: int, num_actions: int) -> None:
    """Raise if the checkpoint's network does not fit an env with these shapes."""
    if ckpt["obs_dim"] != obs_dim or ckpt["num_actions"] != num_actions:
        raise CheckpointError(
            f"checkpoint {ckpt['path']!r} was trained with observation size {ckpt['obs_dim']} and "
            f"{ckpt['num_actions']} actions (obs_mode={ckpt['obs_mode']!r}), but this env has "
            f"observation size {obs_dim} and {num_actions} actions; use the same assembly and "
            "env.obs_mode")


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """The greedy actor of a trained checkpoint, and its resolved training config.

    Returns ``(actor, cfg)``: ``actor`` is a ``QValueActor`` (reads ``observation`` and
    ``action_mask``, writes ``action``); build the evaluation env with ``cfg.env.obs_mode``.
    """
    from hrc_torchrl.factory import make_env_from_cfg
    from hrc_torchrl.learners.dqn import make_qvalue_actor

    ckpt = read_checkpoint(path, map_location=device, prefer=("final.pt", "last.pt"))
    cfg = OmegaConf.create(ckpt["config"])
    probe = make_env_from_cfg(cfg, num_envs=1, seed=0, device=str(device))
    check_compatible(ckpt, probe.obs_dim, probe.A)
    actor = make_qvalue_actor(probe.obs_dim, probe.action_spec_unbatched, cfg.network, device)
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {ckpt['path']!r}: network does not match config "
                              f"network={OmegaConf.to_container(cfg.network)} ({exc})") from None
    actor.eval()
    return actor, cfg


def config_of(ckpt: dict[str, Any]) -> DictConfig:
    return OmegaConf.create(ckpt["config"])


def validate_resume(ckpt: dict[str, Any], cfg: DictConfig) -> None:
    """A resumed run must be the same problem: scenario, assembly size and obs layout."""
    old = config_of(ckpt)
    for key in ("scenario.name", "env.obs_mode", "reward.kind"):
        a, b = OmegaConf.select(old, key), OmegaConf.select(cfg, key)
        if a != b:
            raise ConfigError(f"resume: checkpoint {ckpt['path']!r} has {key}={a!r} but this run "
                              f"has {key}={b!r}")
