"""Fit the operator population model (``kind: population``) to recorded task executions.

``python -m hrc_torchrl.fit <recorded.csv> [assembly=<name|path>] [out=<file.yaml>]
[figure=<file.png>] [floor=0.75] [bootstrap=200] [seed=0] [interruptions=auto|off]``

Reads a recordings CSV (:mod:`hrc_torchrl.problem.recordings`), estimates the parameters of
:class:`~hrc_torchrl.problem.operator_models.PopulationTimeModel` from the operator's executions,
prints a fit report, and writes the ``operator_model`` block (YAML) and a per-task residual QQ
plot (PNG, next to the YAML unless ``figure=`` says otherwise). Bad input: one line on stderr,
exit status 2, nothing written.

Estimator (sequential method of moments on the log-durations ``y = log d``; docs/populations.md):

1. Fixed effects ``y = g[e, k] + c[e, f] + eps`` (operator x task cell ``(e, k)``, folder
   cell ``(e, f)`` of operator ``e``) by alternating projections (exact least squares,
   incomplete folders allowed); then ``g[e, k] = a_k + h_e + w[e, k]`` by an additive fit on the
   cells present, with the operator's constant ``h_e`` moved to its folder cells.
2. Task-level log-sd ``s_k^2``: the mean squared within-folder residual of task ``k``, scaled
   by ``N / (N - C - G + E)`` (the degrees of freedom the fixed effects used; ``G`` operator x
   task cells, ``E`` operators). Operator x task log-sd: ``sum w^2 / (G - E - K + 1)`` minus
   the mean sampling variance of a cell effect, ``s_k^2 / n[e, k]``.
3. Learning: within-operator least squares of the cell effects on ``L(f; slope, floor)`` with
   the floor held fixed (a slope is identified from a few tens of folders, a floor hardly):
   ``slope`` minimises ``sum (c - L(f) - b_e)^2`` with ``b_e`` the operator's mean (a grid on
   ``[-0.5, 0]``, then golden-section refinement); the folder
   index of the recordings is taken as the experience (``f_e = 0`` at an operator's first
   recorded folder).
4. Folder (day) variance: the residual variance of the cell effects after step 3 (degrees of
   freedom ``C - E - 1``) minus the mean sampling variance of a cell effect,
   ``sum_k s_k^2 / n_c^2``.
5. Operator variance: the variance of the operator intercepts ``b_e`` minus their mean sampling
   variance ``(sd_folder^2 + w) / F_e``.
6. Task means ``m_k = exp(a_k + mean(b) + s_k^2 / 2)`` (the model's ``m_k`` is a mean).
7. Interruptions (the model's ``d = exp(log-normal) + Bernoulli(rate) x Exponential(minutes)``):
   an ECM fit by maximum likelihood of the two-component mixture, the interrupted density by
   quadrature over the base duration. Each iteration takes the E-step on each execution's
   leave-one-out prediction of its base (its posterior probability of an interruption, its
   expected delay, and the mean and variance of its log base duration), then the rate and mean
   delay, and steps 1-6 on the expected log base durations with their conditional variances
   added to the task-level ones. Interruptions are kept only where twice the log-likelihood
   gain over none is at least 13.82 (chi-square, 2 degrees of freedom, 0.999) and the mean
   delay stays above a quarter of the median duration (shorter ones are the task-level noise);
   otherwise the fit is steps 1-6 on the data, with rate 0. ``interruptions=off`` skips it.
   With fatigue, base and delay are both scaled by ``exp(fatigue x stress)``.
8. Fatigue, where every operator execution has a recorded ``stress``: in step 3 the folder
   effects also get a slope ``fatigue`` on the folder's starting stress (its lowest recorded
   one), within operator, jointly with the learning slope, held at 0 where negative. The
   stress within a folder is left out: it builds up with the folder's own durations, so it is
   not exogenous to them.

Variance estimates below 0 are reported as 0. Uncertainty: a nonparametric bootstrap over
operators (operators resampled with replacement, steps 1-6 re-run; with interruptions the rows
keep the point fit's E-step and are drawn interrupted with their posterior probability), 95 %
percentile intervals.
"""

from __future__ import annotations

import io
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from hrc_torchrl.errors import AssemblyError, ConfigError, check_int, check_number
from hrc_torchrl.files import write_bytes, write_text
from hrc_torchrl.problem.assembly import Assembly, load_assembly
from hrc_torchrl.problem.operator_models import (
    MAX_INTERRUPTION_MINUTES,
    MAX_INTERRUPTION_RATE,
    POPULATION_DEFAULTS,
    make_operator_model,
)
from hrc_torchrl.problem.recordings import RecordingError, Recordings, load_recordings

USAGE = ("usage: python -m hrc_torchrl.fit <recorded.csv> [assembly=<name|path>] "
         "[out=<file.yaml>] [figure=<file.png>] [floor=0.75] [bootstrap=200] [seed=0] "
         "[interruptions=auto|off]")
KEYS = ("assembly", "out", "figure", "floor", "bootstrap", "seed", "interruptions")
INTERRUPTIONS = ("auto", "off")
MIN_TASK_ROWS = 3  # below this a task's log-sd is the pooled one
MIN_STRESS_VARIATION = 1e-6  # mean squared within-operator spread of the folders' starting
                             # stress below which fatigue is not identified


class FitError(ValueError):
    """The recordings cannot identify the model (too few operators, folders or rows)."""


@dataclass
class PopulationFit:
    """Point estimates (log scale unless minutes), bootstrap intervals and residuals.

    ``task_ids`` are the operator tasks with recorded executions (``K`` of them); arrays over
    tasks have shape ``[K]``. ``intervals`` maps a parameter name (``sd_operator``, ``sd_folder``,
    ``sd_operator_task``, ``learning_slope``, ``linear_slope``, and ``interruption_rate`` /
    ``interruption_minutes`` where interruptions were detected) to its 95 % interval;
    ``task_mean_ci`` / ``task_log_sd_ci`` are ``[K, 2]``. ``residual`` ``[N]`` (the
    log-durations minus their fitted fixed effects, interrupted rows included) and
    ``residual_task`` ``[N]`` (position in ``task_ids``) feed the QQ plot.
    ``interruption_test``: step 7's outcome (``None``: not run); ``interruption_rate`` is 0
    unless its verdict is ``"kept"``. ``fatigue``: the slope of log-duration on the recorded
    stress (0 where ``fatigue_note`` says it was not fitted).
    """

    assembly: Assembly
    task_ids: list[int]
    task_rows: np.ndarray
    task_means: np.ndarray
    task_log_sd: np.ndarray
    sd_operator: float
    sd_folder: float
    learning_slope: float
    learning_floor: float
    linear_slope: float
    experience: tuple[float, float]
    rows: int
    operators: int
    folders: int
    residual: np.ndarray
    residual_task: np.ndarray
    bootstrap: int = 0
    intervals: dict[str, tuple[float, float]] = field(default_factory=dict)
    task_mean_ci: np.ndarray | None = None
    task_log_sd_ci: np.ndarray | None = None
    seconds: float = 0.0
    operator_ids: tuple[str, ...] = ()
    operator_pace: np.ndarray | None = None
    operator_folders: np.ndarray | None = None
    operator_slope: np.ndarray | None = None
    sd_operator_task: float = 0.0
    interruption_rate: float = 0.0
    interruption_minutes: float = float(POPULATION_DEFAULTS["interruption_minutes"])
    interruption_test: InterruptionTest | None = None
    fatigue: float = 0.0
    fatigue_note: str = "not fitted: no stress column"

    def to_cfg(self) -> dict[str, Any]:
        """The ``operator_model`` block (``kind: population``); tasks without recordings are left
        out and so keep the assembly's nominal mean and the default log-sd."""
        return {
            "kind": "population",
            "task_means": {t: _round(m) for t, m in zip(self.task_ids, self.task_means,
                                                        strict=True)},
            "task_log_sd": {t: _round(s) for t, s in zip(self.task_ids, self.task_log_sd,
                                                         strict=True)},
            "sd_operator": _round(self.sd_operator),
            "sd_folder": _round(self.sd_folder),
            "sd_operator_task": _round(self.sd_operator_task),
            "learning_slope": _round(self.learning_slope),
            "learning_floor": _round(self.learning_floor),
            "experience": [float(self.experience[0]), float(self.experience[1])],
            "fatigue": _round(self.fatigue),
            "interruption_rate": _round(self.interruption_rate),
            "interruption_minutes": _round(self.interruption_minutes),
        }

    def within_folder_correlation(self) -> tuple[float, float]:
        """(across the population, for one operator) at the mean task-level variance."""
        s2 = float(np.mean(self.task_log_sd ** 2))
        so2, sf2, sw2 = self.sd_operator ** 2, self.sd_folder ** 2, self.sd_operator_task ** 2
        return (_ratio(so2 + sf2, so2 + sf2 + sw2 + s2), _ratio(sf2, sf2 + s2))


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else 0.0


def _round(x: float) -> float:
    return float(f"{float(x):.6g}")


# ---- the estimator ------------------------------------------------------------------------------
def _learning(n: np.ndarray, slope: float, floor: float) -> np.ndarray:
    if slope >= 0.0:
        return np.zeros_like(n, dtype=np.float64)
    rate = -slope / (1.0 - floor)
    return np.log(floor + (1.0 - floor) * np.exp(-rate * n))


def _minimise_slope(fun, lo: float = -0.5) -> float:
    """Minimiser of ``fun`` on ``[lo, 0]``: a log-spaced grid (the profile need not be unimodal:
    a steep curve is a step after folder 0, which can make a second, flat valley), then a
    golden-section search between the best grid point's neighbours."""
    grid = np.concatenate([[0.0], -np.geomspace(1e-4, -lo, 48)])
    vals = [fun(float(x)) for x in grid]
    j = int(np.argmin(vals))
    a, b = float(grid[min(j + 1, grid.shape[0] - 1)]), float(grid[max(j - 1, 0)])
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = fun(c), fun(d)
    while b - a > 1e-7:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = fun(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = fun(d)
    x = (a + b) / 2.0
    return x if fun(x) <= vals[j] else float(grid[j])


def _additive_fit(x: np.ndarray, first: tuple[np.ndarray, np.ndarray],
                  second: tuple[np.ndarray, np.ndarray], start: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``x ~ A[i] + B[j]`` by alternating projections (exact for unbalanced
    layouts). ``first`` / ``second``: each row's level index (``i`` / ``j``) and each level's
    count (floored at 1); ``start``: the initial ``B``. Returns ``(A, B)``; their common constant
    is arbitrary (``A`` is the projection given the final ``B``)."""
    (i, ni), (j, nj) = first, second
    b = start
    for _ in range(2000):
        a = np.bincount(i, x - b[j], ni.shape[0]) / ni
        b_new = np.bincount(j, x - a[i], nj.shape[0]) / nj
        done = np.abs(b_new - b).max() < 1e-12
        b = b_new
        if done:
            break
    return np.bincount(i, x - b[j], ni.shape[0]) / ni, b


def _estimate(y: np.ndarray, k: np.ndarray, cell: np.ndarray, cell_op: np.ndarray,
              cell_f: np.ndarray, n_tasks: int, n_ops: int, floor: float,
              start: np.ndarray | None = None, extra_var: np.ndarray | None = None,
              stress: np.ndarray | None = None) -> dict[str, Any]:
    """Steps 1-6 of the module docstring on rows ``y`` (log minutes) with task ``k``, cell
    ``cell``; cells have operator ``cell_op`` and folder index ``cell_f``. ``extra_var`` ``[N]``:
    each row's conditional variance of its log base duration given its data (step 7's E-step;
    ``None``: 0), added to its squared residual in the task-level variances. ``stress`` ``[N]``:
    the operator's stress at each task's start; the folder effects of step 3 get the slope
    ``fatigue`` (>= 0) on each folder's starting stress (``None``: none)."""
    n, n_cells = y.shape[0], cell_op.shape[0]
    dfc = n_cells - n_ops - 1
    if dfc <= 0:
        raise FitError(f"too few folders: {n_cells} folders of {n_ops} operators leave no "
                       "degrees of freedom for the folder variance (need more than one folder "
                       "per operator)")
    nk_raw = np.bincount(k, minlength=n_tasks).astype(np.float64)
    nc = np.bincount(cell, minlength=n_cells).astype(np.float64)
    # operator x task cells (e, k): their effects g carry the task's mean, the operator's own
    # profile and (with the folder cells') the operator's constant
    ek_key, ek = np.unique(cell_op[cell] * n_tasks + k, return_inverse=True)
    n_ek = ek_key.shape[0]
    ek_op, ek_task = ek_key // n_tasks, ek_key % n_tasks
    nek = np.bincount(ek, minlength=n_ek).astype(np.float64)
    g0 = np.bincount(ek, y, n_ek) / nek if start is None else start[ek_task].astype(np.float64)
    c, g = _additive_fit(y, (cell, nc), (ek, nek), g0)
    eps = y - g[ek] - c[cell]
    df = n - n_cells - n_ek + n_ops  # one constant per operator is shared by c and g
    if df <= 0:
        raise FitError(f"too few rows: {n} executions in {n_cells} folders of {n_tasks} tasks "
                       "leave no within-folder degrees of freedom")
    nk = np.maximum(nk_raw, 1.0)  # a task absent from a bootstrap sample: no rows use it
    sq = eps * eps if extra_var is None else eps * eps + extra_var
    s2_task = np.bincount(k, sq, n_tasks) / nk * (n / df)
    pooled = float(sq.sum() / df)
    s2 = np.where(nk_raw >= MIN_TASK_ROWS, s2_task, pooled)
    # g = a_k + h_e + w_ek (additive fit on the cells present); h_e moves to the folder cells
    n_task_cells = np.maximum(np.bincount(ek_task, minlength=n_tasks), 1).astype(np.float64)
    n_op_cells = np.maximum(np.bincount(ek_op, minlength=n_ops), 1).astype(np.float64)
    h, a = _additive_fit(g, (ek_op, n_op_cells), (ek_task, n_task_cells),
                         np.bincount(ek_task, g, n_tasks) / n_task_cells)
    inter = g - a[ek_task] - h[ek_op]
    c = c + h[cell_op]
    df_w = n_ek - n_ops - int((nk_raw > 0).sum()) + 1
    sw2 = (max(0.0, float(inter @ inter) / df_w - float(np.mean(s2[ek_task] / nek)))
           if df_w > 0 else 0.0)
    w = np.bincount(cell, s2[k], n_cells) / nc ** 2  # sampling variance of each cell effect
    ne = np.bincount(cell_op, minlength=n_ops).astype(np.float64)
    n_rows_op = np.bincount(cell_op, nc, n_ops)

    # fatigue: the folder effects' slope on the stress at the folder's start (its lowest
    # recorded stress: within a folder stress only grows), within operator
    fatigue_identified = False
    if stress is not None:
        s0 = np.full(n_cells, np.inf)
        np.minimum.at(s0, cell, stress)
        s0_op = np.bincount(cell_op, s0, n_ops) / ne
        s_dm = s0 - s0_op[cell_op]
        s_ss = float(s_dm @ s_dm)
        fatigue_identified = s_ss > MIN_STRESS_VARIATION * n_cells
        if fatigue_identified:
            dfc -= 1

    def within(slope: float) -> tuple[np.ndarray, np.ndarray, float]:
        z = c - _learning(cell_f, slope, floor)
        b = np.bincount(cell_op, z, n_ops) / ne
        r, beta = z - b[cell_op], 0.0
        if fatigue_identified:
            beta = max(0.0, float(s_dm @ r) / s_ss)  # the model's fatigue is >= 0
            r, b = r - beta * s_dm, b - beta * s0_op  # b: the operator at no stress
        return r, b, beta

    def ss(slope: float) -> float:
        r, _, _ = within(slope)
        return float(r @ r)

    slope = _minimise_slope(ss) if floor < 1.0 else 0.0
    r, b, fatigue = within(slope)
    sf2 = max(0.0, float(r @ r) / dfc - float(w.mean()))
    w_op = np.bincount(cell_op, w, n_ops) / ne
    so2 = max(0.0, float(np.var(b, ddof=1)) - float(np.mean((sf2 + w_op) / ne)))
    fc = cell_f - (np.bincount(cell_op, cell_f, n_ops) / ne)[cell_op]
    zc = c - (np.bincount(cell_op, c, n_ops) / ne)[cell_op]
    linear = float(fc @ zc / (fc @ fc)) if fc @ fc > 0 else 0.0
    mu = a + float(b.mean())
    return {"a": a, "task_means": np.exp(mu + s2 / 2.0), "task_log_sd": np.sqrt(s2),
            "sd_operator": math.sqrt(so2), "sd_folder": math.sqrt(sf2),
            "sd_operator_task": math.sqrt(sw2), "learning_slope": slope,
            "linear_slope": linear, "eps": eps, "b": b, "mu": y - eps,
            "fatigue": fatigue, "fatigue_identified": fatigue_identified,
            "leverage": 1.0 / nc[cell] + 1.0 / nek[ek] - 1.0 / n_rows_op[cell_op[cell]],
            "operator_slopes": _ratios(np.bincount(cell_op, fc * zc, n_ops),
                                       np.bincount(cell_op, fc * fc, n_ops))}


def _ratios(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.full(a.shape, np.nan)
    np.divide(a, b, out=out, where=b > 0)
    return out


# ---- step 7: interruptions ---------------------------------------------------------------------
_GL_X, _GL_W = np.polynomial.legendre.leggauss(48)  # nodes and weights on [-1, 1]
_Z_RANGE = 8.0              # the base duration's standard-normal range integrated over
_SQRT_2PI = math.sqrt(2.0 * math.pi)
LR_THRESHOLD = 13.82        # chi-square with 2 degrees of freedom at 0.999
EM_START_RATE = 0.01        # the EM's start: 1 % of executions (mean delay: the median duration)
MIN_INTERRUPTION_SHARE = 0.25  # a mean delay below this share of the median duration is noise
MAX_EM_ITERATIONS = 300
MAX_LEVERAGE = 0.75         # a row that its fixed effects fit almost alone: variance x 4 at most
MIN_LOG_SD = 1e-12          # data without task-level spread: keeps the E-step's z-scores finite


@dataclass
class _EStep:
    """The E-step of the interruption mixture, per operator execution ``[N]``: ``r`` the
    posterior probability that it was interrupted, ``extra`` the expected extra minutes given
    that it was, ``log_base`` / ``log_base_var`` the mean and variance of its log base duration
    given its duration (over both components); ``loglik`` the data's log-likelihood."""

    r: np.ndarray
    extra: np.ndarray
    log_base: np.ndarray
    log_base_var: np.ndarray
    loglik: float


def _mixture(d: np.ndarray, mu: np.ndarray, s: np.ndarray, rate: float, minutes: float,
             shift: np.ndarray | None = None) -> _EStep:
    """Rows with durations ``d`` [N] (minutes) whose base log-duration is ``N(mu, s^2)`` [N],
    interrupted with probability ``rate`` by an exponential delay of mean ``minutes``. The
    interrupted density ``f1(d) = int_0^d LN(b; mu, s) Exp(d - b; minutes) db`` is, with
    ``b = exp(mu + s z)``, ``int phi(z) exp(-(d - b) / minutes) / minutes dz`` over
    ``z in [-8, min(z_d, 8)]``, ``z_d = (log d - mu) / s``: Gauss-Legendre, 48 nodes.
    ``shift`` [N]: a log factor on base and delay alike (fatigue, ``fatigue x stress``; the
    model's ``d = exp(shift) (b + B x)``), so ``minutes`` is the delay at no stress; the E-step
    is taken on ``d exp(-shift)`` and returned on the scale of ``d`` (log base and likelihood)."""
    if shift is not None:
        d, mu = d * np.exp(-shift), mu - shift
    y = np.log(d)
    zd = (y - mu) / s
    f0 = np.exp(-0.5 * zd * zd) / (_SQRT_2PI * s * d)
    half = np.maximum(np.minimum(zd, _Z_RANGE) + _Z_RANGE, 0.0) / 2.0           # [N]
    z = -_Z_RANGE + half[:, None] * (_GL_X + 1.0)                               # [N, Q]
    lb = mu[:, None] + s[:, None] * z                                           # log base
    x = np.maximum(d[:, None] - np.exp(lb), 0.0)                                # the delay
    g = np.exp(-0.5 * z * z - x / minutes) * (half[:, None] * _GL_W) / (_SQRT_2PI * minutes)
    f1 = g.sum(1)
    mix = (1.0 - rate) * f0 + rate * f1
    r = np.divide(rate * f1, mix, out=np.zeros_like(mix), where=mix > 0)
    f1_safe = np.where(f1 > 0, f1, 1.0)
    m1, m2 = (g * lb).sum(1) / f1_safe, (g * lb * lb).sum(1) / f1_safe
    log_base = (1.0 - r) * y + r * m1
    var = np.maximum((1.0 - r) * y * y + r * m2 - log_base * log_base, 0.0)
    loglik = float(np.log(np.maximum(mix, np.finfo(np.float64).tiny)).sum())
    if shift is not None:
        log_base, loglik = log_base + shift, loglik - float(shift.sum())
    return _EStep(r=r, extra=(g * x).sum(1) / f1_safe, log_base=log_base, log_base_var=var,
                  loglik=loglik)


def _predictive(est: dict[str, Any], k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's base log-duration predicted without that row: the fixed effects fit each row's
    own value in part (its leverage ``h``, at most ``MAX_LEVERAGE``), so its leave-one-out
    residual is ``eps / (1 - h)``, of variance ``s^2 / (1 - h)``. Returns ``(mean, sd)`` [N]."""
    keep = 1.0 - np.minimum(est["leverage"], MAX_LEVERAGE)
    eps, mu = est["eps"], est["mu"]
    sd = np.maximum(est["task_log_sd"][k], MIN_LOG_SD) / np.sqrt(keep)
    return mu + eps - eps / keep, sd


@dataclass
class InterruptionTest:
    """Step 7's outcome. ``verdict``: ``"kept"``; ``"weak"`` (the likelihood ratio is below
    ``LR_THRESHOLD``); ``"small"`` (the EM's mean delay fell below ``floor_minutes``, a share
    ``MIN_INTERRUPTION_SHARE`` of the median duration: delays that short are the task-level
    noise's to explain). ``lr``: twice the log-likelihood gain over no interruptions at the EM's
    last iterate."""

    verdict: str
    lr: float
    floor_minutes: float

    def describe(self) -> str:
        if self.verdict == "kept":
            return f"kept (likelihood ratio {self.lr:.1f} against none, >= {LR_THRESHOLD:g})"
        if self.verdict == "weak":
            return (f"none detected (likelihood ratio {self.lr:.1f} against none, below "
                    f"{LR_THRESHOLD:g}): rate 0")
        return (f"none detected (the fitted mean delay fell below {self.floor_minutes:.3g} min, "
                f"{MIN_INTERRUPTION_SHARE:g} x the median duration: task-level noise): rate 0")


def _fit_interruptions(d: np.ndarray, est0: dict[str, Any], k: np.ndarray, *layout,
                       stress: np.ndarray | None = None
                       ) -> tuple[dict[str, Any], float, float, InterruptionTest, _EStep | None]:
    """Step 7: an ECM fit of the rate and mean delay with the log-normal part (steps 1-6 on the
    E-step's expected log base durations, their conditional variances added to the task-level
    ones), from ``est0`` (steps 1-6 on the data), each E-step on the rows' leave-one-out
    predictions (``_predictive``). ``layout``: ``_estimate``'s arguments after ``y`` and ``k``;
    ``stress``: its covariate.
    Returns ``(estimate, rate, minutes, test, e_step)``; unless the test's verdict is ``"kept"``
    that is ``(est0, 0, the default minutes, test, None)``."""
    mu, s = _predictive(est0, k)
    loglik0 = _mixture(d, mu, s, 0.0, 1.0).loglik
    floor = MIN_INTERRUPTION_SHARE * float(np.median(d))
    rate, minutes, est, verdict = EM_START_RATE, float(np.median(d)), est0, "kept"

    def shift(est: dict[str, Any]) -> np.ndarray | None:
        return None if stress is None else est["fatigue"] * stress

    for _ in range(MAX_EM_ITERATIONS):
        e = _mixture(d, mu, s, rate, minutes, shift(est))
        fatigue = est["fatigue"]
        total = float(e.r.sum())
        new_rate = min(total / d.shape[0], MAX_INTERRUPTION_RATE)
        new_minutes = min(float((e.r * e.extra).sum()) / max(total, 1e-300),
                          MAX_INTERRUPTION_MINUTES)
        est = _estimate(e.log_base, k, *layout, extra_var=e.log_base_var, stress=stress)
        new_mu, new_s = _predictive(est, k)
        done = (abs(new_rate - rate) < 1e-7 and abs(new_minutes - minutes) < 1e-6 * minutes
                and float(np.abs(new_s - s).max()) < 1e-7 and abs(est["fatigue"] - fatigue) < 1e-7)
        rate, minutes, mu, s = new_rate, new_minutes, new_mu, new_s
        if minutes < floor or total <= 0.0:
            verdict = "small"
            break
        if done:
            break
    final = _mixture(d, mu, s, rate, minutes, shift(est))
    test = InterruptionTest(verdict=verdict, lr=2.0 * (final.loglik - loglik0),
                            floor_minutes=floor)
    if test.verdict == "kept" and test.lr < LR_THRESHOLD:
        test.verdict = "weak"
    if test.verdict != "kept":
        return est0, 0.0, float(POPULATION_DEFAULTS["interruption_minutes"]), test, None
    return est, rate, minutes, test, final


def fit_population(rec: Recordings, *, floor: float = POPULATION_DEFAULTS["learning_floor"],
                   bootstrap: int = 200, seed: int = 0, interruptions: bool = True
                   ) -> PopulationFit:
    """Estimate the population model from the operator's executions in ``rec`` (cobot rows are
    ignored). ``floor``: the learning floor, held fixed; ``bootstrap``: resamples over operators
    for the 95 % intervals (0: none); ``seed``: the bootstrap's numpy generator;
    ``interruptions``: run step 7 (``False``: the fit has no interruptions, untested)."""
    t0 = time.perf_counter()
    m = rec.operator_rows()
    if not m.any():
        raise FitError(f"{rec.source}: no operator executions to fit")
    d = rec.duration[m].astype(np.float64)
    y = np.log(d)
    op, fol, task = rec.operator[m], rec.folder[m], rec.task[m]
    tasks_present, k = np.unique(task, return_inverse=True)
    ops_present, e = np.unique(op, return_inverse=True)
    n_ops, n_tasks = ops_present.shape[0], tasks_present.shape[0]
    if n_ops < 2:
        raise FitError(f"{rec.source}: {n_ops} operator with operator executions; the operator "
                       "variance needs at least 2")
    f_max = int(fol.max()) + 1
    cell_key, cell = np.unique(e * f_max + fol, return_inverse=True)
    cell_op, cell_f = cell_key // f_max, (cell_key % f_max).astype(np.float64)
    layout = (cell, cell_op, cell_f, n_tasks, n_ops, floor)
    lam = rec.stress[m].astype(np.float64)
    stress = lam if bool(np.isfinite(lam).all()) else None
    est = _estimate(y, k, *layout, stress=stress)
    rate, minutes = 0.0, float(POPULATION_DEFAULTS["interruption_minutes"])
    test, e_step = None, None
    if interruptions:
        est, rate, minutes, test, e_step = _fit_interruptions(d, est, k, *layout, stress=stress)
    if stress is None:
        recorded = int(np.isfinite(lam).sum())
        fatigue_note = ("not fitted: no stress column" if recorded == 0 else
                        f"not fitted: stress recorded for {recorded} of {lam.shape[0]} operator "
                        "executions, not all")
    elif not est["fatigue_identified"]:
        fatigue_note = "not fitted: the recorded stress does not vary within folders"
    else:
        fatigue_note = "fitted"

    ids = [rec.assembly.tasks[int(i)].id for i in tasks_present]
    fit = PopulationFit(
        assembly=rec.assembly, task_ids=ids, task_rows=np.bincount(k, minlength=n_tasks),
        task_means=est["task_means"], task_log_sd=est["task_log_sd"],
        sd_operator=est["sd_operator"], sd_folder=est["sd_folder"],
        sd_operator_task=est["sd_operator_task"],
        learning_slope=est["learning_slope"], learning_floor=floor,
        linear_slope=est["linear_slope"], experience=(0.0, float(f_max)), rows=int(y.shape[0]),
        operators=n_ops, folders=int(cell_key.shape[0]), residual=y - est["mu"], residual_task=k,
        bootstrap=int(bootstrap), operator_ids=tuple(rec.operators[int(j)] for j in ops_present),
        operator_pace=np.exp(est["b"] - est["b"].mean()),
        operator_folders=np.bincount(cell_op, minlength=n_ops),
        operator_slope=est["operator_slopes"], interruption_rate=rate,
        interruption_minutes=minutes, interruption_test=test, fatigue=est["fatigue"],
        fatigue_note=fatigue_note)
    if bootstrap > 0:
        _bootstrap(fit, y, k, e, fol, n_tasks, n_ops, f_max, floor, est["a"], bootstrap, seed,
                   e_step, stress if est["fatigue_identified"] else None)
    fit.seconds = time.perf_counter() - t0
    return fit


def _bootstrap(fit: PopulationFit, y, k, e, fol, n_tasks, n_ops, f_max, floor, a0, reps, seed,
               e_step: _EStep | None, stress: np.ndarray | None) -> None:
    """Operators resampled with replacement, steps 1-6 re-run on each resample. With
    interruptions (``e_step``: the point fit's final E-step) the rows keep their E-step (their
    expected log base durations and conditional variances), and each resampled row is drawn
    interrupted with its posterior probability ``r``: the rate is the share drawn, the delay
    the mean of their expected delays. A one-step bootstrap: the EM is not re-run. ``stress``:
    the fatigue covariate (its slope gets an interval), or ``None``."""
    rng = np.random.default_rng(seed)
    order = np.argsort(e, kind="stable")
    bounds = np.searchsorted(e[order], np.arange(n_ops + 1))
    rows_of = [order[bounds[j]:bounds[j + 1]] for j in range(n_ops)]
    names = ("sd_operator", "sd_folder", "sd_operator_task", "learning_slope", "linear_slope")
    scal = {n: [] for n in names}
    if e_step is not None:
        y = e_step.log_base
        scal |= {"interruption_rate": [], "interruption_minutes": []}
    if stress is not None:
        scal["fatigue"] = []
    means, sds = [], []
    for _ in range(reps):
        pick = rng.integers(0, n_ops, n_ops)
        idx = np.concatenate([rows_of[j] for j in pick])
        new_e = np.repeat(np.arange(n_ops), [rows_of[j].shape[0] for j in pick])
        kb = k[idx]
        present = np.bincount(kb, minlength=n_tasks) > 0
        key, cell = np.unique(new_e * f_max + fol[idx], return_inverse=True)
        try:
            est = _estimate(y[idx], kb, cell, key // f_max, (key % f_max).astype(np.float64),
                            n_tasks, n_ops, floor, start=np.where(present, a0, 0.0),
                            extra_var=None if e_step is None else e_step.log_base_var[idx],
                            stress=None if stress is None else stress[idx])
        except FitError:
            continue
        for n in names:
            scal[n].append(est[n])
        if stress is not None:
            scal["fatigue"].append(est["fatigue"])
        if e_step is not None:
            hit = rng.random(idx.shape[0]) < e_step.r[idx]  # which rows were interrupted
            scal["interruption_rate"].append(float(hit.mean()))
            scal["interruption_minutes"].append(
                float(e_step.extra[idx][hit].sum()) / max(int(hit.sum()), 1))
        means.append(np.where(present, est["task_means"], np.nan))
        sds.append(np.where(present, est["task_log_sd"], np.nan))
    if not means:
        return
    with np.errstate(all="ignore"):
        fit.intervals = {n: (float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5)))
                         for n, v in scal.items()}
        fit.task_mean_ci = np.nanpercentile(np.array(means), [2.5, 97.5], axis=0).T
        fit.task_log_sd_ci = np.nanpercentile(np.array(sds), [2.5, 97.5], axis=0).T
    fit.bootstrap = len(means)


# ---- report, YAML, figure -----------------------------------------------------------------------
def format_report(fit: PopulationFit, source: str) -> str:
    asm = fit.assembly
    iv = fit.intervals

    def ci(name: str) -> str:
        return f"[{iv[name][0]:+.4f}, {iv[name][1]:+.4f}]" if name in iv else "(no bootstrap)"

    corr_pop, corr_op = fit.within_folder_correlation()
    lines = [
        f"population fit of {source} on assembly {asm.name!r} ({asm.content_hash()}): "
        f"{fit.rows} operator executions, {fit.operators} operators, {fit.folders} folders, "
        f"{len(fit.task_ids)} tasks; {fit.seconds:.2f} s",
        "estimator: operator x task and folder fixed effects on log-durations, learning by within-operator "
        f"least squares (floor {fit.learning_floor:g} fixed), variance components by method of "
        f"moments; interruptions by an EM on the mixture (kept at a likelihood ratio >= "
        f"{LR_THRESHOLD:g}); 95 % intervals: bootstrap over operators (B = {fit.bootstrap})",
        "",
        f"{'parameter':<16}{'estimate':>10}  95 % interval",
        f"{'sd_operator':<16}{fit.sd_operator:>+10.4f}  {ci('sd_operator')}",
        f"{'sd_folder':<16}{fit.sd_folder:>+10.4f}  {ci('sd_folder')}",
        f"{'sd_operator_task':<16}{fit.sd_operator_task:>+10.4f}  {ci('sd_operator_task')}  "
        "(the operators' own task profiles)",
        f"{'learning_slope':<16}{fit.learning_slope:>+10.4f}  {ci('learning_slope')}  "
        "(log-time per folder at experience 0)",
        f"{'linear slope':<16}{fit.linear_slope:>+10.4f}  {ci('linear_slope')}  "
        "(straight line over the recorded folders, for reference)",
        *_interruption_lines(fit, ci),
        (f"{'fatigue':<16}{fit.fatigue:>+10.4f}  {ci('fatigue')}  (log-time per unit of the "
         "recorded stress)" if fit.fatigue_note == "fitted" else f"fatigue: {fit.fatigue_note}"),
        f"within-folder correlation of log-durations: {corr_pop:.2f} across operators, "
        f"{corr_op:.2f} for one operator",
        "",
        f"{'task':>4} {'rows':>5} {'mean_min':>9} {'95 % interval':>17} {'nominal':>8} "
        f"{'log_sd':>7} {'95 % interval':>15}",
    ]
    for j, tid in enumerate(fit.task_ids):
        t = asm.tasks[asm.index_of(tid)]
        mci = (f"[{fit.task_mean_ci[j, 0]:.3f}, {fit.task_mean_ci[j, 1]:.3f}]"
               if fit.task_mean_ci is not None else "")
        sci = (f"[{fit.task_log_sd_ci[j, 0]:.3f}, {fit.task_log_sd_ci[j, 1]:.3f}]"
               if fit.task_log_sd_ci is not None else "")
        lines.append(f"{tid:>4} {int(fit.task_rows[j]):>5} {fit.task_means[j]:>9.3f} {mci:>17} "
                     f"{t.operator_mean:>8.3f} {fit.task_log_sd[j]:>7.3f} {sci:>15}")
    if fit.operator_pace is not None:
        pace, slope = fit.operator_pace, fit.operator_slope
        lines += ["", f"operators: pace (time / the average operator's, at experience 0) "
                      f"{pace.min():.2f}-{pace.max():.2f}; straight-line slope per folder "
                      f"{np.nanmin(slope):+.4f} to {np.nanmax(slope):+.4f} (raw, not shrunk)"]
        if len(pace) <= 20:
            lines.append(f"{'operator':>16} {'folders':>7} {'pace':>6} {'slope':>8}")
            lines += [f"{name[:16]:>16} {int(nf):>7} {p:>6.3f} {sl:>+8.4f}" for name, nf, p, sl
                      in zip(fit.operator_ids, fit.operator_folders, pace, slope, strict=True)]
    missing = [asm.tasks[i].id for i in asm.operator_tasks
               if asm.tasks[i].id not in fit.task_ids]
    if missing:
        lines.append(f"tasks without operator executions (nominal mean, default log-sd kept): "
                     f"{missing}")
    return "\n".join(lines)


def _interruption_lines(fit: PopulationFit, ci) -> list[str]:
    test = fit.interruption_test
    if test is None:
        return ["interruptions: not fitted (interruptions=off)"]
    if test.verdict != "kept":
        return [f"interruptions: {test.describe()}"]
    return [f"{'interruptions':<16}{fit.interruption_rate:>+10.4f}  "
            f"{ci('interruption_rate')}  (share of executions; likelihood ratio "
            f"{test.lr:.1f} against none)",
            f"{'  mean delay':<16}{fit.interruption_minutes:>+10.4f}  "
            f"{ci('interruption_minutes')}  (minutes, exponential)"]


def fit_yaml(fit: PopulationFit, source: str) -> str:
    """The ``operator_model`` block as YAML text, with the fit's provenance and intervals as
    comments."""
    iv = fit.intervals
    head = [
        f"# Population model fitted by `python -m hrc_torchrl.fit` from {source}",
        f"# assembly {fit.assembly.name!r} ({fit.assembly.content_hash()}); {fit.rows} operator "
        f"executions, {fit.operators} operators, {fit.folders} folders",
        f"# learning_floor held fixed; experience = the recorded folder range [0, "
        f"{fit.experience[1]:g}]",
    ]
    test = fit.interruption_test
    head.append(f"# interruptions: {'not fitted' if test is None else test.describe()}")
    head.append(f"# fatigue: {fit.fatigue_note}")
    for n in ("sd_operator", "sd_folder", "sd_operator_task", "learning_slope",
              "interruption_rate", "interruption_minutes", "fatigue"):
        if n in iv:
            head.append(f"# {n}: 95 % bootstrap interval over operators [{iv[n][0]:.4g}, "
                        f"{iv[n][1]:.4g}] (B = {fit.bootstrap})")
    body = yaml.safe_dump(fit.to_cfg(), sort_keys=False, default_flow_style=None, width=100)
    return "\n".join(head) + "\n" + body


def qq_figure_png(fit: PopulationFit, title: str) -> bytes:
    """Normal QQ plot of the within-folder log-residuals of each task (standardised), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    n_tasks = len(fit.task_ids)
    cols = min(5, n_tasks)
    rows = math.ceil(n_tasks / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.4 * cols, 2.3 * rows), squeeze=False,
                             sharex=True, sharey=True)
    for j, tid in enumerate(fit.task_ids):
        ax = axes[j // cols][j % cols]
        r = np.sort(fit.residual[fit.residual_task == j])
        sd = r.std()
        z = r / sd if sd > 0 else r
        q = norm.ppf((np.arange(1, r.shape[0] + 1) - 0.5) / r.shape[0])
        ax.plot(q, z, ".", ms=2)
        ax.plot([-3.5, 3.5], [-3.5, 3.5], "k-", lw=0.6)
        ax.set_title(f"task {tid} (n={r.shape[0]})", fontsize=8)
        ax.tick_params(labelsize=7)
    for j in range(n_tasks, rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.supxlabel("normal quantile", fontsize=8)
    fig.supylabel("standardised within-folder log-residual", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


# ---- command line -------------------------------------------------------------------------------
def _parse(argv: Sequence[str]) -> tuple[Path, dict[str, str]]:
    if not argv:
        raise ConfigError(USAGE)
    csv_path, opts = None, {}
    for a in argv:
        if "=" not in a:
            if csv_path is not None:
                raise ConfigError(f"{a!r}: a second recordings file; {USAGE}")
            csv_path = Path(a)
            continue
        key, _, value = a.partition("=")
        if key not in KEYS:
            raise ConfigError(f"{key}: unknown option; expected one of {list(KEYS)}")
        opts[key] = value
    if csv_path is None:
        raise ConfigError(f"no recordings file given; {USAGE}")
    return csv_path, opts


def _num(key: str, s: str, kind=float) -> Any:
    try:
        v = kind(s)
    except ValueError:
        raise ConfigError(f"{key}: expected {'an integer' if kind is int else 'a number'}, got "
                          f"{s!r}") from None
    return v


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        print(f"{USAGE}\n\n{__doc__.split(chr(10), 1)[0]}")
        return 0
    try:
        csv_path, opts = _parse(argv)
        floor = check_number("floor", _num("floor", opts.get(
            "floor", str(POPULATION_DEFAULTS["learning_floor"]))), positive=True, maximum=1.0)
        reps = check_int("bootstrap", _num("bootstrap", opts.get("bootstrap", "200"), int),
                         minimum=0, maximum=100_000)
        seed = check_int("seed", _num("seed", opts.get("seed", "0"), int), minimum=0,
                         maximum=2**63 - 1)
        interruptions = opts.get("interruptions", "auto")
        if interruptions not in INTERRUPTIONS:
            raise ConfigError(f"interruptions: expected one of {list(INTERRUPTIONS)}, got "
                              f"{interruptions!r}")
        out = Path(opts.get("out") or f"{csv_path.stem}_population.yaml")
        if out.suffix not in (".yaml", ".yml"):
            raise ConfigError(f"out: expected a .yaml file, got {str(out)!r}")
        figure = Path(opts.get("figure") or out.with_name(f"{out.stem}_qq.png"))
        if figure.suffix != ".png":
            raise ConfigError(f"figure: expected a .png file, got {str(figure)!r}")
        assembly = load_assembly(opts.get("assembly") or "folder")
        rec = load_recordings(csv_path, assembly)
        fit = fit_population(rec, floor=floor, bootstrap=reps, seed=seed,
                             interruptions=interruptions == "auto")
        text = fit_yaml(fit, csv_path.name)
        make_operator_model(assembly, yaml.safe_load(text))  # what is written loads back
        png = qq_figure_png(fit, f"{csv_path.name}: within-folder log-residuals per task")
    except (ConfigError, AssemblyError, RecordingError, FitError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        write_bytes(figure, png)
        try:
            write_text(out, text)
        except OSError:
            figure.unlink(missing_ok=True)
            raise
    except OSError as exc:
        print(f"error: cannot write {exc.filename or out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(format_report(fit, csv_path.name))
    print(f"\nwrote {out} and {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
