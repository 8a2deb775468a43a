"""Comparison across runs (seeds): ``python -m hrc_torchrl.compare PATH... [--out DIR]``.

Each PATH is an evaluation run directory (``results.json``, from ``python -m hrc_torchrl.evaluate``),
a training run directory (``eval_summary.json``, from ``python -m hrc_torchrl.train``; reported as
scheduler ``rl`` with source ``train``), a multirun directory holding either (searched
recursively), or one of those files. Runs are grouped by scenario × assembly × scheduler × source
(runs on different assemblies are never pooled: the assembly is told apart by its content hash,
recorded by both file kinds as ``assembly: {name, hash, num_tasks}``; files without it form a
group of their own, labelled ``unknown``), and for each group the table gives, in minutes:

- ``runs``: the number of runs (seeds); ``seeds`` in the CSV names them: ``e<eval_seed>`` for an
  evaluation (``e<eval_seed>,s<training seed>`` for its ``rl``), ``s<seed>`` for a training run;
- ``mean``: the mean over runs of each run's mean total time, with a two-sided t-interval across
  runs (``--confidence``, default 95%); a single run has no interval (``n=1``);
- ``IQM``: the interquartile mean (``scipy.stats.trim_mean(x, 0.25)``: the mean after dropping
  ⌊n/4⌋ values at each end) over every episode of the group pooled from the runs'
  ``episodes.csv``; where a run has no per-episode file (training summaries, ``output.csv=false``)
  it is taken over the run means instead (column ``basis``: ``episodes`` or ``runs``);
- ``p95``: the 95th percentile of the pooled episodes (basis ``episodes``), else the mean of the
  runs' own p95;
- setup 2 (stress) only: the share of decision steps after which Λ ≥ Λ* and the number of rests
  per episode (means over runs, for the schedulers that report them).

Writes ``compare.md`` (the markdown table), ``compare.csv`` (the same numbers, full precision),
``compare_runs.csv`` (one row per run and scheduler: what the table was computed from) and
``compare.png`` (per scenario: each scheduler's mean with its CI as an error bar, run means as
dots) into ``--out`` (default ``outputs/compare/<time>``), and prints the table.
Per-episode statistics come from :mod:`hrc_torchrl.evaluation.metrics`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from hrc_torchrl import files
from hrc_torchrl.evaluation import metrics
from hrc_torchrl.evaluation.figures import save_figure
from hrc_torchrl.schedulers.registry import SCHEDULER_NAMES

RESULTS = "results.json"        # evaluation run (python -m hrc_torchrl.evaluate)
TRAIN_SUMMARY = "eval_summary.json"  # training run (python -m hrc_torchrl.train)
_SKIP_DIRS = {"wandb", ".hydra", ".submitit", "checkpoints"}
_SCENARIO_ORDER = ("low_variance", "high_variance", "bimodal", "stress", "measured")
UNKNOWN_ASSEMBLY = "unknown"


class CompareError(ValueError):
    """A path without results, or a results file that cannot be read."""


@dataclass
class RunRecord:
    """One scheduler in one run: the numbers the comparison is computed from (minutes)."""

    path: Path  # the results.json / eval_summary.json file
    scenario: str
    scheduler: str
    source: str  # "evaluate" | "train"
    seed: str  # what tells runs apart: "e<eval_seed>" (+ ",s<training seed>" for rl); "s<seed>"
    episodes: int
    iterations: int
    mean: float
    p95: float
    steps_above_share: float | None = None
    rests_mean: float | None = None
    total_times: np.ndarray | None = None  # per episode, from episodes.csv
    assembly: str = UNKNOWN_ASSEMBLY  # the assembly's name (``unknown``: not recorded)
    assembly_hash: str | None = None  # its content hash; None when the file does not record it

    @property
    def assembly_key(self) -> str:
        """What tells assemblies apart: the content hash, else (not recorded) the name."""
        return self.assembly_hash or f"?{self.assembly}"


def _assembly_of(value) -> tuple[str, str | None]:
    """(name, hash) from a file's ``assembly`` entry: an identity mapping ``{name, hash,
    num_tasks}``; a bare name (older evaluations) has no hash; absent: ``unknown``."""
    if isinstance(value, dict):
        h = value.get("hash")
        return str(value.get("name") or UNKNOWN_ASSEMBLY), str(h) if h else None
    if isinstance(value, str) and value:
        return value, None
    return UNKNOWN_ASSEMBLY, None


@dataclass
class GroupRow:
    """One line of the comparison table."""

    scenario: str
    assembly: str  # label: the assembly's name (with its hash where two share a name)
    assembly_hash: str | None
    scheduler: str
    source: str
    runs: int
    seeds: list[str]
    mean: float
    std: float | None  # sd of the run means (ddof=1); None for one run
    ci_low: float | None
    ci_high: float | None
    confidence: float
    iqm: float
    p95: float
    basis: str  # "episodes" (pooled per-episode values) | "runs" (run-level values)
    episodes: int  # pooled episodes (0 when basis = runs)
    iterations: int
    steps_above_share: float | None = None
    rests_mean: float | None = None
    run_means: list[float] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------- reading runs
def find_result_files(paths: Iterable[str | Path]) -> list[Path]:
    """Every ``results.json`` / ``eval_summary.json`` under ``paths`` (files taken as given),
    deduplicated, in a stable order. Raises :class:`CompareError` for a path that does not exist
    or holds no results."""
    found: dict[Path, None] = {}
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise CompareError(f"{p}: no such file or directory")
        if p.is_file():
            if p.name not in (RESULTS, TRAIN_SUMMARY):
                raise CompareError(f"{p}: expected a run directory, a multirun directory, "
                                   f"{RESULTS} or {TRAIN_SUMMARY}")
            files = [p]
        else:
            files = sorted(f for name in (RESULTS, TRAIN_SUMMARY) for f in p.rglob(name)
                           if not _SKIP_DIRS.intersection(f.relative_to(p).parts[:-1]))
            if not files:
                raise CompareError(f"{p}: no {RESULTS} (evaluation run) or {TRAIN_SUMMARY} "
                                   "(training run) found in it or below it")
        for f in files:
            found.setdefault(f.resolve(), None)
    return list(found)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CompareError(f"{path}: cannot read it as JSON ({exc})") from None


def _episode_columns(csv_path: Path) -> dict[str, dict[str, np.ndarray]]:
    """``episodes.csv`` -> {scheduler: {column: values in episode order}} (numeric columns)."""
    cols: dict[str, dict[str, list]] = {}
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            d = cols.setdefault(row["scheduler"], {})
            for k in ("episode", "total_time", "num_rests", "num_steps", "steps_above_threshold"):
                d.setdefault(k, []).append(row.get(k) or "nan")
    return {s: {k: np.asarray(v, dtype=np.float64) for k, v in d.items()}
            for s, d in cols.items()}


def _records_from_results(path: Path) -> list[RunRecord]:
    res = _read_json(path)
    try:
        meta, stats = res["meta"], res["stats"]
        scenario = meta["scenario"]
    except (KeyError, TypeError):
        raise CompareError(f"{path}: not an evaluation results file (no meta.scenario / "
                           "stats)") from None
    iterations = int(meta.get("iterations", 1))
    asm_name, asm_hash = _assembly_of(meta.get("assembly"))
    per_episode = {}
    csv_path = path.with_name("episodes.csv")
    if csv_path.is_file():
        per_episode = _episode_columns(csv_path)
    out = []
    for name, s in stats.items():
        t = s["total_time"]
        ep = per_episode.get(name)
        times = None
        if ep is not None and ep["total_time"].size == int(t["n"]):
            times = ep["total_time"][np.argsort(ep["episode"], kind="stable")]
        share = (s.get("steps_above_threshold") or {}).get("share")
        rests = (s.get("num_rests") or {}).get("mean")
        seed = f"e{meta.get('eval_seed')}"
        if name == "rl":
            seed += f",{_checkpoint_seed(meta.get('checkpoint'))}"
        out.append(RunRecord(path=path, scenario=scenario, scheduler=name, source="evaluate",
                             seed=seed, episodes=int(t["n"]),
                             iterations=iterations, mean=float(t["mean"]), p95=float(t["p95"]),
                             steps_above_share=share, rests_mean=rests, total_times=times,
                             assembly=asm_name, assembly_hash=asm_hash))
    return out


def _checkpoint_seed(checkpoint: str | list[str] | None) -> str:
    """``s<seed>`` of the training run a checkpoint (file or run dir) comes from, read from that
    run's config.yaml; the checkpoint path itself when there is none. A list of several (a seed
    ensemble) gives ``ensemble s0+s1+...``."""
    if isinstance(checkpoint, list):
        if len(checkpoint) == 1:
            return _checkpoint_seed(checkpoint[0])
        if checkpoint:
            return "ensemble " + "+".join(_checkpoint_seed(c) for c in checkpoint)
    if not checkpoint:
        return "no checkpoint"
    ck = Path(checkpoint)
    run_dir = ck if ck.is_dir() else (ck.parent.parent if ck.parent.name == "checkpoints"
                                      else ck.parent)
    cfg_path = run_dir / "config.yaml"
    if cfg_path.is_file():
        from omegaconf import OmegaConf

        seed = OmegaConf.select(OmegaConf.load(cfg_path), "seed", default=None)
        if seed is not None:
            return f"s{seed}"
    return str(checkpoint)


def _record_from_train(path: Path) -> RunRecord:
    s = _read_json(path)
    try:
        scenario, mean = s["scenario"], float(s["eval_total_time_mean"])
    except (KeyError, TypeError, ValueError):
        raise CompareError(f"{path}: not a training summary (no scenario / "
                           "eval_total_time_mean)") from None
    iterations = 15 if scenario == "stress" else 1
    cfg_path = path.with_name("config.yaml")
    if cfg_path.is_file():
        from omegaconf import OmegaConf

        iterations = int(OmegaConf.select(OmegaConf.load(cfg_path), "scenario.iterations",
                                          default=iterations))
    asm_name, asm_hash = _assembly_of(s.get("assembly"))
    return RunRecord(path=path, scenario=scenario, scheduler="rl", source="train",
                     seed=f"s{s.get('seed')}", episodes=int(s.get("episodes_evaluated", 0)),
                     iterations=iterations, mean=mean,
                     p95=float(s.get("eval_total_time_p95", math.nan)),
                     steps_above_share=s.get("eval_steps_above_share"),
                     rests_mean=s.get("eval_rests_mean"), assembly=asm_name,
                     assembly_hash=asm_hash)


def load_records(paths: Iterable[str | Path]) -> list[RunRecord]:
    """Every (run, scheduler) found under ``paths``."""
    records: list[RunRecord] = []
    for f in find_result_files(paths):
        if f.name == RESULTS:
            records += _records_from_results(f)
        else:
            records.append(_record_from_train(f))
    return records


# ---------------------------------------------------------------------------- statistics
def t_interval(values: Sequence[float], confidence: float = 0.95
               ) -> tuple[float, float | None, float | None, float | None]:
    """Mean, sd (ddof=1) and two-sided Student-t interval of the mean of ``values`` (one value
    per run); sd and interval are None for a single value."""
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        raise ValueError("t_interval: expected at least one value")
    m = float(a.mean())
    if a.size == 1:
        return m, None, None, None
    from scipy import stats

    sd = float(a.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2.0, df=a.size - 1)) * sd / math.sqrt(a.size)
    return m, sd, m - half, m + half


def interquartile_mean(values: Sequence[float]) -> float:
    """IQM: the mean after dropping ⌊n/4⌋ values at each end (``scipy.stats.trim_mean``)."""
    from scipy import stats

    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.size == 0:
        raise ValueError("interquartile_mean: expected at least one value")
    return float(stats.trim_mean(a, 0.25))


def _sort_key(scenario: str, assembly: str, scheduler: str, source: str) -> tuple:
    """Scenario (paper order), assembly (unknown last), scheduler (registry order), source."""
    def rank(x, order):
        return (order.index(x), "") if x in order else (len(order), x)

    return (*rank(scenario, _SCENARIO_ORDER), assembly == UNKNOWN_ASSEMBLY, assembly,
            *rank(scheduler, SCHEDULER_NAMES), source)


def _mean_or_none(xs: Iterable[float | None]) -> float | None:
    vals = [float(x) for x in xs if x is not None]
    return float(np.mean(vals)) if vals else None


def compare(records: Sequence[RunRecord], confidence: float = 0.95) -> list[GroupRow]:
    """Group ``records`` by scenario × assembly (content hash) × scheduler × source and compute
    the table's numbers; runs on different assemblies are never pooled."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a level in (0, 1), got {confidence!r}")
    groups: dict[tuple[str, str, str, str], list[RunRecord]] = {}
    for r in records:
        groups.setdefault((r.scenario, r.assembly_key, r.scheduler, r.source), []).append(r)
    labels = _assembly_labels(records)
    rows = []
    for key in sorted(groups, key=lambda k: _sort_key(k[0], labels[k[1]], k[2], k[3])):
        rs = groups[key]
        means = [r.mean for r in rs]
        m, sd, lo, hi = t_interval(means, confidence)
        notes = []
        pooled = all(r.total_times is not None for r in rs)
        if pooled:
            x = np.concatenate([r.total_times for r in rs])
            s = metrics.summary(x)
            iqm, p95, basis, n_ep = interquartile_mean(x), s["p95"], "episodes", int(s["n"])
        else:
            iqm, p95 = interquartile_mean(means), float(np.mean([r.p95 for r in rs]))
            basis, n_ep = "runs", 0
        seeds = [r.seed for r in rs]
        if len(set(seeds)) < len(seeds):
            notes.append("runs share a seed: they are not independent replicates")
        if len({r.episodes for r in rs}) > 1:
            notes.append(f"episodes per run differ: {sorted({r.episodes for r in rs})}")
        iterations = max(r.iterations for r in rs)
        stress = iterations > 1
        rows.append(GroupRow(
            scenario=key[0], assembly=labels[key[1]], assembly_hash=rs[0].assembly_hash,
            scheduler=key[2], source=key[3], runs=len(rs), seeds=seeds,
            mean=m, std=sd, ci_low=lo, ci_high=hi, confidence=confidence, iqm=iqm, p95=p95,
            basis=basis, episodes=n_ep, iterations=iterations,
            steps_above_share=_mean_or_none(r.steps_above_share for r in rs) if stress else None,
            rests_mean=_mean_or_none(r.rests_mean for r in rs) if stress else None,
            run_means=means, notes=notes))
    return rows


def _assembly_labels(records: Sequence[RunRecord]) -> dict[str, str]:
    """assembly_key -> table label: the name, with the hash where two assemblies share a name
    (and ``(no hash)`` for a name recorded without one)."""
    by_name: dict[str, set[str]] = {}
    for r in records:
        by_name.setdefault(r.assembly, set()).add(r.assembly_key)
    labels = {}
    for r in records:
        shared = len(by_name[r.assembly]) > 1
        if r.assembly_hash is None:
            labels[r.assembly_key] = r.assembly if r.assembly == UNKNOWN_ASSEMBLY or not shared \
                else f"{r.assembly} (no hash)"
        else:
            labels[r.assembly_key] = f"{r.assembly} ({r.assembly_hash})" if shared else r.assembly
    return labels


# ---------------------------------------------------------------------------- outputs
def _f(x: float | None, nd: int = 3) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def markdown_table(rows: Sequence[GroupRow]) -> str:
    """The comparison table (minutes)."""
    if not rows:
        return ""
    pct = f"{100 * rows[0].confidence:g}%"
    stress = any(r.iterations > 1 for r in rows)
    cols = ["scenario", "assembly", "scheduler", "source", "runs", f"mean [{pct} CI]", "IQM",
            "p95", "basis"]
    if stress:
        cols += ["steps ≥ Λ*", "rests"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        ci = f"{_f(r.mean)} [{_f(r.ci_low)}, {_f(r.ci_high)}]" if r.ci_low is not None \
            else f"{_f(r.mean)} (n=1, no CI)"
        cells = [r.scenario, r.assembly, r.scheduler, r.source, str(r.runs), ci, _f(r.iqm),
                 _f(r.p95), r.basis]
        if stress:
            cells += [f"{100 * r.steps_above_share:.1f}%" if r.steps_above_share is not None
                      else "—", _f(r.rests_mean, 2)]
        lines.append("| " + " | ".join(cells) + " |")
    notes = [f"- {r.scenario}/{r.assembly}/{r.scheduler} ({r.source}): {n}"
             for r in rows for n in r.notes]
    if notes:
        lines += ["", *notes]
    return "\n".join(lines)


CSV_COLUMNS = ["scenario", "assembly", "assembly_hash", "scheduler", "source", "runs", "seeds",
               "mean", "std", "ci_low", "ci_high", "confidence", "iqm", "p95", "basis",
               "episodes", "iterations", "steps_above_share", "rests_mean"]
RUNS_COLUMNS = ["scenario", "assembly", "assembly_hash", "scheduler", "source", "seed",
                "episodes", "mean", "p95", "steps_above_share", "rests_mean", "per_episode",
                "path"]


def _cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return "" if not math.isfinite(x) else repr(x)
    return str(x)


def table_rows(rows: Sequence[GroupRow]) -> list[list[str]]:
    return [[_cell(getattr(r, c)) if c != "seeds" else " ".join(str(s) for s in r.seeds)
             for c in CSV_COLUMNS] for r in rows]


def comparison_figure(rows: Sequence[GroupRow], path: str | Path) -> Path:
    """Per scenario and assembly (one panel each): scheduler means with their CI as error bars
    (none for a single run) and each run's mean as a dot."""
    from matplotlib.figure import Figure

    panels = list(dict.fromkeys((r.scenario, r.assembly) for r in rows))
    width = max(4.0, 0.9 * max(sum((r.scenario, r.assembly) == p for r in rows)
                               for p in panels) + 2.0)
    fig = Figure(figsize=(width * len(panels), 4.2))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    pct = f"{100 * rows[0].confidence:g}%"
    for ax, (scen, asm) in zip(axes, panels, strict=True):
        rs = [r for r in rows if (r.scenario, r.assembly) == (scen, asm)]
        x = np.arange(len(rs))
        for i, r in enumerate(rs):
            ax.scatter(np.full(len(r.run_means), i) + 0.12, r.run_means, s=10, color="grey",
                       alpha=0.6, zorder=2)
            err = None if r.ci_low is None else [[r.mean - r.ci_low], [r.ci_high - r.mean]]
            ax.errorbar([i], [r.mean], yerr=err, fmt="o", capsize=4, color="#4C72B0", zorder=3)
        labels = [f"{r.scheduler}{' (train)' if r.source == 'train' else ''}\nn={r.runs}"
                  for r in rs]
        ax.set_xticks(x, labels, fontsize=8)
        ax.set_xlim(-0.6, len(rs) - 0.4)
        ax.set_title(f"{scen} ({asm})")
        ax.set_ylabel("mean total time per run [min]")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"mean over runs with {pct} t-interval (dots: run means)", fontsize=10)
    return save_figure(fig, path)


def write_outputs(rows: Sequence[GroupRow], records: Sequence[RunRecord], out: str | Path
                  ) -> dict[str, Path]:
    """``compare.md``, ``compare.csv``, ``compare_runs.csv`` and ``compare.png`` into ``out``."""
    out = Path(out)
    runs = [[r.scenario, r.assembly, _cell(r.assembly_hash), r.scheduler, r.source, r.seed,
             r.episodes, repr(r.mean), _cell(r.p95), _cell(r.steps_above_share),
             _cell(r.rests_mean), int(r.total_times is not None), str(r.path)]
            for r in sorted(records, key=lambda r: (*_sort_key(r.scenario, r.assembly,
                                                                r.scheduler, r.source),
                                                     r.assembly_key, str(r.path)))]
    return {
        "markdown": files.write_text(out / "compare.md", markdown_table(rows) + "\n"),
        "csv": files.write_csv(out / "compare.csv", CSV_COLUMNS, table_rows(rows)),
        "runs_csv": files.write_csv(out / "compare_runs.csv", RUNS_COLUMNS, runs),
        "figure": comparison_figure(rows, out / "compare.png"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m hrc_torchrl.compare",
        description="Compare evaluation / training runs across seeds (see the module docstring).")
    ap.add_argument("paths", nargs="+", metavar="PATH",
                    help="evaluation or training run directories, multirun directories, or "
                         f"{RESULTS} / {TRAIN_SUMMARY} files")
    ap.add_argument("--out", default=None,
                    help="output directory (default: outputs/compare/<time>)")
    ap.add_argument("--confidence", type=float, default=0.95,
                    help="confidence level of the t-interval across runs (default 0.95)")
    args = ap.parse_args(argv)
    try:
        if not 0.0 < args.confidence < 1.0:
            raise CompareError(f"--confidence: expected a level in (0, 1), got {args.confidence}")
        records = load_records(args.paths)
        rows = compare(records, args.confidence)
    except CompareError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"outputs/compare/{datetime.now():%Y-%m-%d_%H-%M-%S}")
    n_files = len({r.path for r in records})
    print(f"{n_files} result file(s), {len(rows)} scenario × assembly × scheduler group(s); "
          "total time [min]\n")
    print(markdown_table(rows))
    written = write_outputs(rows, records, out)
    print(f"\nwritten: {', '.join(str(p) for p in written.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
