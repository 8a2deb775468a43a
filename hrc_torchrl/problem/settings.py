"""Validated settings of the simulator: stress model (docs/model.md §4) and reward (docs/model.md §5).

Built from the Hydra config blocks ``scenario.stress`` and ``reward``; every invalid value raises
:class:`~hrc_torchrl.problem.assembly.ConfigError` naming the key and the value, at construction time.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hrc_torchrl.errors import ConfigError, check_minutes, check_number, short_repr

REWARD_KINDS = ("elapsed", "task_duration", "stress")
SHAPING_KINDS = ("none", "makespan")
OBS_MODES = ("paper", "extended", "planning", "adaptive", "hedged")
#: the layouts with the online pace estimate (``hedged``: its planning fields on the hedged
#: makespan estimate, docs/populations.md §6)
ADAPTIVE_OBS_MODES = ("adaptive", "hedged")
# Upper bounds that keep every float32 quantity of the simulator finite (see assembly.MAX_MINUTES).
MAX_STRESS_RATE = 1e3  # per minute; Λ saturates at 1 within a millisecond of work at this rate
MAX_CONSECUTIVE_RESTS = 10_000
MAX_BETA = 1e6


def _choice(where: str, value: Any, options: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in options:
        raise ConfigError(f"{where}: expected one of {list(options)}, got {short_repr(value)}")
    return value


def _mapping(where: str, cfg: Any) -> dict:
    if cfg is None:
        return {}
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{where}: expected a mapping of settings, got {short_repr(cfg)}")
    cfg = dict(cfg)
    bad = [k for k in cfg if not isinstance(k, str)]
    if bad:
        raise ConfigError(f"{where}: expected string keys, got {short_repr(bad)}")
    return cfg


def _settings_block(where: str, cfg: Any, cls) -> dict:
    """``cfg`` as a dict of the dataclass ``cls``'s fields; unknown keys are a ConfigError."""
    cfg = _mapping(where, cfg)
    unknown = set(cfg) - set(cls.__dataclass_fields__)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; expected "
                          f"{sorted(cls.__dataclass_fields__)}")
    return cfg


@dataclass(frozen=True)
class StressConfig:
    """Stress Λ ∈ [0, 1] (docs/model.md §4). ``rate`` λ per minute of assigned work; rest lasts
    ``rest_minutes`` and maps Λ to (1-η)Λ (``scale``) or max(0, Λ-η) (``subtract``)."""

    enabled: bool = False
    rate: float = 0.02
    source: str = "operator"  # operator | both
    rest_mode: str = "scale"  # scale | subtract
    eta: float = 0.1
    rest_minutes: float = 1.0
    threshold: float = 0.6
    max_consecutive_rests: int = 10
    allow_rest: bool = True

    @classmethod
    def from_cfg(cls, cfg: Mapping[str, Any] | None) -> StressConfig:
        cfg = _settings_block("scenario.stress", cfg, cls)
        enabled = cfg.get("enabled", False)
        if not isinstance(enabled, bool):
            raise ConfigError(f"scenario.stress.enabled: expected true/false, got "
                              f"{short_repr(enabled)}")
        allow_rest = cfg.get("allow_rest", True)
        if not isinstance(allow_rest, bool):
            raise ConfigError(f"scenario.stress.allow_rest: expected true/false, got "
                              f"{short_repr(allow_rest)}")
        mcr = cfg.get("max_consecutive_rests", 10)
        if (not isinstance(mcr, int) or isinstance(mcr, bool)
                or not 0 <= mcr <= MAX_CONSECUTIVE_RESTS):
            raise ConfigError("scenario.stress.max_consecutive_rests: expected an integer in "
                              f"[0, {MAX_CONSECUTIVE_RESTS}], got {short_repr(mcr)}")
        return cls(
            enabled=enabled,
            rate=check_number("scenario.stress.rate", cfg.get("rate", 0.02), positive=True,
                              maximum=MAX_STRESS_RATE),
            source=_choice("scenario.stress.source", cfg.get("source", "operator"),
                           ("operator", "both")),
            rest_mode=_choice("scenario.stress.rest_mode", cfg.get("rest_mode", "scale"),
                              ("scale", "subtract")),
            eta=check_number("scenario.stress.eta", cfg.get("eta", 0.1), positive=True, unit=True),
            rest_minutes=check_minutes("scenario.stress.rest_minutes",
                                       cfg.get("rest_minutes", 1.0)),
            threshold=check_number("scenario.stress.threshold", cfg.get("threshold", 0.6),
                                   unit=True),
            max_consecutive_rests=mcr,
            allow_rest=allow_rest,
        )

    @property
    def rest_enabled(self) -> bool:
        return self.enabled and self.allow_rest and self.max_consecutive_rests > 0


@dataclass(frozen=True)
class RewardConfig:
    """``elapsed``: r = -clock advance; ``task_duration``: r = -duration of the assigned task
    (rest: -rest length); ``stress``: ``base`` reward - β (Λ' - Λ*) 1{Λ' >= Λ*}.

    ``shaping="makespan"`` (beyond the paper) adds the potential-based term Φ(s') - Φ(s) with
    Φ = -(certainty-equivalent minutes left, :class:`~hrc_torchrl.sim.makespan_estimate.MakespanPotential`):
    every policy's return shifts by the same constant, so the optimal policy is unchanged."""

    kind: str = "elapsed"
    base: str = "elapsed"  # base reward of the `stress` kind
    beta: float = 100.0
    threshold: float = 0.6
    shaping: str = "none"

    @classmethod
    def from_cfg(cls, cfg: Mapping[str, Any] | None) -> RewardConfig:
        cfg = _settings_block("reward", cfg, cls)
        return cls(
            kind=_choice("reward.kind", cfg.get("kind", "elapsed"), REWARD_KINDS),
            base=_choice("reward.base", cfg.get("base", "elapsed"), ("elapsed", "task_duration")),
            beta=check_number("reward.beta", cfg.get("beta", 100.0), nonneg=True,
                              maximum=MAX_BETA),
            threshold=check_number("reward.threshold", cfg.get("threshold", 0.6), unit=True),
            shaping=_choice("reward.shaping", cfg.get("shaping", "none"), SHAPING_KINDS),
        )
