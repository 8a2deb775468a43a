"""Operator time models (docs/model.md §2): batched samplers of the operator's task durations.

A model is an object the environment is *given* (not code inside ``reset``). Every model returns
durations in **minutes** for all tasks of the assembly, shape ``[*batch, T]`` float32, on the
model's device, NaN where the operator cannot do the task. Randomness comes only from the
``torch.Generator`` passed to :meth:`OperatorTimeModel.sample` (the env's generator), so a seed
fixes every draw.

Models:
- ``gaussian``: N(mean_i, sigma) (``sigma_mode=absolute``) or N(mean_i, sigma*mean_i)
  (``relative``), truncated below at ``truncate_frac * mean_i`` (a truncated distribution, sampled
  by inverse CDF, not a clip). ``sigma=0`` gives the nominal times exactly.
- ``bimodal``: ``gaussian`` for every task, except one task drawn from the mixture
  ``(1-p) N(mean, mixture_sigma) + p N(mean + shift, mixture_sigma)`` (each component truncated at
  ``truncate_frac * mean``).
- ``lognormal``: per-task lognormal matching the measured mean and sd (``measured`` scenario).
- ``population``: hierarchical log-normal of a population of operators (:class:`PopulationTimeModel`,
  docs/populations.md): an operator effect per episode, a folder (day) effect per iteration,
  learning across folders towards a floor and a task-level log-sd.
- :class:`OperatorTimeBank`: replays pre-sampled times (common random numbers in evaluation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from hrc_torchrl.errors import (
    MAX_MINUTES,
    MIN_MINUTES,
    ConfigError,
    check_minutes,
    check_number,
    short_repr,
)
from hrc_torchrl.problem.assembly import Assembly


class OperatorTimeModel:
    """Base class. Subclasses implement :meth:`_sample_valid` for the operator-feasible tasks."""

    def __init__(self, assembly: Assembly, device: torch.device | str = "cpu"):
        self.assembly = assembly
        self.device = torch.device(device)
        self.op_idx = torch.tensor(assembly.operator_tasks, dtype=torch.long)
        self.means = torch.tensor(assembly.operator_means(), dtype=torch.float64)

    def to(self, device: torch.device | str) -> OperatorTimeModel:
        self.device = torch.device(device)
        return self

    def sample(self, shape: tuple[int, ...], generator: torch.Generator | None) -> torch.Tensor:
        """Durations ``[*shape, T]`` float32 (minutes), NaN where the operator cannot do a task."""
        out = torch.full((*shape, self.assembly.num_tasks), math.nan, dtype=torch.float64,
                         device=self.device)
        out[..., self.op_idx.to(self.device)] = self._sample_valid(tuple(shape), generator)
        return out.to(torch.float32)

    def _sample_valid(self, shape: tuple[int, ...], generator) -> torch.Tensor:
        raise NotImplementedError

    def expected_times(self) -> torch.Tensor:
        """Nominal operator times ``[T]`` (the means; NaN where not feasible)."""
        return self.means.to(torch.float32)


def expected_durations(model: OperatorTimeModel, *, samples: int = 20_000,
                       seed: int = 25_000) -> list[float]:
    """Monte Carlo mean ``[T]`` (minutes, NaN where the operator cannot work) of the operator's
    durations under ``model``: the true expectation, which differs from the nominal means for a
    skewed model (``bimodal``: task 14 is 0.1 min longer on average) and slightly for the
    truncated normals. Uses its own generator (``seed``): no caller's random stream moves."""
    gen = torch.Generator(device=model.device).manual_seed(int(seed))
    return model.sample((samples,), gen).double().mean(0).cpu().tolist()


def sample_folders(model: OperatorTimeModel, episodes: int, iterations: int, seed: int
                   ) -> torch.Tensor:
    """The one folder sampler: operator times ``[episodes, iterations, T]`` (minutes, NaN where
    the operator cannot do a task) drawn from ``model`` on its device with a ``torch.Generator``
    seeded by ``seed``. Evaluation, training's validation and the baselines' sample averages all
    draw their folders here, so the same seed gives the same folders everywhere."""
    if not (isinstance(episodes, int) and not isinstance(episodes, bool) and episodes >= 1):
        raise ValueError(f"episodes: expected a positive integer, got {episodes!r}")
    gen = torch.Generator(device=model.device).manual_seed(int(seed))
    return model.sample((episodes, int(iterations)), gen)


def truncated_normal(mean: torch.Tensor, sd: torch.Tensor, low: torch.Tensor, shape, generator,
                     device) -> torch.Tensor:
    """Samples of N(mean, sd) truncated to ``[low, inf)``, by inverse CDF, in float64.

    ``mean``, ``sd``, ``low`` broadcast against ``[*shape, K]``; ``sd == 0`` gives ``mean``.
    """
    mean, sd, low = (x.to(device=device, dtype=torch.float64) for x in (mean, sd, low))
    u = torch.rand((*shape, mean.shape[-1]), generator=generator, device=device,
                   dtype=torch.float64)
    safe_sd = torch.where(sd > 0, sd, torch.ones_like(sd))
    p_low = torch.special.ndtr((low - mean) / safe_sd)
    # Keep u strictly inside (p_low, 1) so ndtri stays finite.
    q = p_low + (1.0 - p_low) * u
    q = q.clamp(min=torch.finfo(torch.float64).tiny, max=1.0 - 1e-16)
    x = mean + safe_sd * torch.special.ndtri(q)
    x = torch.maximum(x, low)  # guards the last ulp of rounding only
    return torch.where(sd > 0, x, mean.expand_as(x))


class GaussianTimeModel(OperatorTimeModel):
    def __init__(self, assembly: Assembly, sigma: float, sigma_mode: str = "absolute",
                 truncate_frac: float = 0.1, device="cpu"):
        super().__init__(assembly, device)
        self.sigma, self.sigma_mode, self.truncate_frac = sigma, sigma_mode, truncate_frac
        m = self.means[self.op_idx]
        self._mean = m
        self._sd = m * sigma if sigma_mode == "relative" else torch.full_like(m, sigma)
        self._low = m * truncate_frac

    def _sample_valid(self, shape, generator):
        return truncated_normal(self._mean, self._sd, self._low, shape, generator, self.device)


class BimodalTimeModel(GaussianTimeModel):
    def __init__(self, assembly: Assembly, sigma: float, mixture_task: int, mixture_prob: float,
                 mixture_shift: float, mixture_sigma: float, sigma_mode: str = "absolute",
                 truncate_frac: float = 0.1, device="cpu"):
        super().__init__(assembly, sigma, sigma_mode, truncate_frac, device)
        idx = assembly.index_of(mixture_task)
        if not assembly.tasks[idx].operator_ok:
            raise ConfigError(f"scenario.operator_model.mixture_task: task {mixture_task} cannot be done by "
                              "the operator; expected an operator-feasible task")
        self.mixture_pos = int((self.op_idx == idx).nonzero()[0, 0])
        self.mixture_prob, self.mixture_shift = mixture_prob, mixture_shift
        self.mixture_sigma = mixture_sigma

    def _sample_valid(self, shape, generator):
        x = super()._sample_valid(shape, generator)
        j = self.mixture_pos
        mean, low = self._mean[j:j + 1], self._low[j:j + 1]
        sd = torch.full_like(mean, self.mixture_sigma)
        slow = torch.rand(shape, generator=generator, device=self.device,
                          dtype=torch.float64) < self.mixture_prob
        base = truncated_normal(mean, sd, low, shape, generator, self.device)[..., 0]
        shifted = truncated_normal(mean + self.mixture_shift, sd, low, shape, generator,
                                   self.device)[..., 0]
        x[..., j] = torch.where(slow, shifted, base)
        return x


class LognormalTimeModel(OperatorTimeModel):
    """Per-task lognormal with the measured mean and sd (``sd`` missing -> ``measured_sd_default``)."""

    def __init__(self, assembly: Assembly, device="cpu"):
        super().__init__(assembly, device)
        m = self.means[self.op_idx]
        s = torch.tensor(assembly.operator_sds(), dtype=torch.float64)[self.op_idx]
        var_log = torch.log1p((s / m) ** 2)
        self._mu = torch.log(m) - 0.5 * var_log
        self._sigma = var_log.sqrt()

    def _sample_valid(self, shape, generator):
        z = torch.randn((*shape, self._mu.shape[0]), generator=generator, device=self.device,
                        dtype=torch.float64)
        return torch.exp(self._mu.to(self.device) + self._sigma.to(self.device) * z)


class OperatorTimeBank(OperatorTimeModel):
    """Replays fixed times ``[E, I, T]``: successive ``sample((n, I))`` calls return the next ``n``
    episodes. Used for common-random-number evaluation (every scheduler sees the same folders)."""

    def __init__(self, assembly: Assembly, times: torch.Tensor, device="cpu"):
        super().__init__(assembly, device)
        if times.dim() != 3 or times.shape[-1] != assembly.num_tasks:
            raise ValueError(f"OperatorTimeBank: expected times of shape [E, I, {assembly.num_tasks}]"
                             f", got {tuple(times.shape)}")
        op = times[..., self.op_idx]
        bad = ~torch.isfinite(op) | (op < 0)
        if bool(bad.any()):
            e, i, k = (int(x) for x in bad.nonzero()[0])
            task = assembly.tasks[int(self.op_idx[k])].id
            raise ValueError(f"OperatorTimeBank: operator time of task {task} (episode {e}, "
                             f"iteration {i}) is {float(op[e, i, k])!r}; expected a finite "
                             "non-negative number of minutes")
        self.times = times.to(torch.float32)
        self.cursor = 0

    def sample(self, shape, generator):
        n, iters = shape
        if iters != self.times.shape[1]:
            raise ValueError(f"OperatorTimeBank holds {self.times.shape[1]} iterations per episode, "
                             f"asked for {iters}")
        if self.cursor + n > self.times.shape[0]:
            raise ValueError(f"OperatorTimeBank exhausted: {self.times.shape[0]} episodes, "
                             f"{self.cursor} used, {n} more asked")
        out = self.times[self.cursor:self.cursor + n].to(self.device)
        self.cursor += n
        return out


# ---- population -----------------------------------------------------------------------------------
POPULATION_DEFAULTS: dict[str, Any] = {
    "task_means": None,       # {task id: minutes}; unlisted tasks: the assembly's operator_mean
    "task_log_sd": 0.12,      # common task-level log-sd, or {task id: log-sd} (unlisted: 0.12)
    "sd_operator": 0.10,      # log-sd of the operator effect u (one operator per episode)
    "sd_folder": 0.08,        # log-sd of the folder (day) effect v (one per iteration)
    "sd_operator_task": 0.05,  # log-sd of the operator x task effect w (one per operator, task)
    "learning_slope": -0.01,  # d log(time) / d folder at experience 0 (about 1 % faster per folder)
    "learning_floor": 0.75,   # time after unlimited practice, as a fraction of the time at 0
    "experience": [0.0, 20.0],  # starting experience f (folders), uniform on this range
    "fatigue": 0.0,           # exp(fatigue * stress) factor, applied by the env at assignment
    "interruption_rate": 0.0,  # probability that one operator task execution is interrupted
    "interruption_minutes": 1.0,  # mean extra minutes of an interruption (exponential)
}
MAX_LOG_SD = 1.0          # a factor e per sd: far beyond any recorded spread
MAX_EXPERIENCE = 1e4      # folders
MAX_FATIGUE = 10.0
MAX_INTERRUPTION_RATE = 0.5  # an interruption is the exception, not the rule
MAX_INTERRUPTION_MINUTES = 60.0


class PopulationTimeModel(OperatorTimeModel):
    """Hierarchical log-normal durations of a population of operators (docs/populations.md).

    For episode row ``e`` (``shape[0]``: one operator per episode), iteration ``i`` (``shape[1]``:
    the folders of the episode, in order) and operator task ``k``::

        log d[e, i, k] = log m_k - s_k^2/2 + u_e + w[e, k] + v[e, i] + L(f_e + i) + s_k z[e, i, k]
        u_e ~ N(0, sd_operator^2)   w[e, k] ~ N(0, sd_operator_task^2)   v[e, i] ~ N(0, sd_folder^2)
        z ~ N(0, 1)
        d[e, i, k] += b[e, i, k] x[e, i, k]     (optional interruptions, off by default)
        b ~ Bernoulli(interruption_rate)   x ~ Exponential(mean interruption_minutes)
        f_e ~ U[experience[0], experience[1]]
        L(n) = log(floor + (1 - floor) exp(-rate n)),   rate = -learning_slope / (1 - floor)

    ``m_k`` (``task_means``, minutes) is the **mean** duration of an average operator (``u = 0``,
    ``w = 0``) on an average day (``v = 0``) at experience 0 (``L = 0``); its median is
    ``m_k exp(-s_k^2 / 2)``. ``w`` is the operator's own profile over the tasks (one is quicker
    than its pace at task 3, slower at task 7), fixed for the episode like ``u``. ``L`` starts at
    0 with slope ``learning_slope`` per folder and tends to ``log(floor)``. An interruption (a
    dropped part, a question, a fetch: a heavy right tail that the log-normal has not) adds its
    minutes to one execution and says nothing about the operator's pace. Within one folder the
    log-durations of two tasks have correlation ``(sd_operator^2 + sd_folder^2) / (sd_operator^2
    + sd_folder^2 + sd_operator_task^2 + s_k s_l)`` across the population (0.49 with the
    defaults) and ``sd_folder^2 / (sd_folder^2 + s_k s_l)`` for one operator (0.31).

    The generator is consumed in a fixed order whatever the parameter values (``u`` ``[E]``, ``f``
    ``[E]``, ``v`` ``[E, I]``, ``z`` ``[E, I, K]``, then ``w`` ``[E, K]`` only where
    ``sd_operator_task > 0``, then ``b`` and ``x`` ``[E, I, K]`` only where
    ``interruption_rate > 0``), so models that differ only in their parameters see common random
    numbers (and a model without the operator x task term draws exactly what it drew before the
    term existed). Samples are clamped to ``[MIN_MINUTES, MAX_MINUTES]`` (never active
    at realistic parameters). ``fatigue`` is carried, not applied: the environments multiply an
    operator duration by ``exp(fatigue * stress)`` at assignment time (``Problem.fatigue``).

    Build it with :meth:`from_cfg` (``make_operator_model``), which validates every parameter;
    the constructor takes already-validated values (``task_means``/``task_log_sd``: ``[K]`` over
    the operator tasks, in ``assembly.operator_tasks`` order).
    """

    def __init__(self, assembly: Assembly, *, task_means: torch.Tensor, task_log_sd: torch.Tensor,
                 sd_operator: float, sd_folder: float, learning_slope: float,
                 learning_floor: float, experience: tuple[float, float], fatigue: float = 0.0,
                 sd_operator_task: float = 0.0, interruption_rate: float = 0.0,
                 interruption_minutes: float = 1.0, device="cpu"):
        super().__init__(assembly, device)
        k = len(assembly.operator_tasks)
        if task_means.shape != (k,) or task_log_sd.shape != (k,):
            raise ValueError(f"PopulationTimeModel: task_means and task_log_sd must have shape "
                             f"[{k}] (operator tasks), got {tuple(task_means.shape)} and "
                             f"{tuple(task_log_sd.shape)}")
        self.task_means = task_means.to(torch.float64)
        self.task_log_sd = task_log_sd.to(torch.float64)
        self.sd_operator, self.sd_folder = float(sd_operator), float(sd_folder)
        self.sd_operator_task = float(sd_operator_task)
        self.learning_slope, self.learning_floor = float(learning_slope), float(learning_floor)
        self.experience = (float(experience[0]), float(experience[1]))
        self.fatigue = float(fatigue)
        self.interruption_rate = float(interruption_rate)
        self.interruption_minutes = float(interruption_minutes)
        self.rate = (-self.learning_slope / (1.0 - self.learning_floor)
                     if self.learning_slope < 0 else 0.0)
        self._mu = torch.log(self.task_means) - 0.5 * self.task_log_sd ** 2

    # ---- construction ----------------------------------------------------------------------
    @classmethod
    def from_cfg(cls, assembly: Assembly, cfg: Mapping[str, Any], device="cpu"
                 ) -> PopulationTimeModel:
        """Validate ``scenario.operator_model`` (``kind: population``); every bad value raises a
        :class:`ConfigError` naming ``scenario.operator_model.<key>``."""
        w = "scenario.operator_model"
        unknown = [k for k in cfg if k != "kind" and k not in POPULATION_DEFAULTS]
        if unknown:
            raise ConfigError(f"{w}: unknown key(s) {short_repr(sorted(map(str, unknown)))} for "
                              f"kind population; expected {sorted(POPULATION_DEFAULTS)}")
        c = {**POPULATION_DEFAULTS, **{k: v for k, v in cfg.items() if k != "kind"}}
        op = assembly.operator_tasks
        nominal = [assembly.tasks[i].operator_mean for i in op]
        means = _per_task(assembly, f"{w}.task_means", c["task_means"], nominal,
                          lambda where, v: check_minutes(where, v))
        sd = c["task_log_sd"]
        if isinstance(sd, Mapping) or sd is None:
            common = [POPULATION_DEFAULTS["task_log_sd"]] * len(op)
        else:
            common = [check_number(f"{w}.task_log_sd", sd, nonneg=True, maximum=MAX_LOG_SD)] * len(op)
            sd = None
        sds = _per_task(assembly, f"{w}.task_log_sd", sd, common,
                        lambda where, v: check_number(where, v, nonneg=True, maximum=MAX_LOG_SD))
        sd_op = check_number(f"{w}.sd_operator", c["sd_operator"], nonneg=True, maximum=MAX_LOG_SD)
        sd_f = check_number(f"{w}.sd_folder", c["sd_folder"], nonneg=True, maximum=MAX_LOG_SD)
        sd_ot = check_number(f"{w}.sd_operator_task", c["sd_operator_task"], nonneg=True,
                             maximum=MAX_LOG_SD)
        slope = check_number(f"{w}.learning_slope", c["learning_slope"], maximum=0.0)
        if slope < -0.5:
            raise ConfigError(f"{w}.learning_slope: expected a log-slope per folder in [-0.5, 0], "
                              f"got {c['learning_slope']!r}")
        floor = check_number(f"{w}.learning_floor", c["learning_floor"], positive=True,
                             maximum=1.0)
        if slope < 0 and floor >= 1.0:
            raise ConfigError(f"{w}.learning_floor: expected a floor < 1 when learning_slope < 0 "
                              f"(learning needs room to improve), got {c['learning_floor']!r}")
        exp_range = c["experience"]
        if (isinstance(exp_range, (str, bytes)) or not isinstance(exp_range, Sequence)
                or len(exp_range) != 2):
            raise ConfigError(f"{w}.experience: expected a [low, high] range of folders, got "
                              f"{short_repr(exp_range)}")
        lo = check_number(f"{w}.experience[0]", exp_range[0], nonneg=True, maximum=MAX_EXPERIENCE)
        hi = check_number(f"{w}.experience[1]", exp_range[1], nonneg=True, maximum=MAX_EXPERIENCE)
        if hi < lo:
            raise ConfigError(f"{w}.experience: expected low <= high, got {short_repr(exp_range)}")
        fatigue = check_number(f"{w}.fatigue", c["fatigue"], nonneg=True, maximum=MAX_FATIGUE)
        irate = check_number(f"{w}.interruption_rate", c["interruption_rate"], nonneg=True,
                             maximum=MAX_INTERRUPTION_RATE)
        imin = check_number(f"{w}.interruption_minutes", c["interruption_minutes"], positive=True,
                            maximum=MAX_INTERRUPTION_MINUTES)
        return cls(assembly, task_means=torch.tensor(means, dtype=torch.float64),
                   task_log_sd=torch.tensor(sds, dtype=torch.float64), sd_operator=sd_op,
                   sd_folder=sd_f, learning_slope=slope, learning_floor=floor,
                   experience=(lo, hi), fatigue=fatigue, sd_operator_task=sd_ot,
                   interruption_rate=irate, interruption_minutes=imin, device=device)

    def to_cfg(self) -> dict[str, Any]:
        """The plain ``operator_model`` block that :meth:`from_cfg` reads back to this model."""
        ids = [self.assembly.tasks[i].id for i in self.assembly.operator_tasks]
        return {"kind": "population",
                "task_means": {t: float(m) for t, m in zip(ids, self.task_means.tolist(),
                                                           strict=True)},
                "task_log_sd": {t: float(s) for t, s in zip(ids, self.task_log_sd.tolist(),
                                                            strict=True)},
                "sd_operator": self.sd_operator, "sd_folder": self.sd_folder,
                "sd_operator_task": self.sd_operator_task,
                "learning_slope": self.learning_slope, "learning_floor": self.learning_floor,
                "experience": list(self.experience), "fatigue": self.fatigue,
                "interruption_rate": self.interruption_rate,
                "interruption_minutes": self.interruption_minutes}

    # ---- the model -------------------------------------------------------------------------
    def learning(self, n: torch.Tensor) -> torch.Tensor:
        """``L(n)`` (log scale) at experience ``n`` folders (any shape, float64)."""
        if self.rate == 0.0:
            return torch.zeros_like(n, dtype=torch.float64)
        f = self.learning_floor
        return torch.log(f + (1.0 - f) * torch.exp(-self.rate * n.to(torch.float64)))

    def _sample_valid(self, shape, generator):
        return self._draw(tuple(shape), generator)[0]

    def sample_with_levels(self, shape: tuple[int, ...], generator: torch.Generator | None
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`sample` (the same draws from the same generator state) together with each
        folder's level per task ``u_e + w[e, k] + v[e,i] + L(f_e + i)`` ``[E, I, T]`` float64
        (log scale, NaN where the operator cannot work): what a reference that knows this
        operator's pace and task profile, but not its task-level noise, is given."""
        valid, level = self._draw(tuple(shape), generator)
        op = self.op_idx.to(self.device)
        out = torch.full((*shape, self.assembly.num_tasks), math.nan, dtype=torch.float64,
                         device=self.device)
        out[..., op] = valid
        lv = torch.full((*level.shape[:2], self.assembly.num_tasks), math.nan,
                        dtype=torch.float64, device=self.device)
        lv[..., op] = level
        return out.to(torch.float32), lv

    def _draw(self, shape: tuple[int, ...], generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Operator-feasible durations ``[*shape, K]`` and the levels ``[E, I, K]`` (log scale,
        everything but the task-level noise)."""
        if len(shape) > 2:
            raise ValueError(f"PopulationTimeModel samples shapes (), (episodes,) or (episodes, "
                             f"iterations), got {tuple(shape)}")
        e, i = (tuple(shape) + (1, 1))[:2] if shape else (1, 1)
        k, dev, f64 = self._mu.shape[0], self.device, torch.float64
        u = torch.randn((e,), generator=generator, device=dev, dtype=f64) * self.sd_operator
        lo, hi = self.experience
        f = lo + (hi - lo) * torch.rand((e,), generator=generator, device=dev, dtype=f64)
        v = torch.randn((e, i), generator=generator, device=dev, dtype=f64) * self.sd_folder
        z = torch.randn((e, i, k), generator=generator, device=dev, dtype=f64)
        n = f[:, None] + torch.arange(i, device=dev, dtype=f64)
        level = (u[:, None] + v + self.learning(n))[..., None].expand(e, i, k)  # [E, I, K]
        if self.sd_operator_task > 0:
            w = torch.randn((e, k), generator=generator, device=dev, dtype=f64)
            level = level + self.sd_operator_task * w[:, None, :]
        log_d = self._mu.to(dev) + level + self.task_log_sd.to(dev) * z
        d = torch.exp(log_d)
        if self.interruption_rate > 0:
            hit = torch.rand((e, i, k), generator=generator, device=dev, dtype=f64)
            x = torch.rand((e, i, k), generator=generator, device=dev, dtype=f64)
            d = d + (hit < self.interruption_rate).double() * self.interruption_minutes \
                * -torch.log1p(-x)
        d = d.clamp(min=MIN_MINUTES, max=MAX_MINUTES)
        return d.reshape(*shape, k), level

    def mean_learning_factor(self, iteration: int = 0) -> float:
        """``E[exp L(f + iteration)]`` over ``f ~ U[experience]``, in closed form."""
        lo, hi = self.experience
        if self.rate == 0.0:
            return 1.0
        r, fl = self.rate, self.learning_floor
        width = hi - lo
        m = (math.exp(-r * lo) * -math.expm1(-r * width) / (r * width) if width > 0
             else math.exp(-r * lo))
        return fl + (1.0 - fl) * math.exp(-r * iteration) * m

    def expected_times(self, iteration: int = 0) -> torch.Tensor:
        """The true expectation ``[T]`` float32 (minutes, NaN where the operator cannot work) of
        the durations of iteration ``iteration`` of an episode:
        ``m_k exp((sd_operator^2 + sd_operator_task^2 + sd_folder^2) / 2)
        E[exp L(f + iteration)] + interruption_rate interruption_minutes``."""
        scale = math.exp(0.5 * (self.sd_operator ** 2 + self.sd_operator_task ** 2
                                + self.sd_folder ** 2)) \
            * self.mean_learning_factor(iteration)
        out = torch.full((self.assembly.num_tasks,), math.nan, dtype=torch.float64)
        out[self.op_idx] = self.task_means * scale + self.interruption_delay()
        return out.to(torch.float32)

    def interruption_delay(self) -> float:
        """The expected extra minutes of interruptions per operator task execution."""
        return self.interruption_rate * self.interruption_minutes

    def interruption_variance(self) -> float:
        """Their variance per execution (minutes^2): ``rate 2 m^2 - (rate m)^2`` for a
        Bernoulli(``rate``) times an exponential of mean ``m``."""
        return self.interruption_rate * 2.0 * self.interruption_minutes ** 2 \
            - self.interruption_delay() ** 2

    def within_folder_correlation(self, *, same_operator: bool = False) -> float:
        """Correlation of two tasks' log-durations in one folder, at the mean task-level variance
        (learning spread excluded): across the population, or for one operator (``u`` and ``w``
        fixed)."""
        s2 = float((self.task_log_sd ** 2).mean())
        if not same_operator:
            s2 += self.sd_operator_task ** 2
        shared = self.sd_folder ** 2 + (0.0 if same_operator else self.sd_operator ** 2)
        return shared / (shared + s2) if shared + s2 > 0 else 0.0


def _per_task(assembly: Assembly, where: str, value: Any, default: list[float], check
              ) -> list[float]:
    """Per-operator-task values: ``default`` overridden by ``value`` (None or a mapping
    ``{task id: number}``; keys may be ints or their decimal strings, as Hydra gives them)."""
    out = list(default)
    if value is None:
        return out
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a mapping {{task id: value}}, got "
                          f"{short_repr(value)}")
    pos = {assembly.tasks[i].id: j for j, i in enumerate(assembly.operator_tasks)}
    for key, v in value.items():
        tid = key
        if isinstance(key, str) and key.strip().isdigit():
            tid = int(key)
        if not isinstance(tid, int) or isinstance(tid, bool) or tid not in assembly.task_ids:
            raise ConfigError(f"{where}: unknown task id {short_repr(key)}; known ids: "
                              f"{list(assembly.task_ids)}")
        if tid not in pos:
            raise ConfigError(f"{where}.{tid}: the operator cannot do task {tid}; expected an "
                              "operator task")
        out[pos[tid]] = check(f"{where}.{tid}", v)
    return out


MODEL_KINDS = ("gaussian", "bimodal", "lognormal", "population")


def make_operator_model(assembly: Assembly, cfg: Mapping[str, Any],
                        device="cpu") -> OperatorTimeModel:
    """Build and validate a model from its config block (``scenario.operator_model``).

    Spreads and shifts are bounded by ``MAX_MINUTES`` so that every sample stays finite in float32.
    """
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"operator_model: expected a mapping with a 'kind', got "
                          f"{short_repr(cfg)}")
    kind = cfg.get("kind")
    if not isinstance(kind, str) or kind not in MODEL_KINDS:
        raise ConfigError(f"scenario.operator_model.kind: expected one of {list(MODEL_KINDS)}, got "
                          f"{short_repr(kind)}")
    if kind == "lognormal":
        return LognormalTimeModel(assembly, device=device)
    if kind == "population":
        return PopulationTimeModel.from_cfg(assembly, cfg, device=device)
    sigma = check_number("scenario.operator_model.sigma", cfg.get("sigma"), nonneg=True,
                         maximum=MAX_MINUTES)
    mode = cfg.get("sigma_mode", "absolute")
    if not isinstance(mode, str) or mode not in ("absolute", "relative"):
        raise ConfigError(f"scenario.operator_model.sigma_mode: expected 'absolute' or 'relative', got "
                          f"{short_repr(mode)}")
    trunc = check_number("scenario.operator_model.truncate_frac", cfg.get("truncate_frac", 0.1), unit=True)
    if kind == "gaussian":
        return GaussianTimeModel(assembly, sigma, mode, trunc, device=device)
    task = cfg.get("mixture_task")
    if not isinstance(task, int) or isinstance(task, bool):
        raise ConfigError(f"scenario.operator_model.mixture_task: expected a task id, got "
                          f"{short_repr(task)}")
    if task not in assembly.task_ids:
        raise ConfigError(f"scenario.operator_model.mixture_task: unknown task id {short_repr(task)}; "
                          f"known ids: {list(assembly.task_ids)}")
    return BimodalTimeModel(
        assembly, sigma,
        mixture_task=task,
        mixture_prob=check_number("scenario.operator_model.mixture_prob", cfg.get("mixture_prob"), unit=True),
        mixture_shift=check_number("scenario.operator_model.mixture_shift", cfg.get("mixture_shift"),
                                   nonneg=True, maximum=MAX_MINUTES),
        mixture_sigma=check_number("scenario.operator_model.mixture_sigma", cfg.get("mixture_sigma"),
                                   nonneg=True, maximum=MAX_MINUTES),
        sigma_mode=mode, truncate_frac=trunc, device=device)
