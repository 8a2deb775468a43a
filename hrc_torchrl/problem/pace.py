"""An online estimate of one operator's pace (docs/populations.md §4), batched over envs.

The operator's log-durations are modelled as ``log d_k = b_k + theta + s_k z`` (``z ~ N(0, 1)``):
``b_k`` the task's baseline log-median, ``s_k`` its task-level log-sd and ``theta`` the level of
the current folder, ``theta = u + v + l_i`` (operator effect ``u ~ N(0, sd_operator^2)``, folder
effect ``v ~ N(0, sd_folder^2)``, learning offset ``l_i`` of the ``i``-th folder of the episode).
For the population model (:class:`~hrc_torchrl.problem.operator_models.PopulationTimeModel`)
these are its own parameters: ``b_k = log m_k - s_k^2 / 2`` and ``l_i = log E[exp L(f + i)]``.
Any other model is described by its Monte Carlo expectation ``E_k`` and log-sd ``s_k`` with an
assumed operator and folder spread (:meth:`PacePrior.from_model`).

:class:`PaceEstimate` holds, per env, the conjugate normal posterior of ``u`` given the folders
finished so far and the posterior of ``theta`` of the folder in progress. Each completed
operator task is one observation ``y = log d - b_k`` with variance ``s_k^2`` (an exact Gaussian
update); at a folder's end its weighted mean ``sum(y / s^2) / sum(1 / s^2) - l_i``, of variance
``sd_folder^2 + 1 / sum(1 / s^2)``, updates ``u`` (a Kalman step: ``v`` is new every folder).
The expected duration of task ``k`` given what was observed is ``exp(b_k + mu + var / 2 +
s_k^2 / 2)`` with ``(mu, var)`` the posterior of ``theta``; before any observation that is the
model's expectation. Only completed durations enter, never the sampled future ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hrc_torchrl.problem.operator_models import OperatorTimeModel, PopulationTimeModel

DEFAULT_SD_OPERATOR = 0.10  # assumed spreads for a model that has none (docs/populations.md §2)
DEFAULT_SD_FOLDER = 0.08
MIN_LOG_SD = 0.01  # a floor on s_k: a model without spread would give an infinite precision


@dataclass(frozen=True)
class PacePrior:
    """What the estimate starts from. ``base [T]`` (``b_k``, log-minutes; NaN where the operator
    cannot work), ``log_var [T]`` (``s_k^2``), ``sd_operator``, ``sd_folder`` (log-sd) and
    ``offsets [I]`` (``l_i`` of each folder of an episode, log scale)."""

    base: torch.Tensor
    log_var: torch.Tensor
    sd_operator: float
    sd_folder: float
    offsets: torch.Tensor

    @classmethod
    def from_model(cls, model: OperatorTimeModel, iterations: int, *,
                   sd_operator: float | None = None, sd_folder: float | None = None,
                   samples: int = 20_000, seed: int = 25_000) -> PacePrior:
        """The prior of ``model`` for episodes of ``iterations`` folders. A population model gives
        its own parameters (``sd_operator`` / ``sd_folder`` override them when given); another
        model its Monte Carlo mean and log-sd (``samples`` draws of generator ``seed``), with
        ``sd_operator`` / ``sd_folder`` defaulting to 0.10 / 0.08."""
        T = model.assembly.num_tasks
        op = torch.as_tensor(model.assembly.operator_tasks, dtype=torch.long)
        base = torch.full((T,), math.nan, dtype=torch.float64)
        log_var = torch.full((T,), math.nan, dtype=torch.float64)
        if isinstance(model, PopulationTimeModel):
            su = model.sd_operator if sd_operator is None else float(sd_operator)
            sv = model.sd_folder if sd_folder is None else float(sd_folder)
            s2 = model.task_log_sd.clamp(min=MIN_LOG_SD) ** 2
            base[op] = torch.log(model.task_means) - 0.5 * s2
            log_var[op] = s2
            offsets = torch.tensor([math.log(model.mean_learning_factor(i))
                                    for i in range(iterations)], dtype=torch.float64)
            return cls(base, log_var, su, sv, offsets)
        su = DEFAULT_SD_OPERATOR if sd_operator is None else float(sd_operator)
        sv = DEFAULT_SD_FOLDER if sd_folder is None else float(sd_folder)
        gen = torch.Generator(device=model.device).manual_seed(int(seed))
        x = model.sample((samples,), gen).double().cpu()[:, op].clamp(min=1e-6)
        mean = x.mean(0)
        s2 = x.log().std(0).clamp(min=MIN_LOG_SD) ** 2
        base[op] = torch.log(mean) - 0.5 * s2 - 0.5 * (su ** 2 + sv ** 2)
        log_var[op] = s2
        return cls(base, log_var, su, sv, torch.zeros(iterations, dtype=torch.float64))

    def task_variance(self, expected: torch.Tensor) -> torch.Tensor:
        """Each task's variance given the pace, ``E_k^2 (exp(s_k^2) - 1)`` ``[N, T]``
        (minutes^2), for expected durations ``expected [N, T]`` (0 where the operator cannot
        work, and so the variance)."""
        return expected ** 2 * torch.expm1(self.log_var.nan_to_num(0.0))

    def expected(self, mu: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """Expected durations ``[N, T]`` float64 (minutes, 0 where the operator cannot work)
        under ``theta ~ N(mu [N], var [N])``."""
        e = torch.exp(self.base + 0.5 * self.log_var + (mu + 0.5 * var).unsqueeze(-1))
        return torch.nan_to_num(e, nan=0.0)


class PaceEstimate:
    """Per-env posterior of the operator's pace (see the module docstring), ``[N]`` float64.

    - ``u_mean``, ``u_var``: posterior of the operator effect after the folders finished;
    - ``w``, ``wy``: the current folder's ``sum(1 / s^2)`` and ``sum(y / s^2)``;
    - ``count``: operator completions observed this episode; ``folder``: index of the folder in
      progress (the learning offset it uses).

    :meth:`reset` starts env rows afresh (a new operator), :meth:`observe` adds completed
    durations, :meth:`end_folder` closes the current folder and moves to the next;
    :meth:`theta` is the posterior ``(mean, variance)`` of the current folder's level and
    :meth:`pace` its ``exp(mean)`` (1 = as the average operator).
    """

    FIELDS = ("u_mean", "u_var", "w", "wy", "count", "folder")

    def __init__(self, prior: PacePrior, num_envs: int, device: torch.device | str = "cpu",
                 state: dict[str, torch.Tensor] | None = None):
        dev = torch.device(device)
        self.prior = PacePrior(prior.base.to(dev), prior.log_var.to(dev), prior.sd_operator,
                               prior.sd_folder, prior.offsets.to(dev))
        self.n, self.device = int(num_envs), dev
        state = self.new_state(self.n, dev) if state is None else state
        # views of ``state``'s tensors, updated in place (an env keeps them in its env.state)
        for name in self.FIELDS:
            setattr(self, name, state[name])
        self.reset()

    @staticmethod
    def new_state(num_envs: int, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """Zeroed tensors ``[N]`` for :attr:`FIELDS` (float64; ``count``, ``folder``: int64)."""
        f64, i64 = torch.float64, torch.int64
        return {name: torch.zeros(num_envs, dtype=i64 if name in ("count", "folder") else f64,
                                  device=device) for name in PaceEstimate.FIELDS}

    def reset(self, rows: torch.Tensor | None = None) -> None:
        """Start ``rows`` (bool ``[N]``; None: all) with the population prior."""
        rows = torch.ones(self.n, dtype=torch.bool, device=self.device) if rows is None else rows
        self.u_mean[rows] = 0.0
        self.u_var[rows] = self.prior.sd_operator ** 2
        self.w[rows] = 0.0
        self.wy[rows] = 0.0
        self.count[rows] = 0
        self.folder[rows] = 0

    def _offset(self) -> torch.Tensor:
        off = self.prior.offsets
        return off[self.folder.clamp(max=off.numel() - 1)]

    def observe(self, rows: torch.Tensor, task: torch.Tensor, duration: torch.Tensor) -> None:
        """Add one completed operator task per env of ``rows`` (bool ``[N]``): task index
        ``task [N]`` (ignored where not ``rows``) that took ``duration [N]`` minutes."""
        if not bool(rows.any()):
            return
        k = task.clamp(min=0)
        base, s2 = self.prior.base[k], self.prior.log_var[k]
        ok = rows & torch.isfinite(base) & (duration > 0)
        y = torch.log(duration.double().clamp(min=1e-9)) - base
        inv = torch.where(ok, 1.0 / s2.nan_to_num(1.0), torch.zeros_like(s2))
        self.w += inv
        self.wy += inv * torch.where(ok, y, torch.zeros_like(y))
        self.count += ok.long()

    def end_folder(self, rows: torch.Tensor) -> None:
        """Close the current folder of ``rows`` (bool ``[N]``): fold its evidence into the
        operator effect and move to the next folder."""
        if not bool(rows.any()):
            return
        sv2 = self.prior.sd_folder ** 2
        seen = rows & (self.w > 0)
        obs = self.wy / self.w.clamp(min=1e-12) - self._offset()
        obs_var = sv2 + 1.0 / self.w.clamp(min=1e-12)
        gain = self.u_var / (self.u_var + obs_var)
        self.u_mean.copy_(torch.where(seen, self.u_mean + gain * (obs - self.u_mean),
                                      self.u_mean))
        self.u_var.copy_(torch.where(seen, (1.0 - gain) * self.u_var, self.u_var))
        self.w.masked_fill_(rows, 0.0)
        self.wy.masked_fill_(rows, 0.0)
        self.folder += rows.long()

    def theta(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and variance ``[N]`` of the current folder's level ``theta``."""
        prior_var = self.u_var + self.prior.sd_folder ** 2
        prior_mean = self.u_mean + self._offset()
        prec = 1.0 / prior_var.clamp(min=1e-12) + self.w
        var = 1.0 / prec
        mean = var * (prior_mean / prior_var.clamp(min=1e-12) + self.wy)
        return mean, var

    def pace(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``exp(mean of theta)`` (the pace relative to the average operator) and the posterior
        sd of ``theta`` (log scale), ``[N]`` float64 each."""
        mean, var = self.theta()
        return torch.exp(mean), var.sqrt()

    def expected(self) -> torch.Tensor:
        """Expected operator durations ``[N, T]`` float64 (minutes; 0 where it cannot work)."""
        return self.prior.expected(*self.theta())

    def predictive(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the hedged makespan estimate needs: the expected durations ``[N, T]``
        (:meth:`expected`), each task's variance given the pace
        (:meth:`PacePrior.task_variance`, ``[N, T]``), and the relative variance of
        the pace shared by all its tasks, ``exp(var) - 1`` ``[N]`` (``var``: the posterior
        variance of ``theta``)."""
        mean, var = self.theta()
        mu = self.prior.expected(mean, var)
        return mu, self.prior.task_variance(mu), torch.expm1(var)

    def interval_log_mean(self, task: torch.Tensor, low: torch.Tensor, high: torch.Tensor
                          ) -> torch.Tensor:
        """``E[log d | low < d <= high]`` ``[N]`` under the current predictive of task
        ``task [N]`` (a normal in log space truncated to the interval): the observation of a
        completion whose exact time is not known, only an interval."""
        k = task.clamp(min=0)
        mean, var = self.theta()
        m = self.prior.base[k] + mean
        sd = (self.prior.log_var[k].nan_to_num(1.0) + var).sqrt()
        a = (torch.log(low.double().clamp(min=1e-9)) - m) / sd
        b = (torch.log(high.double().clamp(min=1e-9)) - m) / sd
        pa, pb = torch.special.ndtr(a), torch.special.ndtr(b)
        phi_a, phi_b = torch.exp(-0.5 * a * a), torch.exp(-0.5 * b * b)
        z = (pb - pa).clamp(min=1e-12)
        out = m + sd * (phi_a - phi_b) / (math.sqrt(2 * math.pi) * z)
        mid = 0.5 * (torch.log(low.double().clamp(min=1e-9)) + torch.log(high.double()
                                                                          .clamp(min=1e-9)))
        # far in a tail the ratio is numerically empty: the interval's log-midpoint instead
        return torch.where(pb - pa > 1e-9, out.clamp(min=torch.log(low.double().clamp(min=1e-9)),
                                                     max=torch.log(high.double())), mid)
