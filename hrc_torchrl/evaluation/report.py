"""From per-folder results to the report: ``results.json`` content, ``episodes.csv`` rows and
the markdown summary table."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from hrc_torchrl.evaluation import metrics
from hrc_torchrl.evaluation.runner import EpisodeResults

BASELINE = "static"
BOUND = "clairvoyant"


def scheduler_stats(res: EpisodeResults, all_results: Mapping[str, EpisodeResults], *,
                    threshold: float, bootstrap: Mapping, iterations: int,
                    paired_with: Sequence[str] = (BASELINE,)) -> dict:
    """Statistics of one scheduler (docs/model.md §6); paired comparisons use the same folders.

    ``vs_<ref>`` for each ``ref`` of ``paired_with`` that was run (other than this scheduler):
    the paired mean difference of total time, this scheduler minus ``ref``, with its bootstrap CI,
    and under ``"p95"`` the difference of the two 95th percentiles with its paired bootstrap CI.
    """
    out: dict = {"total_time": metrics.summary(res.total_time), "wall_s": res.wall_s}
    for ref in paired_with:
        base = all_results.get(ref)
        if base is not None and res.name != ref:
            boot = {"resamples": int(bootstrap.get("resamples", 10_000)),
                    "confidence": float(bootstrap.get("confidence", 0.95)),
                    "seed": int(bootstrap.get("seed", 0))}
            out[f"vs_{ref}"] = metrics.paired_difference(res.total_time, base.total_time, **boot)
            out[f"vs_{ref}"]["p95"] = metrics.paired_quantile_difference(
                res.total_time, base.total_time, q=95.0, **boot)
    bound = all_results.get(BOUND)
    if bound is not None and res.name != BOUND:
        out["vs_clairvoyant"] = metrics.clairvoyant_gap(res.total_time, bound.total_time)
        out["vs_clairvoyant"]["below_bound"] = int(
            (res.total_time < bound.total_time - 1e-4).sum())
    if res.optimal is not None:
        out["not_optimal"] = int((~res.optimal).sum())
        out["not_optimal_episodes"] = np.flatnonzero(~res.optimal)[:100].tolist()
    if res.is_policy:
        out["return"] = metrics.summary(res.returns)
        out["num_rests"] = {"mean": float(res.num_rests.mean()),
                            "median": float(np.median(res.num_rests)),
                            "max": int(res.num_rests.max())}
        steps = res.num_steps.sum()
        out["steps_above_threshold"] = {
            "share": float(res.steps_above_threshold.sum() / steps) if steps else 0.0,
            "mean_per_episode": float(res.steps_above_threshold.mean()),
            "threshold": threshold}
        if iterations > 1:
            out["iteration_time"] = metrics.iteration_profile(res.iteration_times)
            out["iteration_stress"] = metrics.iteration_profile(res.iteration_stress)
            out["final_stress"] = metrics.summary(res.iteration_stress[:, -1])
    out.update(res.info)
    return out


def episode_rows(results: Mapping[str, EpisodeResults], iterations: int
                 ) -> tuple[list[str], list[list]]:
    """One row per folder and scheduler (long format)."""
    header = ["episode", "scheduler", "total_time", "return", "num_rests", "num_steps",
              "steps_above_threshold", "solver_optimal"]
    if iterations > 1:
        header += [f"iter_time_{i + 1}" for i in range(iterations)]
        header += [f"iter_stress_{i + 1}" for i in range(iterations)]
    rows = []
    for name, r in results.items():
        for e in range(r.total_time.shape[0]):
            row: list = [e, name, f"{r.total_time[e]:.6f}"]
            if r.is_policy:
                row += [f"{r.returns[e]:.6f}", int(r.num_rests[e]), int(r.num_steps[e]),
                        int(r.steps_above_threshold[e]), ""]
            else:
                row += ["", "", "", "", "" if r.optimal is None else int(r.optimal[e])]
            if iterations > 1:
                if r.is_policy:
                    row += [f"{x:.6f}" for x in r.iteration_times[e]]
                    row += [f"{x:.6f}" for x in r.iteration_stress[e]]
                else:
                    row += [""] * (2 * iterations)
            rows.append(row)
    return header, rows


def _fmt(x, nd: int = 3) -> str:
    return "" if x is None else f"{x:.{nd}f}"


def markdown_table(stats: Mapping[str, Mapping], iterations: int,
                   paired_with: Sequence[str] = (BASELINE,)) -> str:
    """The summary table printed by the evaluate entry point (times in minutes): one
    "Δ vs <ref> [95% CI]" column (mean) per ``paired_with`` reference that was run, then one
    "Δ p95 vs <ref> [95% CI]" column each (the difference of the 95th percentiles)."""
    refs = [r for r in paired_with if r in stats] or [BASELINE]
    cols = ["scheduler", "mean", "median", "p90", "p95", "p99", "max", "CVaR90", "outliers",
            *(f"Δ vs {r} [95% CI]" for r in refs), *(f"Δ p95 vs {r} [95% CI]" for r in refs)]
    has_bound = any("vs_clairvoyant" in s for s in stats.values())
    if has_bound:
        cols += ["gap to clairvoyant"]
    if iterations > 1:
        cols += ["rests", "steps ≥ Λ*", "final Λ (median)", "return"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for name, s in stats.items():
        t = s["total_time"]
        row = [name, _fmt(t["mean"]), _fmt(t["median"]), _fmt(t["p90"]), _fmt(t["p95"]),
               _fmt(t["p99"]), _fmt(t["max"]), _fmt(t["cvar90"]), str(t["outliers"])]
        for r in refs:
            d = s.get(f"vs_{r}")
            row.append(f"{d['mean']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]" if d else "—")
        for r in refs:
            d = (s.get(f"vs_{r}") or {}).get("p95")
            row.append(f"{d['diff']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]" if d else "—")
        if has_bound:
            g = s.get("vs_clairvoyant")
            if g:
                row.append(f"{g['mean']:.3f} ({g['pct']:.2f}%)")
            elif "not_optimal" in s:
                row.append(f"bound ({s['not_optimal']} not proven optimal)")
            else:
                row.append("—")
        if iterations > 1:
            if "return" in s:
                row += [_fmt(s["num_rests"]["mean"], 2),
                        f"{100 * s['steps_above_threshold']['share']:.1f}%",
                        _fmt(s["final_stress"]["median"]), _fmt(s["return"]["mean"], 2)]
            else:
                row += ["—"] * 4
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def iteration_table(stats: Mapping[str, Mapping], key: str = "iteration_time", nd: int = 2
                    ) -> str:
    """Setup 2: per-iteration median (IQR) of ``iteration_time`` or ``iteration_stress``."""
    rows = {n: s[key] for n, s in stats.items() if key in s}
    if not rows:
        return ""
    iters = len(next(iter(rows.values()))["median"])
    cols = ["scheduler"] + [str(i + 1) for i in range(iters)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for name, p in rows.items():
        cells = [f"{m:.{nd}f} ({q:.{nd}f})" for m, q in zip(p["median"], p["iqr"], strict=True)]
        lines.append("| " + " | ".join([name, *cells]) + " |")
    return "\n".join(lines)
