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
- :class:`OperatorTimeBank`: replays pre-sampled times (common random numbers in evaluation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch

from hrc_torchrl.errors import MAX_MINUTES, ConfigError, check_number, short_repr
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
            raise ConfigError(f"operator_model.mixture_task: task {mixture_task} cannot be done by "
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


MODEL_KINDS = ("gaussian", "bimodal", "lognormal")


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
        raise ConfigError(f"operator_model.kind: expected one of {list(MODEL_KINDS)}, got "
                          f"{short_repr(kind)}")
    if kind == "lognormal":
        return LognormalTimeModel(assembly, device=device)
    sigma = check_number("operator_model.sigma", cfg.get("sigma"), nonneg=True,
                         maximum=MAX_MINUTES)
    mode = cfg.get("sigma_mode", "absolute")
    if not isinstance(mode, str) or mode not in ("absolute", "relative"):
        raise ConfigError(f"operator_model.sigma_mode: expected 'absolute' or 'relative', got "
                          f"{short_repr(mode)}")
    trunc = check_number("operator_model.truncate_frac", cfg.get("truncate_frac", 0.1), unit=True)
    if kind == "gaussian":
        return GaussianTimeModel(assembly, sigma, mode, trunc, device=device)
    task = cfg.get("mixture_task")
    if not isinstance(task, int) or isinstance(task, bool):
        raise ConfigError(f"operator_model.mixture_task: expected a task id, got "
                          f"{short_repr(task)}")
    if task not in assembly.task_ids:
        raise ConfigError(f"operator_model.mixture_task: unknown task id {short_repr(task)}; "
                          f"known ids: {list(assembly.task_ids)}")
    return BimodalTimeModel(
        assembly, sigma,
        mixture_task=task,
        mixture_prob=check_number("operator_model.mixture_prob", cfg.get("mixture_prob"), unit=True),
        mixture_shift=check_number("operator_model.mixture_shift", cfg.get("mixture_shift"),
                                   nonneg=True, maximum=MAX_MINUTES),
        mixture_sigma=check_number("operator_model.mixture_sigma", cfg.get("mixture_sigma"),
                                   nonneg=True, maximum=MAX_MINUTES),
        sigma_mode=mode, truncate_frac=trunc, device=device)
