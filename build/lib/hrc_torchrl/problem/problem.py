"""The decision problem as one typed object: what both simulators (batched and Gymnasium) take.

A :class:`Problem` is built once from the configuration (:func:`hrc_torchrl.config.problem_from_cfg`)
and never reads Hydra config itself: the assembly (tasks, agents, cobot times, precedence), the
operator time model (a sampler of operator durations), the number of folders per episode, the
stress model (docs/model.md §4), the reward (§5) and the observation layout (§3).
"""

from __future__ import annotations

from dataclasses import dataclass

from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import OperatorTimeModel
from hrc_torchrl.problem.settings import OBS_MODES, RewardConfig, StressConfig


@dataclass(frozen=True)
class Problem:
    """One configured problem.

    - ``assembly``: the validated folder (``T`` tasks);
    - ``operator_model``: draws operator durations ``[*shape, T]`` in minutes (NaN where the
      operator cannot do a task); the env is given it, never builds one;
    - ``iterations``: folders per episode ``I`` (1 in setup 1, 15 in the stress setup);
    - ``stress``, ``reward``: the rules' settings; ``obs_mode``: ``paper`` | ``extended`` |
      ``planning``;
    - ``expected_means``: the operator's expected duration per task (minutes, length ``T``) for
      the certainty-equivalent makespan estimate (shaping, planning observation), or None when
      neither is used;
    - ``scenario``: the scenario's name (reporting only).
    """

    assembly: Assembly
    operator_model: OperatorTimeModel
    iterations: int = 1
    stress: StressConfig = StressConfig()
    reward: RewardConfig = RewardConfig()
    obs_mode: str = "paper"
    expected_means: tuple[float, ...] | None = None
    scenario: str = "custom"

    def __post_init__(self) -> None:
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode: expected one of {list(OBS_MODES)}, got {self.obs_mode!r}")
        if self.iterations < 1:
            raise ValueError(f"iterations: expected a positive integer, got {self.iterations!r}")
