"""Statistics of docs/model.md §6 on per-folder results (numpy in, plain floats / lists out).

- :func:`summary`: mean, sd, median, p90, p95, p99, max, CVaR90, box-plot outlier count;
- :func:`paired_quantile_difference`: the difference of two tails (p95) on the same folders;
- :func:`cvar`: mean of the worst ``1 - alpha`` share (exact, with a fractional boundary atom);
- :func:`boxplot_outliers`: points beyond 1.5·IQR of the quartiles (matplotlib's fliers);
- :func:`paired_difference`: scheduler minus baseline on the *same* folders, with a seeded
  percentile-bootstrap CI of the mean difference (common random numbers make it tight);
- :func:`clairvoyant_gap`: gap to the per-folder optimum, in minutes and in percent;
- :func:`iteration_profile`: per-iteration median and IQR (setup 2, time and stress).

Quantiles use numpy's default (linear interpolation), the same as matplotlib's box plots.
"""

from __future__ import annotations

import math

import numpy as np

QUANTILES = {"median": 50, "p90": 90, "p95": 95, "p99": 99}


def _as_1d(x, name: str = "x") -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 0:
        raise ValueError(f"{name}: expected at least one value")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite values")
    return a


def cvar(x, alpha: float = 0.9) -> float:
    """Conditional value at risk of the upper tail: the mean of the worst ``(1 - alpha)`` share of
    the empirical distribution, ``(1/(1-alpha)) * integral_alpha^1 VaR_u du``. When ``(1-alpha)n``
    is an integer this is the mean of the ``(1-alpha)n`` largest values; otherwise the boundary
    value enters with its fractional weight."""
    a = np.sort(_as_1d(x))[::-1]
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha: expected a level in [0, 1), got {alpha!r}")
    mass = (1.0 - alpha) * a.size
    if abs(mass - round(mass)) < 1e-9:  # (1 - 0.9) * 1000 is 99.99999999999997 in floats
        mass = float(round(mass))
    full = int(math.floor(mass))
    frac = mass - full
    total = a[:full].sum() + (frac * a[full] if frac and full < a.size else 0.0)
    return float(total / mass)


def boxplot_outliers(x, whis: float = 1.5) -> int:
    """Number of values below Q1 - whis·IQR or above Q3 + whis·IQR."""
    a = _as_1d(x)
    q1, q3 = np.percentile(a, [25, 75])
    iqr = q3 - q1
    return int(((a < q1 - whis * iqr) | (a > q3 + whis * iqr)).sum())


def summary(x, alpha: float = 0.9) -> dict[str, float]:
    """Per-scheduler statistics of a per-folder quantity (e.g. total time, minutes)."""
    a = _as_1d(x)
    out = {"n": int(a.size), "mean": float(a.mean()),
           "std": float(a.std(ddof=1)) if a.size > 1 else 0.0}
    for name, q in QUANTILES.items():
        out[name] = float(np.percentile(a, q))
    out["max"] = float(a.max())
    out["min"] = float(a.min())
    out[f"cvar{round(alpha * 100)}"] = cvar(a, alpha)
    out["outliers"] = boxplot_outliers(a)
    return out


def _percentile_bootstrap(size: int, statistic, *, resamples: int, confidence: float, seed: int,
                          chunk: int) -> tuple[float, float]:
    """Percentile CI of ``statistic(idx)`` over ``resamples`` draws of ``size`` folder indices
    with replacement (``idx [n, size]`` -> ``[n]``, in chunks of ``chunk`` resamples)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a level in (0, 1), got {confidence!r}")
    rng = np.random.default_rng(seed)
    values = np.empty(resamples, dtype=np.float64)
    for lo in range(0, resamples, chunk):
        n = min(chunk, resamples - lo)
        values[lo:lo + n] = statistic(rng.integers(0, size, size=(n, size)))
    tail = (1.0 - confidence) / 2.0 * 100.0
    lo_q, hi_q = np.percentile(values, [tail, 100.0 - tail])
    return float(lo_q), float(hi_q)


def bootstrap_mean_ci(d, *, resamples: int = 10_000, confidence: float = 0.95, seed: int = 0,
                      chunk: int = 1000) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of ``d`` (seeded, reproducible)."""
    a = _as_1d(d, "d")
    return _percentile_bootstrap(a.size, lambda idx: a[idx].mean(axis=1), resamples=resamples,
                                 confidence=confidence, seed=seed, chunk=chunk)


def paired_difference(x, baseline, *, resamples: int = 10_000, confidence: float = 0.95,
                      seed: int = 0) -> dict[str, float]:
    """``x - baseline`` per folder (negative = better than the baseline): mean, median, bootstrap
    CI of the mean, and the share of folders where ``x`` is better / worse (ties within 1e-6)."""
    a, b = _as_1d(x), _as_1d(baseline, "baseline")
    if a.shape != b.shape:
        raise ValueError(f"paired_difference: {a.size} values vs {b.size} baseline values; the "
                         "comparison needs the same folders")
    d = a - b
    lo, hi = bootstrap_mean_ci(d, resamples=resamples, confidence=confidence, seed=seed)
    return {"mean": float(d.mean()), "median": float(np.median(d)), "ci_low": lo, "ci_high": hi,
            "confidence": confidence, "better_share": float((d < -1e-6).mean()),
            "worse_share": float((d > 1e-6).mean())}


def paired_quantile_difference(x, baseline, *, q: float = 95.0, resamples: int = 10_000,
                               confidence: float = 0.95, seed: int = 0, chunk: int = 500
                               ) -> dict[str, float]:
    """The difference of the ``q``-th percentiles, ``P_q(x) - P_q(baseline)`` (negative = the
    tail of ``x`` is shorter), with a paired percentile-bootstrap CI: every resample draws the
    same folders for both (seeded, reproducible). Not a percentile of the per-folder
    differences: the tails of the two are compared, each over the same folders."""
    a, b = _as_1d(x), _as_1d(baseline, "baseline")
    if a.shape != b.shape:
        raise ValueError(f"paired_quantile_difference: {a.size} values vs {b.size} baseline "
                         "values; the comparison needs the same folders")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"q: expected a percentile in [0, 100], got {q!r}")

    def tails(idx):
        return np.percentile(a[idx], q, axis=1) - np.percentile(b[idx], q, axis=1)

    lo_q, hi_q = _percentile_bootstrap(a.size, tails, resamples=resamples, confidence=confidence,
                                       seed=seed, chunk=chunk)
    return {"q": float(q), "diff": float(np.percentile(a, q) - np.percentile(b, q)),
            "ci_low": float(lo_q), "ci_high": float(hi_q), "confidence": confidence}


def clairvoyant_gap(x, clairvoyant) -> dict[str, float]:
    """Gap to the per-folder optimum: mean of ``x - c`` (minutes), ``pct`` = 100·mean((x-c)/c)
    (mean relative gap per folder), ``pct_of_means`` = 100·(mean x / mean c - 1)."""
    a, c = _as_1d(x), _as_1d(clairvoyant, "clairvoyant")
    if a.shape != c.shape:
        raise ValueError("clairvoyant_gap: the comparison needs the same folders")
    g = a - c
    return {"mean": float(g.mean()), "pct": float(100.0 * (g / c).mean()),
            "pct_of_means": float(100.0 * (a.mean() / c.mean() - 1.0)), "max": float(g.max()),
            "min": float(g.min())}


def iteration_profile(values) -> dict[str, list[float]]:
    """Per-iteration median, quartiles and IQR of ``values [E, I]``."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"iteration_profile: expected [episodes, iterations], got {v.shape}")
    q1, med, q3 = np.percentile(v, [25, 50, 75], axis=0)
    return {"median": med.tolist(), "q1": q1.tolist(), "q3": q3.tolist(),
            "iqr": (q3 - q1).tolist()}
