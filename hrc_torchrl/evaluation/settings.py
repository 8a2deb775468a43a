"""The evaluation's run settings, read once from the config (conf/evaluate.yaml) and validated:
:class:`EvalSettings` (episodes, seeds, schedulers, checkpoints, replay, logger, outputs) and the
:class:`~hrc_torchrl.problem.problem.Problem` evaluated (:func:`eval_problem`). Every bad value
is one :class:`~hrc_torchrl.errors.ConfigError` naming the key, before anything is written."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from hrc_torchrl.config import problem_from_cfg
from hrc_torchrl.errors import ConfigError, check_choice, check_int, short_repr
from hrc_torchrl.evaluation.replay import IMPUTATION_MODES
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.problem.settings import OBS_MODES
from hrc_torchrl.schedulers import registry

LOGGER_BACKENDS = ("wandb", "csv", "none")  # csv = none here: the result files are always written
LOGGER_MODES = ("offline", "online", "disabled")


# ---- settings: the config, read and validated once ---------------------------------------------
@dataclass(frozen=True)
class OutputSettings:
    """``output`` block: which files to write and what to print."""

    csv: bool = True
    figures: bool = True
    gantt: tuple[str, ...] = ()
    gantt_episode: int = 0
    gantt_iterations: int | None = None
    print_table: bool = True


@dataclass(frozen=True)
class EvalSettings:
    """Everything an evaluation run reads from its config besides the problem, validated.

    ``schedulers``: the requested names (registry order is not imposed; duplicates dropped);
    ``checkpoints``: ``[]``, one path, or the members of a seed ensemble; ``obs_mode``:
    ``env.obs_mode`` (the layout of the non-learning schedulers' envs); ``obs_mode_requested``:
    whether it was asked for (then a checkpoint must have it); ``scheduler``: one plain settings
    block per registry block (``scheduler["dispatch"]["rule"]``); ``config``: the whole resolved
    config as plain data (written to ``config.yaml`` and given to W&B).
    """

    scenario: str
    episodes: int
    eval_seed: int
    max_envs: int
    device: str
    schedulers: tuple[str, ...]
    paired_with: tuple[str, ...]
    checkpoints: tuple[str, ...]
    obs_mode: str
    obs_mode_requested: bool
    scheduler: Mapping[str, Mapping[str, Any]]
    bootstrap: Mapping[str, Any]
    output: OutputSettings
    logger: Mapping[str, Any]
    run_name: str
    num_threads: int | None = None
    config: Mapping[str, Any] = field(default_factory=dict)
    replay: str | None = None
    replay_imputation: str = "mean"

    @classmethod
    def from_cfg(cls, cfg: DictConfig, *, obs_mode_requested: bool | None = None
                 ) -> EvalSettings:
        """Validate the evaluation keys of a composed ``conf/evaluate.yaml``; a bad value raises
        :class:`ConfigError` naming the key. ``obs_mode_requested``: whether ``env.obs_mode``
        was given (the CLI knows from its overrides); None: when it is not the default
        ``paper``."""
        names = _names("schedulers", cfg.get("schedulers"))
        if not names:
            raise ConfigError("schedulers: expected at least one scheduler")
        paired = _names("paired_with", cfg.get("paired_with", ["static"]))
        threads = cfg.get("num_threads")
        lcfg = plain_config(cfg.get("logger")) or {}
        backend = check_choice("logger.backend", lcfg.get("backend", "none"), LOGGER_BACKENDS)
        if backend == "wandb":
            check_choice("logger.mode", lcfg.get("mode", "offline"), LOGGER_MODES)
        obs_mode = check_choice("env.obs_mode", OmegaConf.select(cfg, "env.obs_mode",
                                                                 default="paper"), OBS_MODES)
        if obs_mode_requested is None:
            obs_mode_requested = obs_mode != "paper"
        scheduler = registry.check_settings(plain_config(cfg.get("scheduler")), names)
        out = plain_config(cfg.get("output")) or {}
        gi = out.get("gantt_iterations")
        output = OutputSettings(
            csv=bool(out.get("csv", True)), figures=bool(out.get("figures", True)),
            gantt=tuple(out.get("gantt") or ()),
            gantt_episode=check_int("output.gantt_episode", out.get("gantt_episode", 0)),
            gantt_iterations=None if gi is None else check_int("output.gantt_iterations", gi,
                                                               minimum=1),
            print_table=bool(out.get("print_table", True)))
        return cls(
            scenario=str(OmegaConf.select(cfg, "scenario.name", default="custom")),
            episodes=check_int("episodes", cfg.get("episodes"), minimum=1),
            eval_seed=check_int("eval_seed", cfg.get("eval_seed")),
            max_envs=check_int("max_envs", cfg.get("max_envs"), minimum=1),
            device=str(cfg.get("device", "cpu")), schedulers=names, paired_with=paired,
            checkpoints=tuple(checkpoint_paths(cfg)), obs_mode=obs_mode,
            obs_mode_requested=obs_mode_requested, scheduler=scheduler,
            bootstrap=plain_config(cfg.get("bootstrap")) or {}, output=output, logger=lcfg,
            run_name=str(cfg.get("run_name") or f"{cfg.scenario.name}-eval-e{cfg.eval_seed}"),
            num_threads=None if threads is None else check_int("num_threads", threads, minimum=1),
            config=OmegaConf.to_container(cfg, resolve=True), replay=_replay_path(cfg),
            replay_imputation=check_choice("replay_imputation",
                                           cfg.get("replay_imputation", "mean"),
                                           IMPUTATION_MODES))


def _replay_path(cfg: DictConfig) -> str | None:
    """``replay``: None, or the path of a recorded-executions CSV (docs/populations.md §5)."""
    value = cfg.get("replay")
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"replay: expected the path of a recorded-executions CSV, got "
                          f"{short_repr(plain_config(value))}")
    return value


def _names(key: str, names) -> tuple[str, ...]:
    """A list of registered scheduler names, deduplicated in order."""
    known = list(registry.SCHEDULER_NAMES)
    if names is None or isinstance(names, str) or not all(isinstance(n, str) for n in names):
        what = "a list of names" if key == "schedulers" else "a list of scheduler names"
        raise ConfigError(f"{key}: expected {what} from {known}, got {short_repr(plain_config(names))}")
    unknown = [n for n in names if n not in registry.REGISTRY]
    if unknown:
        if key == "schedulers":
            raise ConfigError(f"schedulers: unknown scheduler(s) {unknown}; expected names from "
                              f"{known}")
        raise ConfigError(f"{key}: expected a list of scheduler names from {known}, got "
                          f"{short_repr(plain_config(names))}")
    return tuple(dict.fromkeys(names))


def validate(cfg: DictConfig) -> list[str]:
    """Check the evaluation keys before any work; return the requested scheduler names."""
    return list(EvalSettings.from_cfg(cfg).schedulers)


def checkpoint_paths(cfg: DictConfig) -> list:
    """``checkpoint`` as a list: [] (none), [path], or the members of a seed ensemble
    (``checkpoint=[run_a,run_b]``: ``rl`` acts greedily on the mean of their Q-values); every
    one must exist (a ``.pt`` file or a run directory)."""
    ckpt = cfg.get("checkpoint")
    if ckpt is None:
        return []
    paths = list(ckpt) if isinstance(ckpt, ListConfig | list | tuple) else [ckpt]
    if not paths:
        raise ConfigError("checkpoint: expected a path or a non-empty list of paths, got []")
    for p in paths:
        if not isinstance(p, str) or not Path(p).exists():
            raise ConfigError(f"checkpoint: file or run directory not found: {p!r}")
    return paths


def eval_problem(cfg: DictConfig, settings: EvalSettings) -> Problem:
    """The evaluation problem (its operator model samples on the CPU, so the folders do not
    depend on ``device``), with observation layout ``env.obs_mode`` (``rl`` runs with its
    checkpoint's)."""
    return problem_from_cfg(cfg, obs_mode=settings.obs_mode)


def obs_mode_overridden(task_overrides: list[str]) -> bool:
    """Whether the command line sets ``env.obs_mode`` (or swaps the ``env`` group)."""
    keys = [ov.lstrip("+~").partition("=")[0] for ov in task_overrides]
    return any(k in ("env.obs_mode", "env") for k in keys)


def plain_config(value):
    """A config node as plain Python (lists, dicts), anything else as it is."""
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True)
    return value
