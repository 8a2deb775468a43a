"""Figures of docs/model.md §6 as PNG files (matplotlib's object API on the Agg canvas: no pyplot state,
no display needed), each written atomically.

- :func:`boxplot_total_time`: total time per scheduler (paper Figs 3-5);
- :func:`iteration_profile_plot`: per-iteration median ± IQR of time or stress (Figs 6-7);
- :func:`gantt_chart`: one episode's schedule from ``env.schedule(i)``.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hrc_torchrl.files import write_bytes

if TYPE_CHECKING:  # imported where a figure is drawn: matplotlib takes ~0.9 s to import
    from matplotlib.figure import Figure

_COLOURS = {"cobot": "#4C72B0", "operator": "#DD8452", "rest": "#8C8C8C"}


def _figure(**kw) -> Figure:
    from matplotlib.figure import Figure

    return Figure(**kw)


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 150) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return write_bytes(path, buf.getvalue())


def boxplot_total_time(values: Mapping[str, np.ndarray], path: str | os.PathLike, *,
                       title: str = "", ylabel: str = "total time [min]",
                       reference: float | None = None) -> Path:
    """One box per scheduler (whiskers at 1.5·IQR, fliers drawn, mean as a triangle)."""
    names = list(values)
    fig = _figure(figsize=(max(5.0, 1.1 * len(names) + 2.0), 4.0))
    ax = fig.add_subplot()
    ax.boxplot([np.asarray(values[n], dtype=float) for n in names], tick_labels=names,
               whis=1.5, showmeans=True, flierprops={"markersize": 3, "alpha": 0.5})
    if reference is not None:
        ax.axhline(reference, ls="--", lw=0.8, color="grey", label=f"nominal optimum {reference:.3f}")
        ax.legend(loc="best", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    for lab in ax.get_xticklabels():
        lab.set_rotation(20)
    return save_figure(fig, path)


def iteration_profile_plot(profiles: Mapping[str, Mapping[str, Sequence[float]]],
                           path: str | os.PathLike, *, ylabel: str, title: str = "",
                           threshold: float | None = None) -> Path:
    """Median (line) and interquartile band per iteration, one colour per scheduler."""
    fig = _figure(figsize=(7.0, 4.0))
    ax = fig.add_subplot()
    for name, prof in profiles.items():
        med = np.asarray(prof["median"])
        it = np.arange(1, med.size + 1)
        line, = ax.plot(it, med, marker="o", ms=3, label=name)
        ax.fill_between(it, prof["q1"], prof["q3"], color=line.get_color(), alpha=0.2)
    if threshold is not None:
        ax.axhline(threshold, ls="--", lw=0.8, color="red", label=f"threshold {threshold:g}")
    ax.set_xlabel("iteration (folder)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def gantt_chart(schedule: Sequence[Mapping], path: str | os.PathLike, *, title: str = "",
                max_iterations: int | None = None, common_ids: Sequence[int] = ()) -> Path:
    """Bars per agent (and rests) from ``env.schedule(i)`` rows; common tasks are hatched."""
    rows = [r for r in schedule if max_iterations is None or r["iteration"] < max_iterations]
    lanes = ["cobot", "operator"] + (["rest"] if any(r["agent"] == "rest" for r in rows) else [])
    end = max((r["end"] for r in rows), default=1.0)
    fig = _figure(figsize=(min(24.0, max(8.0, 1.2 * end)), 0.8 * len(lanes) + 1.2))
    ax = fig.add_subplot()
    common = set(common_ids)
    for r in rows:
        y = lanes.index(r["agent"])
        ax.barh(y, r["end"] - r["start"], left=r["start"], height=0.6,
                color=_COLOURS[r["agent"]], edgecolor="black", linewidth=0.5,
                hatch="//" if r["task"] in common else None)
        label = "rest" if r["task"] is None else str(r["task"])
        ax.text(0.5 * (r["start"] + r["end"]), y, label, ha="center", va="center", fontsize=7)
    iters = sorted({r["iteration"] for r in rows})
    for it in iters[1:]:
        first = min(r["start"] for r in rows if r["iteration"] == it and r["agent"] != "rest")
        ax.axvline(first, color="grey", lw=0.6, ls=":")
    ax.set_yticks(range(len(lanes)), lanes)
    ax.invert_yaxis()
    ax.set_xlabel("time [min]")
    ax.set_title(title)
    ax.grid(axis="x", alpha=0.3)
    return save_figure(fig, path)
