"""The ``rl`` policy of an evaluation: its checkpoints checked against the problem at start-up
(assembly content hash, observation layout, waiting) and loaded (one actor, or the mean-Q
ensemble of several)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from omegaconf import OmegaConf

from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation.settings import EvalSettings
from hrc_torchrl.learn import checkpoint as ckpt_io
from hrc_torchrl.problem.problem import Problem


@dataclass(frozen=True)
class LoadedPolicy:
    """The ``rl`` policy: ``module`` (one actor or a mean-Q ensemble), the observation layout it
    was trained on, and the resolved ``.pt`` files it was read from."""

    module: Callable
    obs_mode: str
    files: tuple[str, ...]


def check_checkpoints(settings: EvalSettings, problem: Problem, log=print) -> list[dict]:
    """Read each checkpoint's header and refuse (one :class:`ConfigError` line naming the
    mismatch and what to pass) when it was trained on another assembly (content hash) than
    ``problem``'s, when ``env.obs_mode`` was set to another layout than its own, or when it was
    trained with another ``env.waiting`` than ``problem``'s (the policy would run with its wait
    action masked, or offered one it never learned). Returns one
    ``{"file", "assembly", "scenario", "obs_mode"}`` per checkpoint (``file``: resolved path)."""
    out = []
    here = problem.assembly.identity
    for path in settings.checkpoints:
        try:
            ck = ckpt_io.read_checkpoint(path, prefer=ckpt_io.POLICY_PREFER)
        except ckpt_io.CheckpointError as exc:
            raise ConfigError(str(exc)) from None
        ident = ckpt_io.checkpoint_identity(ck)
        asm, where = ident["assembly"], ck["path"]
        if asm is not None and asm["hash"] != here["hash"]:
            named = ck["config"].get("assembly")
            hint = f"assembly={named}" if isinstance(named, str) else \
                "assembly=<the YAML it was trained on>"
            raise ConfigError(
                f"checkpoint {where!r} was trained on assembly {asm['name']!r} (hash "
                f"{asm['hash']}, {asm['num_tasks']} tasks) but this evaluation uses "
                f"{here['name']!r} (hash {here['hash']}, {here['num_tasks']} tasks); pass {hint}")
        if settings.obs_mode_requested and settings.obs_mode != ident["obs_mode"]:
            raise ConfigError(
                f"env.obs_mode={settings.obs_mode} but checkpoint {where!r} was trained with "
                f"obs_mode={ident['obs_mode']}; drop env.obs_mode (rl runs with the "
                "checkpoint's) or pass a checkpoint trained with it")
        trained_waiting = bool((ck["config"].get("env") or {}).get("waiting", False))
        if trained_waiting != problem.waiting:
            want = str(trained_waiting).lower()
            raise ConfigError(
                f"checkpoint {where!r} was trained with env.waiting={want} but this evaluation "
                f"has env.waiting={str(problem.waiting).lower()}; pass env.waiting={want} (the "
                "wait action is part of the decision process every scheduler is compared on)")
        if ident["scenario"] is not None and ident["scenario"] != problem.scenario:
            log(f"note: the policy was trained on scenario {ident['scenario']!r}, evaluated on "
                f"{problem.scenario!r}")
        out.append({"file": str(Path(where).resolve()), **ident})
    return out


def load_checkpoint_policy(settings: EvalSettings, problem: Problem, log=print) -> LoadedPolicy:
    """Check the checkpoints (:func:`check_checkpoints`) and load the ``rl`` actor: one path, or
    the mean-Q ensemble of several."""
    headers = check_checkpoints(settings, problem, log)
    paths = list(settings.checkpoints)
    try:
        if len(paths) == 1:
            module, train_cfg = ckpt_io.load_policy(paths[0], settings.device)
            train_cfgs = [train_cfg]
        else:
            module, train_cfgs = ckpt_io.load_ensemble_policy(paths, settings.device)
            log(f"rl: greedy on the mean Q of {len(paths)} checkpoints")
    except ValueError as exc:  # CheckpointError: unreadable, wrong format, shape mismatch
        raise ConfigError(str(exc)) from None
    kind = (settings.config.get("reward") or {}).get("kind")
    for train_cfg in train_cfgs:
        train_rew = OmegaConf.select(train_cfg, "reward.kind")
        if train_rew is not None and train_rew != kind:
            log(f"note: the policy was trained with reward {train_rew!r}; returns use {kind!r}")
    return LoadedPolicy(module, headers[0]["obs_mode"], tuple(h["file"] for h in headers))
