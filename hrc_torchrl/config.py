"""Building environments from the Hydra configs (the same ones training and evaluation use)."""

from __future__ import annotations

import dataclasses
import functools
import numbers
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from hrc_torchrl.errors import ConfigError, short_repr
from hrc_torchrl.problem.assembly import Assembly, default_conf_dir, load_assembly
from hrc_torchrl.problem.operator_models import (
    OperatorTimeModel,
    expected_durations,
    make_operator_model,
)
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.problem.settings import OBS_MODES, RewardConfig, StressConfig
from hrc_torchrl.sim import HRCSchedulingEnv
from hrc_torchrl.sim.gym_env import ENV_ID, FolderAssemblyEnv

SCENARIOS = ("low_variance", "high_variance", "bimodal", "stress", "measured")
# num_envs * iterations * tasks: the size of the operator-time table (4 bytes per entry), the
# largest state tensor; above this a typo (env.num_envs=10000000000) would try to allocate
# terabytes (or get the process OOM-killed) instead of failing clearly.
MAX_ENV_ENTRIES = 2**31


def _group_choices(group: str) -> list[str]:
    return sorted(p.stem for p in (default_conf_dir() / group).glob("*.yaml"))


def compose_config(overrides: list[str] | None = None, config_name: str = "config") -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra overrides, outside a Hydra app.

    An unknown scenario/reward/assembly, or an override that is not valid Hydra syntax, raises
    :class:`ConfigError` naming the override; unknown keys and groups raise Hydra's own
    ``ConfigCompositionException`` / ``MissingConfigException`` (which name them).
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    overrides = list(overrides or [])
    parser = OverridesParser.create()
    for ov in overrides:
        if not isinstance(ov, str):
            raise ConfigError(f"override {short_repr(ov)}: expected a string 'key=value'")
        try:
            parser.parse_overrides([ov])
        except OverrideParseException as exc:
            raise ConfigError(f"override {ov!r} is not valid Hydra syntax: "
                              f"{str(exc).splitlines()[0]}") from None
        key, _, value = ov.partition("=")
        group = key.lstrip("+~")
        if group in ("scenario", "reward") and value not in _group_choices(group):
            raise ConfigError(f"{group}={value!r}: unknown {group}; expected one of "
                              f"{_group_choices(group)}")
    if GlobalHydra.instance().is_initialized():
        return compose(config_name=config_name, overrides=overrides)
    with initialize_config_dir(config_dir=str(default_conf_dir()), version_base="1.3"):
        return compose(config_name=config_name, overrides=overrides)


def _plain(cfg: Any, where: str = "config") -> dict:
    if cfg is None:
        return {}
    if isinstance(cfg, DictConfig):
        try:
            return OmegaConf.to_container(cfg, resolve=True)
        except OmegaConfBaseException as exc:  # a bad ${...} interpolation
            raise ConfigError(f"{where}: cannot resolve the config ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0]})") from None
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{where}: expected a mapping of settings, got {short_repr(cfg)}")
    return dict(cfg)


def assembly_from_cfg(cfg: DictConfig) -> Assembly:
    """The one way to choose an assembly: ``assembly=<name>`` (``conf/assemblies/<name>.yaml``),
    ``assembly=<path>.yaml`` (any file), or an inline mapping in the config (as
    :meth:`~hrc_torchrl.problem.assembly.Assembly.from_dict` reads it)."""
    value = cfg.get("assembly", "folder")
    if isinstance(value, str) and value:
        return load_assembly(value)
    if isinstance(value, DictConfig | Mapping):
        return Assembly.from_dict(_plain(value, "assembly"), source="assembly")
    raise ConfigError(f"assembly: expected the name of a file in conf/assemblies/, a path to an "
                      f"assembly YAML, or a mapping, got {short_repr(value)}")


def _positive_int(key: str, v: Any) -> int:
    if not isinstance(v, numbers.Integral) or isinstance(v, bool) or v < 1:
        raise ConfigError(f"{key}: expected a positive integer, got {short_repr(v)}")
    return int(v)


def _bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{key}: expected true/false, got {short_repr(v)}")
    return v


def _device(key: str, v: Any) -> torch.device:
    if not isinstance(v, (str, torch.device)):
        raise ConfigError(f"{key}: expected a device name such as 'cpu' or 'cuda', got "
                          f"{short_repr(v)}")
    try:
        dev = torch.device(v)
    except (RuntimeError, ValueError, TypeError):
        raise ConfigError(f"{key}: not a torch device: {short_repr(v)} (expected 'cpu', 'cuda' "
                          "or 'cuda:<index>')") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{key}: {str(dev)!r} requested but CUDA is not available")
    return dev


def _seed(key: str, v: Any) -> int:
    # the range torch.Generator.manual_seed accepts
    if (not isinstance(v, numbers.Integral) or isinstance(v, bool)
            or not -(2**63) <= v < 2**64):
        raise ConfigError(f"{key}: expected an integer seed in [-2**63, 2**64), got "
                          f"{short_repr(v)}")
    return int(v)


def problem_from_cfg(cfg: DictConfig, *, obs_mode: str | None = None,
                     device: torch.device | str = "cpu") -> Problem:
    """The typed :class:`~hrc_torchrl.problem.problem.Problem` of a composed config (assembly,
    the scenario's operator model, iterations, stress, reward, observation mode; ``obs_mode``
    overrides ``env.obs_mode``; ``device``: where the operator model samples). Every value is validated here: a bad one raises
    :class:`~hrc_torchrl.errors.ConfigError` (or ``AssemblyError``) naming the key."""
    env_cfg: Mapping[str, Any] = _plain(cfg.get("env"), "env")
    scen = _plain(cfg.get("scenario"), "scenario")
    assembly = assembly_from_cfg(cfg)
    iterations = _positive_int("scenario.iterations", scen.get("iterations", 1))
    if obs_mode is None:
        obs_mode = env_cfg.get("obs_mode", "paper")
    if not isinstance(obs_mode, str) or obs_mode not in OBS_MODES:
        raise ConfigError(f"env.obs_mode: expected one of {list(OBS_MODES)}, got "
                          f"{short_repr(obs_mode)}")
    stress = StressConfig.from_cfg(scen.get("stress"))
    reward = RewardConfig.from_cfg(_plain(cfg.get("reward"), "reward"))
    model = make_operator_model(assembly, scen.get("operator_model", {}), device=device)
    # the makespan estimate (shaping, planning observation) uses the scenario's true expectation
    needs = reward.shaping != "none" or obs_mode == "planning"
    means = tuple(expected_durations(model)) if needs else None
    return Problem(assembly, model, iterations=iterations, stress=stress, reward=reward,
                   obs_mode=obs_mode, expected_means=means,
                   scenario=str(scen.get("name", "custom")),
                   waiting=_bool("env.waiting", env_cfg.get("waiting", False)))


def make_env_from_cfg(
    cfg: DictConfig,
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    device: str | None = None,
    operator_model: OperatorTimeModel | None = None,
    log_schedule: bool | None = None,
) -> HRCSchedulingEnv:
    """Build the env of a composed config; keyword arguments override ``cfg.env`` values.

    Every value is validated before anything is allocated: a bad one raises
    :class:`~hrc_torchrl.errors.ConfigError` (or ``AssemblyError``) naming the key.
    ``operator_model`` replaces the scenario's sampler (e.g. a bank of evaluation folders); the
    makespan estimate keeps the scenario's expectation.
    """
    env_cfg: Mapping[str, Any] = _plain(cfg.get("env"), "env")
    n = _positive_int("num_envs", num_envs) if num_envs is not None else \
        _positive_int("env.num_envs", env_cfg.get("num_envs", 1))
    dev = _device("device", device) if device else _device("env.device",
                                                           env_cfg.get("device", "cpu"))
    log = _bool("log_schedule", log_schedule) if log_schedule is not None else \
        _bool("env.log_schedule", env_cfg.get("log_schedule", False))
    if seed is None:
        seed = cfg.get("seed", 0)
    seed = None if seed is None else _seed("seed", seed)  # None: a random seed
    problem = problem_from_cfg(cfg, device=dev)
    T, iterations, stress = problem.assembly.num_tasks, problem.iterations, problem.stress
    entries = n * iterations * T
    if log:
        entries = max(entries, n * (iterations * (T + stress.max_consecutive_rests) + 1) * 5)
    if entries > MAX_ENV_ENTRIES:
        raise ConfigError(
            f"num_envs={n} x scenario.iterations={iterations} x {T} tasks needs "
            f"{entries:.3g} state entries, more than {MAX_ENV_ENTRIES} (2**31); use fewer "
            "parallel envs (env.num_envs, train.eval_episodes, ...) or fewer iterations")
    if operator_model is not None:
        problem = dataclasses.replace(problem, operator_model=operator_model)
    return HRCSchedulingEnv(problem, num_envs=n, seed=seed, device=dev, log_schedule=log)


def make_env(
    scenario: str = "high_variance",
    num_envs: int = 1,
    seed: int | None = 0,
    device: str = "cpu",
    reward: str | None = None,
    overrides: list[str] | None = None,
    **env_overrides: Any,
) -> HRCSchedulingEnv:
    """Build ``HRCSchedulingEnv`` for a named scenario from ``conf/``.

    ``reward`` defaults to ``auto``: the scenario's ``default_reward`` (``stress`` for the stress
    scenario, ``elapsed`` otherwise).
    ``overrides`` are raw Hydra overrides (``["scenario.stress.eta=0.2"]``); other keyword
    arguments set ``env.<key>`` (``obs_mode="extended"``, ``log_schedule=True``, ...) or are passed
    to the env constructor (``operator_model``).
    """
    if scenario not in _group_choices("scenario"):
        raise ConfigError(f"scenario={scenario!r}: unknown scenario; expected one of "
                          f"{_group_choices('scenario')}")
    reward = reward or "auto"
    ctor = {k: env_overrides.pop(k) for k in ("operator_model",) if k in env_overrides}
    ovs = [f"scenario={scenario}", f"reward={reward}"]
    ovs += [f"env.{k}={'null' if v is None else v}" for k, v in env_overrides.items()]
    cfg = compose_config(ovs + list(overrides or []))
    return make_env_from_cfg(cfg, num_envs=num_envs, seed=seed, device=device, **ctor)


# ---- entry-point guards (used by every Hydra app before anything is written) -------------------
def refuse_unknown_appended_keys(cfg: DictConfig, task_overrides: list[str],
                                 config_name: str = "config") -> None:
    """Hydra's ``+key=value`` adds a key the config does not have, so a typo (``+optim.lrr=0.01``)
    would otherwise run with rc 0 and the typo ignored. Every appended key must be a config group
    (``+experiment=tuned``) or exist in the config composed without the appended keys; else a
    :class:`ConfigError` names the override and the keys its section does have."""
    appended = [ov for ov in task_overrides if ov.startswith("+") and not ov.startswith("++")]
    if not appended:
        return
    groups = {p.name for p in default_conf_dir().iterdir() if p.is_dir()}
    base = None
    for ov in appended:
        key = ov[1:].partition("=")[0]
        if key in groups or key.split("@")[0] in groups:
            continue
        if base is None:
            rest = [o for o in task_overrides if o not in appended]
            base = compose_config(rest, config_name=config_name)
        if OmegaConf.select(base, key, default=_MISSING) is _MISSING:
            parent, _, leaf = key.rpartition(".")
            node = OmegaConf.select(base, parent) if parent else base
            known = sorted(node.keys()) if isinstance(node, DictConfig) else []
            where = f"section {parent!r}" if parent else "the config"
            raise ConfigError(f"override {ov!r}: unknown key {key!r} ({where} has "
                              f"{known}); drop the '+' to set an existing key")


_MISSING = object()
_HYDRA_STUBS = {".hydra"}


def discard_stub_run_dir(run_dir: str | Path) -> bool:
    """Remove ``run_dir`` if it holds only what Hydra writes before the app runs (``.hydra/`` and
    empty ``*.log`` files), so that a refused run, or a resume that continues in the original run
    directory, leaves nothing behind. Returns whether it was removed; a directory holding
    anything else is never touched."""
    import shutil

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return False
    for p in run_dir.iterdir():
        if p.name in _HYDRA_STUBS and p.is_dir():
            continue
        if p.suffix == ".log" and p.is_file() and p.stat().st_size == 0:
            continue
        return False
    shutil.rmtree(run_dir)
    return True


# ---- run directory names -----------------------------------------------------------------------
def assembly_label(value: Any) -> str:
    """A short name for an ``assembly`` config value, for run directory names: the name in
    ``conf/assemblies/``, the stem of a YAML path, or an inline mapping's ``name`` (``custom``
    without one); characters other than letters, digits, ``.``, ``_`` and ``-`` become ``_``."""
    import re

    if isinstance(value, str):
        p = Path(value)
        name = p.stem if p.suffix in (".yaml", ".yml") else p.name
    elif isinstance(value, DictConfig | Mapping):
        name = value.get("name")
    else:
        name = None
    return re.sub(r"[^A-Za-z0-9._-]", "_", str(name)) if name else "custom"


# ${assembly_name:${assembly}} in conf/config.yaml's hydra.run.dir / hydra.sweep.subdir
OmegaConf.register_new_resolver("assembly_name", assembly_label, replace=True)


# ---- the Gymnasium env of a named scenario (the registered entry point) -----------------------
@functools.lru_cache(maxsize=32)
def _scenario_problem(scenario: str, reward: str | None, obs_mode: str,
                      overrides: tuple[str, ...]) -> Problem:
    # Composing Hydra configs takes tens of ms; a vector of thousands of envs shares one result.
    # Every part is immutable or stateless (operator models keep no state between samples).
    cfg = compose_config([f"scenario={scenario}", f"reward={reward or 'auto'}", *overrides])
    return problem_from_cfg(cfg, obs_mode=obs_mode, device="cpu")


def make_folder_env(
    scenario: str = "high_variance",
    reward: str | None = None,
    obs_mode: str = "paper",
    overrides: list[str] | tuple[str, ...] | None = None,
    *,
    operator_model: OperatorTimeModel | None = None,
    invalid_action: str = "terminate",
    render_mode: str | None = None,
) -> FolderAssemblyEnv:
    """:class:`FolderAssemblyEnv` of a named scenario from ``conf/`` (the registered entry point:
    ``gymnasium.make("hrc_torchrl/FolderAssembly-v0", scenario=..., ...)`` passes these).

    Args:
        scenario: a ``conf/scenario`` name (``low_variance``, ``high_variance``, ``bimodal``,
            ``stress``, ``measured``).
        reward: a ``conf/reward`` name; ``None`` = the scenario's default (``reward=auto``).
        obs_mode: ``"paper"`` or ``"extended"``.
        overrides: raw Hydra overrides, e.g. ``["scenario.stress.eta=0.2"]``.
        operator_model: replaces the scenario's operator time model (e.g. an
            :class:`~hrc_torchrl.problem.operator_models.OperatorTimeBank` for common random
            numbers).
        invalid_action, render_mode: as :class:`FolderAssemblyEnv`.
    """
    if not isinstance(obs_mode, str):
        raise ConfigError(f"obs_mode: expected 'paper' or 'extended', got {short_repr(obs_mode)}")
    if overrides is not None and not isinstance(overrides, list | tuple):
        raise ConfigError(f"overrides: expected a list of 'key=value' strings, got "
                          f"{short_repr(overrides)}")
    problem = _scenario_problem(scenario, reward, obs_mode, tuple(overrides or ()))
    if operator_model is not None:
        problem = dataclasses.replace(problem, operator_model=operator_model)
    return FolderAssemblyEnv(problem, invalid_action=invalid_action, render_mode=render_mode)



def register_envs() -> None:
    """Register ``"hrc_torchrl/FolderAssembly-v0"`` (:func:`make_folder_env`) with Gymnasium
    (idempotent; ``import hrc_torchrl`` does it)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="hrc_torchrl.config:make_folder_env")


def split_cli_args(argv: Sequence[str], keys: Mapping[str, str | None]
                   ) -> tuple[dict[str, str | None], list[str]]:
    """Split ``key=value`` command-line arguments into the command's own ``keys`` (their
    defaults filled in) and the rest, which are Hydra overrides (``scenario=...``). An argument
    without ``=`` is a :class:`ConfigError` naming it."""
    opts, overrides = dict(keys), []
    for arg in argv:
        key, eq, value = arg.partition("=")
        if not eq:
            raise ConfigError(f"argument {arg!r}: expected key=value (keys: {list(keys)} or a "
                              "Hydra override such as scenario=high_variance)")
        if key in keys:
            opts[key] = value
        else:
            overrides.append(arg)
    return opts, overrides
