"""The decision problem as one typed object: what both simulators (batched and Gymnasium) take.

A :class:`Problem` is built once from the configuration (:func:`hrc_torchrl.config.problem_from_cfg`)
and never reads Hydra config itself: the assembly (tasks, agents, cobot times, precedence), the
operator time model (a sampler of operator durations), the number of folders per episode, the
stress model (docs/model.md §4), the reward (§5) and the observation layout (§3).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hrc_torchrl.errors import ConfigError, short_repr
from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import OperatorTimeBank, OperatorTimeModel
from hrc_torchrl.problem.pace import PacePrior
from hrc_torchrl.problem.settings import ADAPTIVE_OBS_MODES, OBS_MODES, RewardConfig, StressConfig


@dataclass(frozen=True)
class Problem:
    """One configured problem.

    - ``assembly``: the validated folder (``T`` tasks);
    - ``operator_model``: draws operator durations ``[*shape, T]`` in minutes (NaN where the
      operator cannot do a task); the env is given it, never builds one;
    - ``iterations``: folders per episode ``I`` (1 in setup 1, 15 in the stress setup);
    - ``stress``, ``reward``: the rules' settings; ``obs_mode``: ``paper`` | ``extended`` |
      ``planning`` | ``adaptive``;
    - ``expected_means``: the operator's expected duration per task (minutes, length ``T``) for
      the certainty-equivalent makespan estimate (shaping, planning observation), or None: the
      operator model's nominal means;
    - ``scenario``: the scenario's name (reporting only);
    - ``waiting``: whether action 0 inside an iteration means "wait" (the agent being decided
      for idles until the next completion; docs/model.md §3, docs/waiting.md). False: the
      paper's MDP, where an agent with an available task must take one;
    - ``fatigue``: the operator's durations are multiplied by ``exp(fatigue * Λ)`` at assignment
      (docs/populations.md §2); None (the default) takes the operator model's ``fatigue``
      (0 for a model without one);
    - ``pace_prior``: the prior of the online pace estimate of ``obs_mode="adaptive"``
      (:class:`~hrc_torchrl.problem.pace.PacePrior`); None: built from ``operator_model``.

    An invalid ``iterations``, ``obs_mode`` or ``waiting`` raises :class:`~hrc_torchrl.errors.ConfigError`.
    Build a variant with :func:`dataclasses.replace` (e.g. another ``operator_model``: a bank of
    evaluation folders).
    """

    assembly: Assembly
    operator_model: OperatorTimeModel
    iterations: int = 1
    stress: StressConfig = StressConfig()
    reward: RewardConfig = RewardConfig()
    obs_mode: str = "paper"
    expected_means: tuple[float, ...] | None = None
    scenario: str = "custom"
    waiting: bool = False
    fatigue: float | None = None
    pace_prior: PacePrior | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.waiting, bool):
            raise ConfigError(f"env.waiting: expected true or false, got "
                              f"{short_repr(self.waiting)}")
        if not isinstance(self.obs_mode, str) or self.obs_mode not in OBS_MODES:
            raise ConfigError(f"obs_mode: expected one of {list(OBS_MODES)}, got "
                              f"{short_repr(self.obs_mode)}")
        if (not isinstance(self.iterations, int) or isinstance(self.iterations, bool)
                or self.iterations < 1):
            raise ConfigError(f"iterations: expected a positive integer, got "
                              f"{short_repr(self.iterations)}")
        # resolved here so that a variant on a bank of folders (dataclasses.replace) keeps them
        if self.fatigue is None:
            object.__setattr__(self, "fatigue", float(getattr(self.operator_model, "fatigue", 0.0)))
        if self.obs_mode in ADAPTIVE_OBS_MODES and self.pace_prior is None:
            if isinstance(self.operator_model, OperatorTimeBank):
                raise ConfigError(f"obs_mode={self.obs_mode}: the pace estimate's prior comes from "
                                  "the scenario's operator model; build the Problem with it first, "
                                  "then replace the model by the bank of folders")
            object.__setattr__(self, "pace_prior",
                               PacePrior.from_model(self.operator_model, self.iterations))
        if self.expected_means is not None and len(self.expected_means) != self.assembly.num_tasks:
            raise ConfigError(f"expected_means: expected {self.assembly.num_tasks} entries (one "
                              f"per task), got {len(self.expected_means)}")

    @property
    def obs_layout(self) -> dict[str, slice]:
        """Field name -> slice of the observation vector, in order (docs/model.md Table I; the
        ``extended`` and ``planning`` fields follow). Widths: ``cobot_done`` Tc,
        ``operator_done`` To, ``cobot_busy`` Tc+1, ``operator_busy`` To+1, ``cobot_times`` Tc,
        ``stress`` 1, ``agent`` 2; extended: ``busy_elapsed`` 2, ``iteration_clock`` 1,
        ``iteration_index`` 1, ``at_boundary`` 1; planning: ``candidate_regret`` T,
        ``minutes_left`` 1; adaptive: the planning fields (computed on this operator's expected
        times) and ``pace`` 2 (posterior mean and sd of the log pace), ``pace_count`` 1; hedged:
        the adaptive fields, the planning ones on the hedged estimate. With rests (the stress
        setup's rest model), the planning, adaptive and hedged layouts end with ``stress_gain`` 1:
        the next folder's expected stress gain on the layout's expected times (what the
        anticipating rest rule adds to Λ)."""
        asm = self.assembly
        tc, to = len(asm.cobot_tasks), len(asm.operator_tasks)
        widths = {"cobot_done": tc, "operator_done": to, "cobot_busy": tc + 1,
                  "operator_busy": to + 1, "cobot_times": tc, "stress": 1, "agent": 2}
        if self.obs_mode in ("extended", "planning", *ADAPTIVE_OBS_MODES):
            widths.update(busy_elapsed=2, iteration_clock=1, iteration_index=1, at_boundary=1)
        if self.obs_mode in ("planning", *ADAPTIVE_OBS_MODES):
            widths.update(candidate_regret=asm.num_tasks, minutes_left=1)
        if self.obs_mode in ADAPTIVE_OBS_MODES:
            widths.update(pace=2, pace_count=1)
        if self.obs_mode in ("planning", *ADAPTIVE_OBS_MODES) and self.stress.rest_enabled:
            widths.update(stress_gain=1)
        layout, start = {}, 0
        for name, w in widths.items():
            layout[name] = slice(start, start + w)
            start += w
        return layout
