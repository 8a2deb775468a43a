"""Checkpoints: atomic writes, validated reads, and loading a trained greedy policy.

A checkpoint is one ``torch.save`` file (``last.pt`` during training, ``final.pt`` at the end) with
``format``, the shape signature (``obs_dim``, ``num_actions``, ``obs_mode``, ``num_tasks``), the
resolved training config, the actor and loss (online + target) parameters, the optimizer, the
counters, the RNG states, the weight average (``train.weight_average_from``; ``None`` when off)
and optionally the replay buffer. ``actor`` is the greedy policy of the file: in ``best.pt`` and
``averaged.pt`` it may be the weight average. Writes go to a temporary file in the
same directory followed by ``os.replace``, so a kill mid-write never leaves a corrupt file.
Reads unpickle with ``weights_only=True`` (tensors, containers, numpy RNG arrays only), so a
hostile ``.pt`` file cannot run code; everything else about the file is validated before use.
:func:`load_policy` rebuilds one greedy actor; :func:`load_ensemble_policy` the mean-Q actor of
several (a seed ensemble).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from hrc_torchrl.errors import AssemblyError, ConfigError
from hrc_torchrl.problem.assembly import Assembly, load_assembly

FORMAT = "hrc_torchrl/ddqn-v1"
REQUIRED_KEYS = ("format", "obs_dim", "num_actions", "obs_mode", "config", "actor", "loss",
                 "optim", "counters", "rng")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit the run; the message says which."""


# What a checkpoint holds besides tensors and plain containers: numpy's RNG state (an ndarray of
# uint32) from ``np.random.get_state()``. Nothing else may be unpickled.
_SAFE_GLOBALS = [np._core.multiarray._reconstruct, np.ndarray, np.dtype,
                 type(np.dtype(np.uint32))]


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to ``path`` through a temp file + ``os.replace`` (atomic on POSIX)."""
    from hrc_torchrl.files import atomic_write

    atomic_write(path, lambda f: torch.save(obj, f), binary=True)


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
        with torch.serialization.safe_globals(_SAFE_GLOBALS):
            ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated, not a torch file, foreign pickled objects, ...
        raise CheckpointError(f"checkpoint {str(p)!r} is unreadable ({_load_problem(exc)}); is "
                              "it truncated or not a hrc_torchrl checkpoint?") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {str(p)!r} is not a {FORMAT} checkpoint")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"checkpoint {str(p)!r} lacks {missing}")
    _check_structure(ckpt, str(p))
    ckpt["path"] = str(p)
    return ckpt


def _load_problem(exc: Exception) -> str:
    """What ``torch.load`` found wrong, in a few words: its type and the first sentence of its
    message, without torch's documentation links and advice."""
    if isinstance(exc, EOFError):
        return "EOFError: the file is empty or ends early"
    text = re.sub(r"\s*\(?https?://\S+", "", str(exc)).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    first = re.split(r"(?<=[.:;])\s", lines[0], maxsplit=1)[0].rstrip(".:;") if lines else ""
    return f"{type(exc).__name__}: {first[:160]}" if first else type(exc).__name__


# ---- what a checkpoint was trained on -----------------------------------------------------------
def checkpoint_assembly(ckpt: dict[str, Any]) -> Assembly | None:
    """The assembly the checkpoint was trained on: its ``assembly`` entry (``Assembly.to_dict()``,
    written by training), else what its saved config names (``assembly``: a name, path or
    mapping; older configs: ``env.assembly_file``); None when that can no longer be read."""
    data = ckpt.get("assembly")
    try:
        if not isinstance(data, dict):
            cfg = ckpt["config"]
            old_file = (cfg.get("env") or {}).get("assembly_file")
            data = old_file if isinstance(old_file, str) and old_file else \
                cfg.get("assembly", "folder")
        if isinstance(data, str) and data:
            return load_assembly(data)
        return Assembly.from_dict(data, source=f"checkpoint {ckpt.get('path')!r} assembly")
    except (AssemblyError, ConfigError, ValueError, TypeError, AttributeError):
        return None


def checkpoint_identity(ckpt: dict[str, Any]) -> dict[str, Any]:
    """``{"assembly": identity or None, "scenario": name or None, "obs_mode": str}`` of a
    checkpoint: its own entries where training wrote them (``assembly_identity``,
    ``scenario``), else read from its saved config. ``identity`` is
    :attr:`~hrc_torchrl.problem.assembly.Assembly.identity` (name, content hash, num_tasks)."""
    ident = ckpt.get("assembly_identity")
    if not isinstance(ident, dict) or "hash" not in ident:
        asm = checkpoint_assembly(ckpt)
        ident = asm.identity if asm is not None else None
    scenario = ckpt.get("scenario")
    if not isinstance(scenario, str):
        scenario = OmegaConf.select(config_of(ckpt), "scenario.name", default=None)
    return {"assembly": ident, "scenario": scenario, "obs_mode": ckpt["obs_mode"]}


def _check_structure(ckpt: dict[str, Any], where: str) -> None:
    """Types of the header and of the state blocks, so later code fails here, not deep inside."""
    for key in ("obs_dim", "num_actions"):
        v = ckpt[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise CheckpointError(f"checkpoint {where!r}: {key} is {v!r}, expected a positive "
                                  "integer")
    for key in ("config", "actor", "loss", "optim", "counters", "rng"):
        if not isinstance(ckpt[key], dict):
            raise CheckpointError(f"checkpoint {where!r}: {key} is a {type(ckpt[key]).__name__}, "
                                  "expected a mapping")
    for key in ("actor", "loss"):
        bad = [k for k, v in ckpt[key].items() if not isinstance(v, torch.Tensor)]
        if bad:
            raise CheckpointError(f"checkpoint {where!r}: {key} entries {bad[:5]} are not tensors")
    frames = ckpt["counters"].get("frames")
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 0:
        raise CheckpointError(f"checkpoint {where!r}: counters.frames is {frames!r}, expected a "
                              "non-negative integer")


def check_compatible(ckpt: dict[str, Any], obs_dim: int, num_actions: int) -> None:
    """Raise if the checkpoint's network does not fit an env with these shapes."""
    if ckpt["obs_dim"] != obs_dim or ckpt["num_actions"] != num_actions:
        raise CheckpointError(
            f"checkpoint {ckpt['path']!r} was trained with observation size {ckpt['obs_dim']} and "
            f"{ckpt['num_actions']} actions (obs_mode={ckpt['obs_mode']!r}), but this env has "
            f"observation size {obs_dim} and {num_actions} actions; use the same assembly and "
            "env.obs_mode")
    # the header must also describe the weights: first layer [hidden, obs_dim], last [A, hidden]
    weights = [v for k, v in ckpt["actor"].items() if k.endswith("weight") and v.dim() == 2]
    if not weights or weights[0].shape[1] != obs_dim or weights[-1].shape[0] != num_actions:
        shapes = [tuple(w.shape) for w in weights]
        raise CheckpointError(
            f"checkpoint {ckpt['path']!r}: the network's weight shapes {shapes} do not fit "
            f"observation size {obs_dim} and {num_actions} actions (its header says "
            f"obs_dim={ckpt['obs_dim']}, num_actions={ckpt['num_actions']}); the file is "
            "inconsistent or was not written by hrc_torchrl")


#: which file of a run directory is the policy: the validation-selected one first
POLICY_PREFER = ("best.pt", "final.pt", "last.pt")


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """The greedy actor of a trained checkpoint, and its resolved training config.

    ``path`` is a ``.pt`` file or a run directory; for a directory the validation-selected
    ``best.pt`` is used if present, else ``final.pt``, else ``last.pt``.

    Returns ``(actor, cfg)``: ``actor`` is a ``QValueActor`` (reads ``observation`` and
    ``action_mask``, writes ``action``); build the evaluation env with ``cfg.env.obs_mode``.
    """
    actor, cfg, _ = _load_actor(path, device)
    return actor, cfg


def _load_actor(path: str | Path, device: str | torch.device):
    from hrc_torchrl.config import make_env_from_cfg
    from hrc_torchrl.learn.dqn import make_qvalue_actor

    ckpt = read_checkpoint(path, map_location=device, prefer=POLICY_PREFER)
    cfg = OmegaConf.create(ckpt["config"])
    asm = checkpoint_assembly(ckpt)
    if asm is None:
        raise CheckpointError(f"checkpoint {ckpt['path']!r}: the assembly it was trained on "
                              f"({OmegaConf.select(cfg, 'assembly')!r}) cannot be read")
    probe_cfg = cfg.copy()  # the network's env: the checkpoint's own assembly and obs_mode
    OmegaConf.set_struct(probe_cfg, False)
    probe_cfg.assembly = asm.to_dict()
    probe = make_env_from_cfg(probe_cfg, num_envs=1, seed=0, device=str(device))
    check_compatible(ckpt, probe.obs_dim, probe.A)
    actor = make_qvalue_actor(probe.obs_dim, probe.action_spec_unbatched, cfg.network, device,
                              env=probe)
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {ckpt['path']!r}: network does not match config "
                              f"network={OmegaConf.to_container(cfg.network)} ({exc})") from None
    actor.eval()
    return actor, cfg, probe


# What members of an ensemble must share: one evaluation env (observation layout, actions) and
# one scale of Q (the reward and discount; potential-based shaping only shifts Q(s, .) by a
# constant per state, so members with and without it still rank actions on one scale).
ENSEMBLE_MUST_MATCH = ("env.obs_mode", "reward.kind", "loss.gamma")


def load_ensemble_policy(paths: list[str | Path], device: str | torch.device = "cpu"):
    """The greedy actor over the mean Q-values of several trained checkpoints (a seed
    ensemble: :class:`~hrc_torchrl.learn.dqn.MeanQNet`), and the members' training configs.

    Each path is resolved as in :func:`load_policy`. All members must agree on
    ``ENSEMBLE_MUST_MATCH`` and on the observation size and action count; otherwise a
    :class:`CheckpointError` names the first member that differs and the value. Returns
    ``(actor, cfgs)`` (one config per member, in order).
    """
    from hrc_torchrl.learn.dqn import make_ensemble_actor

    paths = list(paths)
    if not paths:
        raise CheckpointError("an ensemble needs at least one checkpoint, got an empty list")
    loaded = [_load_actor(p, device) for p in paths]
    _, cfg0, probe0 = loaded[0]
    for path, (_, cfg, probe) in zip(paths[1:], loaded[1:], strict=True):
        for key in ENSEMBLE_MUST_MATCH:
            a, b = OmegaConf.select(cfg0, key), OmegaConf.select(cfg, key)
            if a != b:
                raise CheckpointError(f"ensemble member {str(path)!r} has {key}={b!r}, the first "
                                      f"member ({str(paths[0])!r}) has {a!r}; members must agree "
                                      f"on {list(ENSEMBLE_MUST_MATCH)}")
        if (probe.obs_dim, probe.A) != (probe0.obs_dim, probe0.A):
            raise CheckpointError(f"ensemble member {str(path)!r} has observation size "
                                  f"{probe.obs_dim} and {probe.A} actions, the first member has "
                                  f"{probe0.obs_dim} and {probe0.A}")
    actor = make_ensemble_actor([a for a, _, _ in loaded], probe0.action_spec_unbatched)
    actor.eval()
    return actor, [cfg for _, cfg, _ in loaded]


def config_of(ckpt: dict[str, Any]) -> DictConfig:
    return OmegaConf.create(ckpt["config"])


# keys added to the config after checkpoints were written: their value in an older checkpoint
_ADDED_KEYS = {"network.prior": "none", "network.dueling": False,
               "train.weight_average_from": None}


def validate_resume(ckpt: dict[str, Any], cfg: DictConfig) -> None:
    """A resumed run must be the same problem (scenario, assembly, obs layout, reward) and the
    same network (its weights are loaded as they are), averaged from the same point."""
    try:
        old = config_of(ckpt)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {ckpt['path']!r}: its config is unusable "
                              f"({type(exc).__name__}: {exc})") from None
    for key in ("scenario.name", "env.obs_mode", "reward.kind", "assembly",
                "network.num_cells", "network.activation", "network.prior", "network.dueling",
                "train.weight_average_from"):
        a = OmegaConf.select(old, key, default=_ADDED_KEYS.get(key))
        b = OmegaConf.select(cfg, key)
        if isinstance(a, DictConfig | ListConfig):
            a = OmegaConf.to_container(a, resolve=True)
        if isinstance(b, DictConfig | ListConfig):
            b = OmegaConf.to_container(b, resolve=True)
        if a != b:
            where, a, b = _first_difference(key, a, b)
            raise ConfigError(f"resume: checkpoint {ckpt['path']!r} has {where}={a!r} but this "
                              f"run has {where}={b!r}")


def _first_difference(key: str, a: Any, b: Any) -> tuple[str, Any, Any]:
    """The first leaf where two config values differ: (dotted key, old value, new value)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if a.get(k) != b.get(k):
                return _first_difference(f"{key}.{k}", a.get(k), b.get(k))
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if x != y:
                return _first_difference(f"{key}[{i}]", x, y)
    return key, a, b
