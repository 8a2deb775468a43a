"""An online estimate of one operator's pace (docs/populations.md §4), batched over envs.

The operator's log-durations are modelled as ``log d_k = b_k + theta_k + s_k z`` (``z ~ N(0,
1)``): ``b_k`` the task's baseline log-median, ``s_k`` its task-level log-sd and ``theta_k =
u + w_k + v + l_i`` the level of task ``k`` in the current folder (operator effect ``u ~ N(0,
sd_operator^2)``, operator x task effect ``w_k ~ N(0, sd_task^2)``, folder effect ``v ~ N(0,
sd_folder^2)``, learning offset ``l_i`` of the ``i``-th folder of the episode); ``theta = u + v
+ l_i`` is the folder's level, the operator's pace. For the population model
(:class:`~hrc_torchrl.problem.operator_models.PopulationTimeModel`) these are its own
parameters: ``b_k = log m_k - s_k^2 / 2``, ``sd_task = sd_operator_task`` and ``l_i = log
E[exp L(f + i)]``. Any other model is described by its Monte Carlo expectation ``E_k`` and
log-sd ``s_k`` with an assumed operator and folder spread (:meth:`PacePrior.from_model`).

:class:`PaceEstimate` is, per env, the Kalman filter of the state ``[u, v, w_0..w_{T-1}]``:
each completed operator task is one scalar observation ``log d - b_k - l_i = u + v + w_k +
s_k z`` (an exact Gaussian update of the joint posterior); at a folder's end ``v`` is replaced
by a fresh draw (what the folder said about ``u`` and the ``w`` stays). So a shift learns the
operator's pace from every task and its profile over the tasks from the tasks it repeats. The
expected duration of task ``k`` given what was observed is ``exp(b_k + mu_k + var_k / 2 +
s_k^2 / 2)`` with ``(mu_k, var_k)`` the posterior of ``theta_k`` (plus the mean interruption
delay of a model with interruptions); before any observation that is the model's expectation.
With an outlier rate (a model with interruptions), each completion is believed with its
posterior probability of not being an outlier, and the state takes the moments of that
two-component posterior. Only completed durations enter, never the sampled future ones.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from hrc_torchrl.problem.operator_models import OperatorTimeModel, PopulationTimeModel

DEFAULT_SD_OPERATOR = 0.10  # assumed spreads for a model that has none (docs/populations.md §2)
DEFAULT_SD_FOLDER = 0.08
MIN_LOG_SD = 0.01  # a floor on s_k: a model without spread would give an infinite precision
DEFAULT_OUTLIER_LOG_SD = 1.0  # an outlier's log-duration spread beyond the predictive (a factor e)


@dataclass(frozen=True)
class PacePrior:
    """What the estimate starts from. ``base [T]`` (``b_k``, log-minutes; NaN where the operator
    cannot work), ``log_var [T]`` (``s_k^2``), ``sd_operator``, ``sd_folder`` (log-sd),
    ``offsets [I]`` (``l_i`` of each folder of an episode, log scale) and ``sd_task`` (log-sd of
    the operator x task effect ``w_k``). ``delay`` / ``delay_var``: mean (minutes) and variance
    (minutes^2) of the interruption time added to one execution (the population model's
    ``interruption_*``; 0 for a model without). ``outlier_rate``: the probability the estimate
    gives a completion of being an outlier that says nothing about the pace (an interruption,
    a mis-recorded time), whose log-duration is spread ``outlier_log_sd`` beyond the predictive
    (0: every completion is believed, the plain Kalman filter)."""

    base: torch.Tensor
    log_var: torch.Tensor
    sd_operator: float
    sd_folder: float
    offsets: torch.Tensor
    sd_task: float = 0.0
    delay: float = 0.0
    delay_var: float = 0.0
    outlier_rate: float = 0.0
    outlier_log_sd: float = DEFAULT_OUTLIER_LOG_SD

    def __post_init__(self) -> None:
        if not 0.0 <= self.outlier_rate < 1.0:
            raise ValueError(f"PacePrior: outlier_rate must be in [0, 1), got {self.outlier_rate!r}")
        if not self.outlier_log_sd > 0.0:
            raise ValueError(f"PacePrior: outlier_log_sd must be > 0, got {self.outlier_log_sd!r}")

    @classmethod
    def from_model(cls, model: OperatorTimeModel, iterations: int, *,
                   sd_operator: float | None = None, sd_folder: float | None = None,
                   sd_task: float | None = None, outlier_rate: float | None = None,
                   outlier_log_sd: float = DEFAULT_OUTLIER_LOG_SD, samples: int = 20_000,
                   seed: int = 25_000) -> PacePrior:
        """The prior of ``model`` for episodes of ``iterations`` folders. A population model gives
        its own parameters (``sd_operator`` / ``sd_folder`` / ``sd_task`` override them when
        given); another model its Monte Carlo mean and log-sd (``samples`` draws of generator
        ``seed``), with ``sd_operator`` / ``sd_folder`` / ``sd_task`` defaulting to 0.10 / 0.08
        / 0. ``outlier_rate`` None: a population model's ``interruption_rate`` (0 for another
        model)."""
        T = model.assembly.num_tasks
        op = torch.as_tensor(model.assembly.operator_tasks, dtype=torch.long)
        base = torch.full((T,), math.nan, dtype=torch.float64)
        log_var = torch.full((T,), math.nan, dtype=torch.float64)
        if isinstance(model, PopulationTimeModel):
            su = model.sd_operator if sd_operator is None else float(sd_operator)
            sv = model.sd_folder if sd_folder is None else float(sd_folder)
            sw = model.sd_operator_task if sd_task is None else float(sd_task)
            s2 = model.task_log_sd.clamp(min=MIN_LOG_SD) ** 2
            base[op] = torch.log(model.task_means) - 0.5 * s2
            log_var[op] = s2
            offsets = torch.tensor([math.log(model.mean_learning_factor(i))
                                    for i in range(iterations)], dtype=torch.float64)
            p = model.interruption_rate if outlier_rate is None else float(outlier_rate)
            return cls(base, log_var, su, sv, offsets, sw, delay=model.interruption_delay(),
                       delay_var=model.interruption_variance(), outlier_rate=p,
                       outlier_log_sd=float(outlier_log_sd))
        su = DEFAULT_SD_OPERATOR if sd_operator is None else float(sd_operator)
        sv = DEFAULT_SD_FOLDER if sd_folder is None else float(sd_folder)
        sw = 0.0 if sd_task is None else float(sd_task)
        gen = torch.Generator(device=model.device).manual_seed(int(seed))
        x = model.sample((samples,), gen).double().cpu()[:, op].clamp(min=1e-6)
        mean = x.mean(0)
        s2 = x.log().std(0).clamp(min=MIN_LOG_SD) ** 2
        base[op] = torch.log(mean) - 0.5 * s2 - 0.5 * (su ** 2 + sv ** 2 + sw ** 2)
        log_var[op] = s2
        return cls(base, log_var, su, sv, torch.zeros(iterations, dtype=torch.float64), sw,
                   outlier_rate=0.0 if outlier_rate is None else float(outlier_rate),
                   outlier_log_sd=float(outlier_log_sd))

    def task_variance(self, expected: torch.Tensor, extra: torch.Tensor | None = None
                      ) -> torch.Tensor:
        """Each task's variance given the pace ``[N, T]`` (minutes^2), for expected durations
        ``expected [N, T]`` (:meth:`expected`: 0 where the operator cannot work, and so the
        variance) and an optional further log-variance ``extra [N, T]``: the log-normal part's
        ``(E_k - delay)^2 (exp(s_k^2 + extra_k) - 1)`` plus the interruptions' ``delay_var``."""
        s2 = self.log_var.nan_to_num(0.0)
        works = torch.isfinite(self.base).double()
        lognormal = (expected - self.delay * works).clamp(min=0.0)
        return lognormal ** 2 * torch.expm1(s2 if extra is None else s2 + extra) \
            + self.delay_var * works

    def expected(self, mu: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """Expected durations ``[N, T]`` float64 (minutes, 0 where the operator cannot work)
        under a level ``theta ~ N(mu, var)``: one per env (``[N]``) or one per env and task
        (``[N, T]``); interruptions add ``delay``."""
        if mu.dim() == 1:
            mu, var = mu.unsqueeze(-1), var.unsqueeze(-1)
        e = torch.exp(self.base + 0.5 * self.log_var + mu + 0.5 * var) + self.delay
        return torch.nan_to_num(e, nan=0.0)


class PaceEstimate:
    """Per-env Kalman filter on the operator's levels (see the module docstring).

    The state is ``x = [u, v, w_0..w_{T-1}]`` (``D = T + 2``): the operator effect, the folder in
    progress's effect and the operator x task effects (prior variance ``sd_task^2`` on the
    operator's tasks, 0 elsewhere), with ``mean [N, D]`` and ``cov [N, D, D]`` float64;
    ``count [N]``: operator completions observed this episode; ``folder [N]``: index of the
    folder in progress (the learning offset it uses).

    :meth:`reset` starts env rows afresh (a new operator), :meth:`observe` adds completed
    durations (one scalar Kalman update each, observation ``u + v + w_k + l_i``),
    :meth:`end_folder` closes the current folder (``v`` is replaced by a fresh draw);
    :meth:`theta` is the posterior ``(mean, variance)`` of the current folder's level
    ``u + v + l_i``, :meth:`task_theta` that of each task's ``u + v + w_k + l_i`` and
    :meth:`pace` ``exp`` of the former's mean (1 = as the average operator). With
    ``sd_task = 0`` the ``w`` rows stay 0 and this is the two-level estimate ``u + v``.
    """

    FIELDS = ("mean", "cov", "count", "folder")

    def __init__(self, prior: PacePrior, num_envs: int, device: torch.device | str = "cpu",
                 state: dict[str, torch.Tensor] | None = None):
        dev = torch.device(device)
        self.prior = dataclasses.replace(prior, base=prior.base.to(dev),
                                         log_var=prior.log_var.to(dev),
                                         offsets=prior.offsets.to(dev))
        self.n, self.device = int(num_envs), dev
        self.dim = prior.base.numel() + 2
        state = self.new_state(self.n, self.dim, dev) if state is None else state
        # views of ``state``'s tensors, updated in place (an env keeps them in its env.state)
        for name in self.FIELDS:
            setattr(self, name, state[name])
        p0 = torch.zeros(self.dim, self.dim, dtype=torch.float64, device=dev)
        p0[0, 0], p0[1, 1] = prior.sd_operator ** 2, prior.sd_folder ** 2
        idx = torch.arange(2, self.dim, device=dev)
        p0[idx, idx] = torch.isfinite(self.prior.base).double() * prior.sd_task ** 2
        self._cov0 = p0
        self.reset()

    @staticmethod
    def new_state(num_envs: int, dim: int, device: torch.device | str = "cpu"
                  ) -> dict[str, torch.Tensor]:
        """Zeroed tensors for :attr:`FIELDS`: ``mean [N, dim]``, ``cov [N, dim, dim]`` (float64),
        ``count``, ``folder`` ``[N]`` (int64); ``dim`` = the assembly's task count + 2."""
        f64, i64 = torch.float64, torch.int64
        return {"mean": torch.zeros(num_envs, dim, dtype=f64, device=device),
                "cov": torch.zeros(num_envs, dim, dim, dtype=f64, device=device),
                "count": torch.zeros(num_envs, dtype=i64, device=device),
                "folder": torch.zeros(num_envs, dtype=i64, device=device)}

    def reset(self, rows: torch.Tensor | None = None) -> None:
        """Start ``rows`` (bool ``[N]``; None: all) with the population prior."""
        rows = torch.ones(self.n, dtype=torch.bool, device=self.device) if rows is None else rows
        self.mean[rows] = 0.0
        self.cov[rows] = self._cov0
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
        y = torch.log(duration.double().clamp(min=1e-9)) - base.nan_to_num(0.0) - self._offset()
        col = (k + 2).view(-1, 1)
        ph = self.cov[:, :, 0] + self.cov[:, :, 1] + self.cov.gather(
            2, col.view(-1, 1, 1).expand(-1, self.dim, 1)).squeeze(-1)  # [N, D] P h
        hph = ph[:, 0] + ph[:, 1] + ph.gather(1, col).squeeze(-1)
        pred = self.mean[:, 0] + self.mean[:, 1] + self.mean.gather(1, col).squeeze(-1)
        innov = hph + s2.nan_to_num(1.0)  # [N] the predictive variance of y
        gain = torch.where(ok.unsqueeze(-1), ph / innov.unsqueeze(-1), torch.zeros_like(ph))
        r = torch.where(ok, y - pred, torch.zeros_like(y))
        step = gain * r.unsqueeze(-1)  # [N, D] the full Kalman step
        if self.prior.outlier_rate > 0:
            # moment-matched mixture: believed (prob. w) or an outlier (posterior = prior):
            # mean m + w K r, cov P - w K h P + w (1 - w) (K r)(K r)^T
            w = self._inlier_weight(r, innov)
            self.cov.add_((w * (1.0 - w)).view(-1, 1, 1) * step.unsqueeze(-1) * step.unsqueeze(-2))
            gain, step = gain * w.unsqueeze(-1), step * w.unsqueeze(-1)
        self.cov.sub_(gain.unsqueeze(-1) * ph.unsqueeze(-2))
        self.mean.add_(step)
        self.count += ok.long()

    def _inlier_weight(self, r: torch.Tensor, innov: torch.Tensor) -> torch.Tensor:
        """The posterior probability ``[N]`` that a completion of innovation ``r [N]`` (log
        scale, predictive variance ``innov [N]``) is not an outlier: prior ``1 - outlier_rate``,
        likelihood ``N(r; 0, innov)`` against ``N(r; 0, innov + outlier_log_sd^2)``."""
        p, wide = self.prior.outlier_rate, innov + self.prior.outlier_log_sd ** 2
        log_in = -0.5 * (r * r / innov + torch.log(innov))
        log_out = -0.5 * (r * r / wide + torch.log(wide))
        return torch.sigmoid(math.log1p(-p) - math.log(p) + log_in - log_out)

    def end_folder(self, rows: torch.Tensor) -> None:
        """Close the current folder of ``rows`` (bool ``[N]``): its evidence stays in ``u`` and
        ``w``; the next folder's effect ``v`` is a fresh draw of the prior."""
        if not bool(rows.any()):
            return
        r = rows.view(-1, 1)
        self.mean[:, 1].masked_fill_(rows, 0.0)
        self.cov[:, 1, :].masked_fill_(r, 0.0)
        self.cov[:, :, 1].masked_fill_(r, 0.0)
        self.cov[:, 1, 1].masked_fill_(rows, self.prior.sd_folder ** 2)
        self.folder += rows.long()

    def theta(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and variance ``[N]`` of the current folder's level ``u + v + l_i``."""
        c = self.cov
        return (self.mean[:, 0] + self.mean[:, 1] + self._offset(),
                c[:, 0, 0] + c[:, 1, 1] + 2.0 * c[:, 0, 1])

    def task_theta(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and variance ``[N, T]`` of each task's level ``u + v + w_k + l_i``
        (equal to :meth:`theta` on every task where ``sd_task = 0``)."""
        return self._task_levels(*self.theta())

    def _task_levels(self, mean: torch.Tensor, var: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`task_theta` from the folder level's posterior ``(mean, var)`` (:meth:`theta`)."""
        c = self.cov
        diag = torch.diagonal(c, dim1=1, dim2=2)[:, 2:]
        cross = c[:, 0, 2:] + c[:, 1, 2:]
        return mean.unsqueeze(-1) + self.mean[:, 2:], var.unsqueeze(-1) + diag + 2.0 * cross

    def sample_state(self, rows: torch.Tensor, samples: int,
                     generator: torch.Generator | None) -> torch.Tensor:
        """``samples`` draws ``[n, samples, D]`` float64 of the state ``[u, v, w]`` of the envs
        ``rows`` (int64 ``[n]``) from ``N(mean, cov)``, through ``cov``'s eigendecomposition,
        which allows its zero rows (the tasks the operator cannot do: ``w_k = 0`` in every
        draw)."""
        mean, cov = self.mean[rows], self.cov[rows]
        vals, vecs = torch.linalg.eigh(cov)
        root = vecs * vals.clamp(min=0.0).sqrt().unsqueeze(-2)  # [n, D, D], root root^T = cov
        eps = torch.randn((rows.numel(), samples, self.dim), generator=generator,
                          device=self.device, dtype=torch.float64)
        return mean.unsqueeze(1) + torch.einsum("nde,nke->nkd", root, eps)

    def sample_task_levels(self, rows: torch.Tensor, samples: int,
                           generator: torch.Generator | None) -> torch.Tensor:
        """``samples`` draws ``[n, samples, T]`` float64 of each task's level ``u + v + w_k +
        l_i`` from the joint posterior of the envs ``rows`` (int64 ``[n]``; :meth:`sample_state`),
        so that the tasks' levels are as correlated as the estimate says; NaN where the
        operator cannot work."""
        x = self.sample_state(rows, samples, generator)  # [n, K, D]
        off = self._offset()[rows].view(-1, 1, 1)
        level = x[..., :1] + x[..., 1:2] + x[..., 2:] + off
        return torch.where(torch.isfinite(self.prior.base), level,
                           torch.full_like(level, math.nan))

    def pace(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``exp(mean of theta)`` (the pace relative to the average operator) and the posterior
        sd of ``theta`` (log scale), ``[N]`` float64 each."""
        mean, var = self.theta()
        return torch.exp(mean), var.sqrt()

    def expected(self) -> torch.Tensor:
        """Expected operator durations ``[N, T]`` float64 (minutes; 0 where it cannot work)."""
        return self.prior.expected(*self.task_theta())

    def predictive(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the hedged makespan estimate needs: the expected durations ``[N, T]``
        (:meth:`expected`); each task's variance given the folder's level ``u + v``, ``[N, T]``
        (:meth:`PacePrior.task_variance` with the task's own posterior variance beyond the
        level's, ``var_k - var``, added to its task-level variance: the ``w`` are taken as
        independent given the level); and the relative variance of the level shared by all its
        tasks, ``exp(var) - 1`` ``[N]`` (``var``: the posterior variance of ``theta``)."""
        mean, var = self.theta()
        mean_k, var_k = self._task_levels(mean, var)
        mu = self.prior.expected(mean_k, var_k)
        extra = (var_k - var.unsqueeze(-1)).clamp(min=0.0)
        return mu, self.prior.task_variance(mu, extra), torch.expm1(var)

    def interval_log_mean(self, task: torch.Tensor, low: torch.Tensor, high: torch.Tensor
                          ) -> torch.Tensor:
        """``E[log d | low < d <= high]`` ``[N]`` under the current predictive of task
        ``task [N]`` (a normal in log space truncated to the interval): the observation of a
        completion whose exact time is not known, only an interval."""
        k = task.clamp(min=0).view(-1, 1)
        mean_k, var_k = self.task_theta()
        m = self.prior.base[k.squeeze(-1)] + mean_k.gather(1, k).squeeze(-1)
        sd = (self.prior.log_var[k.squeeze(-1)].nan_to_num(1.0) + var_k.gather(1, k).squeeze(-1)).sqrt()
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
