"""Building environments from the Hydra configs (the same ones training and evaluation use)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf

from hrc_torchrl.assembly import Assembly, ConfigError, default_conf_dir
from hrc_torchrl.env import HRCSchedulingEnv, RewardConfig, StressConfig
from hrc_torchrl.operator_models import OperatorTimeModel, make_operator_model

SCENARIOS = ("low_variance", "high_variance", "bimodal", "stress", "measured")


def _group_choices(group: str) -> list[str]:
    return sorted(p.stem for p in (default_conf_dir() / group).glob("*.yaml"))


def compose_config(overrides: list[str] | None = None, config_name: str = "config") -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra overrides, outside a Hydra app."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    overrides = list(overrides or [])
    for ov in overrides:
        key, _, value = ov.partition("=")
        group = key.lstrip("+~")
        if group in ("scenario", "reward", "assembly") and value not in _group_choices(group):
            raise ConfigError(f"{group}={value!r}: unknown {group}; expected one of "
                              f"{_group_choices(group)}")
    if GlobalHydra.instance().is_initialized():
        return compose(config_name=config_name, overrides=overrides)
    with initialize_config_dir(config_dir=str(default_conf_dir()), version_base="1.3"):
        return compose(config_name=config_name, overrides=overrides)


def _plain(cfg: Any) -> dict:
    if cfg is None:
        return {}
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)


def assembly_from_cfg(cfg: DictConfig) -> Assembly:
    from hrc_torchrl.assembly import load_assembly

    path = cfg.get("env", {}).get("assembly_file")
    if path:
        return load_assembly(path)
    return Assembly.from_dict(_plain(cfg.assembly), source="assembly")


def make_env_from_cfg(
    cfg: DictConfig,
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    device: str | None = None,
    operator_model: OperatorTimeModel | None = None,
    allow_idle: bool = False,
    log_schedule: bool | None = None,
) -> HRCSchedulingEnv:
    """Build the env of a composed config; keyword arguments override ``cfg.env`` values."""
    env_cfg: Mapping[str, Any] = _plain(cfg.get("env"))
    scen = _plain(cfg.scenario)
    assembly = assembly_from_cfg(cfg)
    device = device or env_cfg.get("device", "cpu")
    model = operator_model or make_operator_model(assembly, scen.get("operator_model", {}),
                                                  device=device)
    return HRCSchedulingEnv(
        assembly, model,
        num_envs=num_envs if num_envs is not None else env_cfg.get("num_envs", 1),
        iterations=scen.get("iterations", 1),
        stress=StressConfig.from_cfg(scen.get("stress")),
        reward=RewardConfig.from_cfg(_plain(cfg.get("reward"))),
        obs_mode=env_cfg.get("obs_mode", "paper"),
        allow_idle=allow_idle,
        log_schedule=env_cfg.get("log_schedule", False) if log_schedule is None else log_schedule,
        device=device,
        seed=seed if seed is not None else cfg.get("seed", 0),
    )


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
    to the env constructor (``allow_idle``, ``operator_model``).
    """
    if scenario not in _group_choices("scenario"):
        raise ConfigError(f"scenario={scenario!r}: unknown scenario; expected one of "
                          f"{_group_choices('scenario')}")
    reward = reward or "auto"
    ctor = {k: env_overrides.pop(k) for k in ("allow_idle", "operator_model")
            if k in env_overrides}
    ovs = [f"scenario={scenario}", f"reward={reward}"]
    ovs += [f"env.{k}={'null' if v is None else v}" for k, v in env_overrides.items()]
    cfg = compose_config(ovs + list(overrides or []))
    return make_env_from_cfg(cfg, num_envs=num_envs, seed=seed, device=device, **ctor)
