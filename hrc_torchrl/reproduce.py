"""Paper reproduction: train + evaluate the four paper scenarios and write ``docs/results.md``.

    python -m hrc_torchrl.reproduce                      # seeds 0 1 2, 1000 evaluation folders
    python -m hrc_torchrl.reproduce --seeds 0 --eval-episodes 200 --out /tmp/report   # smaller

Steps (each one a command whose outputs stay under ``--work``):
1. a Hydra multirun of ``hrc_torchrl.train`` over scenario × seed (the four paper scenarios);
2. three ablation multiruns on ``high_variance`` and ``bimodal``: ``env.obs_mode=extended``,
   ``reward=task_duration`` (the paper's literal eq. 2) and ``reward.shaping=makespan``;
3. the ``+experiment=tuned`` multirun on the same two scenarios (beyond the paper: extended
   observation + potential-based shaping + 8x the budget, ``conf/experiment/tuned.yaml``), which
   answers the quality target (RL vs ``TUNED_BASELINES`` on mean and p95);
4. ``hrc_torchrl.evaluate`` of every trained policy against every applicable baseline on the
   same evaluation folders (common random numbers, ``eval_seed`` disjoint from training seeds),
   and, with two or more seeds, of the tuned policies' seed ensemble (greedy on their mean Q);
5. the report: tables, the paper's claims answered with these numbers, and figures copied to
   ``<out>/figures``. Each claim is first computed as a :class:`Verdict` (claim, criterion, the
   numbers per seed, each part of the criterion, whether it holds) by a pure function of the
   evaluation results, then rendered to markdown with its criterion next to it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PAPER_SCENARIOS = ("low_variance", "high_variance", "bimodal", "stress")
ABLATION_SCENARIOS = ("high_variance", "bimodal")
ABLATIONS = {"obs_extended": ["env.obs_mode=extended"], "reward_task_duration":
             ["reward=task_duration"], "reward_shaping": ["reward.shaping=makespan"]}
TUNED = ["+experiment=tuned"]
# the quality target's opponents; `dispatch` re-plans the split of the common tasks at every
# decision, `dispatch_greedy` is the textbook dispatching rule (exclusive tasks first, longest
# first)
TUNED_BASELINES = ("static", "static_saa", "dispatch", "dispatch_greedy")
SIMILAR_PCT = 1.0  # claim 1: "RL ≈ static" means |mean paired difference| < 1% of static's mean
REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout that holds the package


def report_path(path: Path) -> str:
    """``path`` as the report names it: relative to the repository root when it lies inside it,
    else relative to the current directory, so that a report never holds the absolute paths of
    the machine it was generated on."""
    path = Path(path).resolve()
    if path.is_relative_to(REPO_ROOT):
        return path.relative_to(REPO_ROOT).as_posix()
    return Path(os.path.relpath(path, Path.cwd())).as_posix()


def _run(cmd: list[str], log) -> float:
    log("$ " + " ".join(cmd))
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


def train_multirun(work: Path, name: str, scenarios, seeds, extra: list[str], jobs: int,
                   log) -> float:
    cmd = [sys.executable, "-m", "hrc_torchrl.train", "-m",
           f"scenario={','.join(scenarios)}", f"seed={','.join(map(str, seeds))}",
           "logger=csv", "train.progress_bar=false", f"hydra.sweep.dir={work / name}",
           "hydra.sweep.subdir=${scenario.name}-s${seed}", *extra]
    if jobs > 1:
        cmd += ["hydra/launcher=local_parallel", f"hydra.launcher.n_jobs={jobs}"]
    return _run(cmd, log)


def _policy_checkpoint(run_dir: Path) -> Path:
    """The policy with the best greedy return on the training run's validation folders
    (train.eval_seed, disjoint from the evaluation folders); the last policy if none was kept."""
    ckpt = run_dir / "checkpoints" / "best.pt"
    return ckpt if ckpt.is_file() else run_dir / "checkpoints" / "final.pt"


def evaluate_run(run_dir: Path | list[Path], out_dir: Path, scenario: str, episodes: int,
                 schedulers: list[str] | None, extra: list[str]) -> dict:
    """Evaluate one training run's policy, or (a list of run dirs) their seed ensemble."""
    from hrc_torchrl.config import compose_config
    from hrc_torchrl.evaluate import evaluate

    if isinstance(run_dir, list):
        ckpt = "[" + ",".join(str(_policy_checkpoint(r)) for r in run_dir) + "]"
    else:
        ckpt = str(_policy_checkpoint(run_dir))
    ovs = [f"scenario={scenario}", f"episodes={episodes}", f"checkpoint={ckpt}", "logger=none",
           *extra]
    if schedulers:
        ovs.append(f"schedulers=[{','.join(schedulers)}]")
    cfg = compose_config(ovs, config_name="evaluate")
    return evaluate(cfg, out_dir, log=lambda s: None)  # checks and loads cfg.checkpoint


# ----------------------------------------------------------------------------- report helpers
def _tt(stats: dict, name: str, key: str = "mean") -> float:
    return float(stats[name]["total_time"][key])


def _seed_summary(per_seed: list[dict], name: str, key: str) -> str:
    vals = np.array([_tt(r["stats"], name, key) for r in per_seed])
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{vals.mean():.3f} (seeds: {', '.join(f'{v:.3f}' for v in vals)})"


def paired_vs(result: dict, name: str, base: str) -> dict:
    """Paired difference ``name - base`` of total time over the evaluation's folders."""
    import csv

    from hrc_torchrl.evaluation.metrics import paired_difference

    times: dict[str, dict[int, float]] = {name: {}, base: {}}
    with open(Path(result["_dir"]) / "episodes.csv", newline="") as f:
        for row in csv.DictReader(f):
            if row["scheduler"] in times:
                times[row["scheduler"]][int(row["episode"])] = float(row["total_time"])
    eps = sorted(times[name])
    return paired_difference(np.array([times[name][e] for e in eps]),
                             np.array([times[base][e] for e in eps]), seed=0)


# ----------------------------------------------------------------------------- verdicts (data)
@dataclass(frozen=True)
class Interval:
    """A mean paired difference ``x − baseline`` of total time over the same folders (minutes;
    negative = ``x`` is faster) with the bounds of its 95% bootstrap CI."""

    mean: float
    ci_low: float
    ci_high: float

    @classmethod
    def of(cls, d: Mapping) -> Interval:
        """From a ``paired_difference`` dict (``vs_static`` in results.json, :func:`paired_vs`)."""
        return cls(float(d["mean"]), float(d["ci_low"]), float(d["ci_high"]))

    def md(self, unit: str = "") -> str:
        return f"{self.mean:+.3f}{unit} [{self.ci_low:+.3f}, {self.ci_high:+.3f}]"


@dataclass(frozen=True)
class Verdict:
    """One claim answered with the evaluation's numbers; the report renders it last.

    - ``claim``: ``"1"``–``"4"`` (the paper's claims), ``"dispatch"`` (RL vs the online
      ``dispatch`` rule, beyond the paper) or ``"target"`` (the tuned policies' quality target
      against ``baseline``);
    - ``statement``, ``criterion``: the claim and the test it is held to, in words;
    - ``numbers``: named tuples with one entry per evaluation (per seed, in seed order), in
      minutes unless named otherwise (``delta``: :class:`Interval` of RL − ``baseline``;
      ``pct``: % of static's mean; ``outliers_*``: counts; ``share_*``: fraction of decision
      steps; ``return_*``: eq. 3 return); the one scalar is claim 1's ``static_mean``, static's
      mean total time averaged over seeds;
    - ``components``: each part of the criterion (it holds on every seed or not);
    - ``holds``: whether the statement is true: every component for claims 1–4 and the target,
      ``rl_better`` for ``"dispatch"`` (whose components are the two one-sided outcomes).
    """

    claim: str
    scenario: str
    baseline: str
    statement: str
    criterion: str
    numbers: Mapping[str, tuple | float]
    components: Mapping[str, bool]
    holds: bool


def _rl_vs_static(rows: Sequence[Mapping]) -> tuple[Interval, ...]:
    return tuple(Interval.of(r["stats"]["rl"]["vs_static"]) for r in rows)


def similar_verdict(rows: Sequence[Mapping]) -> Verdict:
    """Claim 1 on ``low_variance`` (``rows``: one evaluation per seed): RL ≈ static."""
    static = float(np.mean([_tt(r["stats"], "static") for r in rows]))
    ds = _rl_vs_static(rows)
    pct = tuple(100 * d.mean / static for d in ds)
    similar = all(abs(p) < SIMILAR_PCT for p in pct)
    return Verdict(
        "1", "low_variance", "static", "Low variance: RL ≈ static.",
        f"the mean paired difference RL − static is within ±{SIMILAR_PCT:.0f}% of static's "
        "mean, for every seed.",
        {"delta": ds, "pct": pct, "static_mean": static}, {"similar": similar}, similar)


def beats_static_verdict(claim: str, scenario: str, rows: Sequence[Mapping]) -> Verdict:
    """Claims 2 (``high_variance``) and 3 (``bimodal``): RL beats static, with fewer outliers."""
    ds = _rl_vs_static(rows)
    out_rl = tuple(int(r["stats"]["rl"]["total_time"]["outliers"]) for r in rows)
    out_st = tuple(int(r["stats"]["static"]["total_time"]["outliers"]) for r in rows)
    beats = all(d.ci_high < 0 for d in ds)
    fewer = all(a < b for a, b in zip(out_rl, out_st, strict=True))
    return Verdict(
        claim, scenario, "static", f"{scenario}: RL beats static, with far fewer outliers.",
        "the 95% bootstrap CI of the paired difference lies below 0 for every seed, and RL has "
        "fewer box-plot outliers (1.5·IQR) than static.",
        {"delta": ds, "outliers_rl": out_rl, "outliers_static": out_st},
        {"beats": beats, "fewer_outliers": fewer}, beats and fewer)


def dispatch_verdict(scenario: str, deltas: Sequence[Interval]) -> Verdict:
    """Beyond the paper: RL vs the online ``dispatch`` rule, from the paired RL − dispatch
    differences per seed (:func:`paired_vs`)."""
    ds = tuple(deltas)
    rl_better = all(d.ci_high < 0 for d in ds)
    dispatch_better = all(d.ci_low > 0 for d in ds)
    return Verdict(
        "dispatch", scenario, "dispatch", f"{scenario}: RL vs the online `dispatch` rule.",
        "RL is better if the 95% CI of the paired difference RL − dispatch lies below 0 on "
        "every seed, dispatch is better if it lies above 0 on every seed; otherwise no clear "
        "winner.",
        {"delta": ds}, {"rl_better": rl_better, "dispatch_better": dispatch_better}, rl_better)


def stress_verdict(rows: Sequence[Mapping]) -> Verdict:
    """Claim 4 on ``stress``: RL keeps stress below Λ* at the cost of longer folders than
    ``static_rest``."""
    def per_seed(name: str, metric: str, key: str) -> tuple[float, ...]:
        return tuple(float(r["stats"][name][metric][key]) for r in rows)

    def median_folder_time(name: str) -> tuple[float, ...]:
        return tuple(float(np.median(r["stats"][name]["iteration_time"]["median"]))
                     for r in rows)

    n = {"share_rl": per_seed("rl", "steps_above_threshold", "share"),
         "share_static_rest": per_seed("static_rest", "steps_above_threshold", "share"),
         "folder_time_rl": median_folder_time("rl"),
         "folder_time_static_rest": median_folder_time("static_rest"),
         "return_rl": per_seed("rl", "return", "mean"),
         "return_static_rest": per_seed("static_rest", "return", "mean")}
    below = all(a < b for a, b in zip(n["share_rl"], n["share_static_rest"], strict=True))
    longer = all(a > b for a, b in zip(n["folder_time_rl"], n["folder_time_static_rest"],
                                       strict=True))
    return Verdict(
        "4", "stress", "static_rest", "Stress: RL keeps stress below Λ* at the cost of a longer "
        "time per folder than static_rest.",
        "RL's share of decision steps with Λ ≥ Λ* is below static_rest's, and RL's median "
        "per-folder time is above static_rest's.",
        n, {"less_stress": below, "longer_folders": longer}, below and longer)


def target_verdict(scenario: str, rows: Sequence[Mapping], base: str,
                   deltas: Sequence[Interval]) -> Verdict:
    """The tuned quality target against ``base`` over ``rows`` (evaluations of one policy each)
    with the paired RL − ``base`` differences of each row (:func:`paired_vs`)."""
    ds = tuple(deltas)
    p95_rl = tuple(_tt(r["stats"], "rl", "p95") for r in rows)
    p95_base = tuple(_tt(r["stats"], base, "p95") for r in rows)
    mean_ok = all(d.ci_high < 0 for d in ds)
    p95_ok = all(a < b for a, b in zip(p95_rl, p95_base, strict=True))
    return Verdict(
        "target", scenario, base, f"Tuned RL beats {base}.",
        f"the paired 95% CI of RL − {base} lies below 0, and RL's p95 is below {base}'s, on "
        "every row.",
        {"delta": ds, "p95_rl": p95_rl, "p95_baseline": p95_base},
        {"beats_mean": mean_ok, "beats_p95": p95_ok}, mean_ok and p95_ok)


PairedFn = Callable[[Mapping, str, str], Mapping]


def paper_verdicts(evals: Mapping[str, Sequence[Mapping]],
                   paired: PairedFn = paired_vs) -> list[Verdict]:
    """The paper's claims (and RL vs ``dispatch``) on every scenario of ``evals`` (scenario →
    one evaluation per seed), in report order; ``paired(result, name, base)`` gives the paired
    difference over that evaluation's folders (read from its episodes.csv by default)."""
    out = []
    if "low_variance" in evals:
        out.append(similar_verdict(evals["low_variance"]))
    for claim, scen in (("2", "high_variance"), ("3", "bimodal")):
        if scen in evals:
            out.append(beats_static_verdict(claim, scen, evals[scen]))
    for scen in ("high_variance", "bimodal"):
        if scen in evals and "dispatch" in evals[scen][0]["stats"]:
            out.append(dispatch_verdict(scen, [Interval.of(paired(r, "rl", "dispatch"))
                                               for r in evals[scen]]))
    if "stress" in evals:
        out.append(stress_verdict(evals["stress"]))
    return out


def target_verdicts(scenario: str, rows: Sequence[Mapping],
                    paired: PairedFn = paired_vs) -> list[Verdict]:
    """The quality target against each of ``TUNED_BASELINES``, in that order."""
    return [target_verdict(scenario, rows, base, [Interval.of(paired(r, "rl", base))
                                                  for r in rows])
            for base in TUNED_BASELINES]


# ----------------------------------------------------------------------------- verdicts (markdown)
def _yes_no(ok: bool) -> str:
    return f"**{'yes' if ok else 'no'}**"


def _floats(xs, fmt: str) -> str:
    return ", ".join(format(x, fmt) for x in xs)


def verdict_md(v: Verdict) -> str:
    """One paragraph of the report's claims section."""
    n, c = v.numbers, v.components
    head = f"**({v.claim}) {v.statement}** Criterion: {v.criterion}"
    if v.claim == "1":
        return (f"{head} Per seed: " + "; ".join(
                    f"{d.md(' min')} ({p:+.2f}%)" for d, p in zip(n["delta"], n["pct"],
                                                               strict=True))
                + f". **{'Holds' if v.holds else 'Does not hold'}.**")
    if v.claim in ("2", "3"):
        return (f"{head} Per seed Δ: " + "; ".join(d.md() for d in n["delta"])
                + f"; outliers RL {list(n['outliers_rl'])} vs static "
                f"{list(n['outliers_static'])}. Beats static: {_yes_no(c['beats'])}; fewer "
                f"outliers: {_yes_no(c['fewer_outliers'])}.")
    if v.claim == "dispatch":
        outcome = ("RL is better" if c["rl_better"] else
                   "dispatch is better" if c["dispatch_better"] else "no clear winner")
        return (f"**(beyond the paper) {v.statement}** Paired RL − dispatch per seed: "
                + "; ".join(d.md() for d in n["delta"])
                + f". **{outcome}** (95% CI on every seed).")
    if v.claim == "4":
        return (f"{head} Per seed: share above Λ* RL {_floats(n['share_rl'], '.1%')} vs "
                f"static_rest {_floats(n['share_static_rest'], '.1%')}; median folder time RL "
                f"{_floats(n['folder_time_rl'], '.3f')} vs static_rest "
                f"{_floats(n['folder_time_static_rest'], '.3f')} min; return (eq. 3) RL "
                f"{_floats(n['return_rl'], '.1f')} vs static_rest "
                f"{_floats(n['return_static_rest'], '.1f')}. Less stress: "
                f"{_yes_no(c['less_stress'])}; longer folders: {_yes_no(c['longer_folders'])}.")
    raise ValueError(f"verdict_md: claim {v.claim!r} is not a paper claim; expected one of "
                     "'1', '2', '3', '4', 'dispatch' (targets: target_md)")


def target_md(v: Verdict, head: str = "- ", per: str = "per seed ") -> str:
    """One line of the tuned section: the quality target against ``v.baseline``."""
    base, n = v.baseline, v.numbers
    return (f"{head}vs {base}: paired RL − {base} {per}" + "; ".join(d.md() for d in n["delta"])
            + f"; p95 RL/{base} " + ", ".join(
                f"{a:.3f}/{b:.3f}" for a, b in zip(n["p95_rl"], n["p95_baseline"], strict=True))
            + f". Beats on mean: {_yes_no(v.components['beats_mean'])}; on p95: "
            f"{_yes_no(v.components['beats_p95'])}.")


def claims_text(evals: dict[str, list[dict]], paired: PairedFn = paired_vs) -> list[str]:
    out = ["## The paper's claims, answered with these numbers", ""]
    for v in paper_verdicts(evals, paired):
        out += [verdict_md(v), ""]
    return out


def tuned_text(tuned: dict[str, list[dict]], ensembles: dict[str, dict] | None = None,
               seeds=(), paired: PairedFn = paired_vs) -> list[str]:
    """The quality target, answered by the ``+experiment=tuned`` policies (every seed), and by
    their seed ensemble (``ensembles[scenario]``: greedy on the mean Q of all seeds)."""
    out = ["## Tuned RL (beyond the paper): the quality target", "",
           "`+experiment=tuned` (`conf/experiment/tuned.yaml`): the same Double DQN and network, "
           "with the extended observation, potential-based reward shaping "
           "(`reward.shaping=makespan`: Φ = −certainty-equivalent minutes left; every policy's "
           "return moves by the same constant, so the optimum is unchanged), 48000 training "
           "episodes with the learning rate decayed linearly to 1e-4, and best.pt chosen on 1000 "
           "validation folders. The search that led to it: `docs/tuning.md`. Target: RL beats each "
           "baseline on mean total time with a paired 95% CI below 0, and on p95, for every "
           "seed. Two dispatching rules: `dispatch` (ours: re-solves the expected-time split of "
           "the remaining common tasks at every decision) and `dispatch_greedy` (the textbook "
           "rule: exclusive tasks first, longest first, common tasks to whichever agent frees "
           "first). How much any online scheduler can gain over `dispatch` is measured apart, "
           "by a look-ahead over it (`rollout`, too slow for this report): `docs/tuning.md`.", ""]
    for scen, rows in tuned.items():
        out += [f"### {scen}", "", rows[0]["table"], "",
                f"Tuned RL across seeds — mean {_seed_summary(rows, 'rl', 'mean')}; p95 "
                f"{_seed_summary(rows, 'rl', 'p95')}.", ""]
        out += [target_md(v) for v in target_verdicts(scen, rows, paired)]
        gaps = [r["stats"]["rl"]["vs_clairvoyant"] for r in rows if "vs_clairvoyant" in
                r["stats"]["rl"]]
        if gaps:
            out.append("- gap to clairvoyant (per seed): " + ", ".join(
                f"{g['mean']:.3f} ({g['pct']:.2f}%)" for g in gaps))
        ens = (ensembles or {}).get(scen)
        if ens is not None:
            out += [f"- seed ensemble (not one of the per-seed policies above: `rl` greedy on "
                    f"the mean Q-values of seeds {', '.join(map(str, seeds))}, evaluate "
                    f"`checkpoint=[run_a,run_b,...]`): mean {_tt(ens['stats'], 'rl'):.3f}, p95 "
                    f"{_tt(ens['stats'], 'rl', 'p95'):.3f}",
                    *(target_md(v, "  - ", per="") for v in target_verdicts(scen, [ens], paired))]
        out.append("")
    return out


def write_report(out: Path, work: Path, evals: dict[str, list[dict]],
                 ablations: dict[str, dict[str, list[dict]]], seeds, command: str,
                 wall: dict[str, float], eval_episodes: int,
                 train_overrides: list[str] = (),
                 tuned: dict[str, list[dict]] | None = None,
                 ensembles: dict[str, dict] | None = None) -> Path:
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# Reproduction report", "",
             f"Generated by `{command}` on {platform.node() or 'this machine'} "
             f"({platform.processor() or platform.machine()}, Python {platform.python_version()}).",
             "", f"- training seeds: {list(seeds)}; evaluation: {eval_episodes} folders per "
             "scheduler from the evaluation seed of `conf/evaluate.yaml` (common random numbers: "
             "every scheduler and every seed's policy sees the same folders)",
             "- wall time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in wall.items()),
             f"- raw outputs: `{report_path(work)}` (training run dirs with metrics.csv / "
             "checkpoints, evaluation dirs with results.json / episodes.csv)", "",
             "- training: the defaults of `conf/config.yaml` (docs/model.md Table II: 2×[32, "
             "ReLU], lr 1e-3, batch 128, replay 1e5, γ = 1, τ = 1e-3; 6000 episodes in setup 1, 500 in "
             "setup 2; `optim.updates_per_frame=0.25`, `env.num_envs=32`, paper observation)"
             + (f" with `{' '.join(train_overrides)}`" if train_overrides else ""),
             "- `rl` is each training run's `checkpoints/best.pt`: the greedy policy with the best "
             "return on that run's validation folders (`train.eval_seed`, evaluated every "
             "`train.eval_every_frames` frames), which are disjoint from the evaluation folders "
             "used here", "",
             "All times in minutes. Tables show the first seed's evaluation (every scheduler); "
             "the `rl` line across seeds is below each table.", ""]
    lines += claims_text(evals)
    for scen, rows in evals.items():
        first = rows[0]
        lines += [f"## {scen}", "", first["table"], ""]
        lines += [f"RL across seeds — mean total time {_seed_summary(rows, 'rl', 'mean')}; "
                  f"p95 {_seed_summary(rows, 'rl', 'p95')}.", ""]
        if scen != "stress" and "dispatch" in first["stats"]:
            for base in ("static_saa", "dispatch", "dispatch_greedy"):
                if base not in first["stats"]:
                    continue
                ds = [Interval.of(paired_vs(r, "rl", base)) for r in rows]
                lines.append(f"- RL − {base}, paired over the same folders, mean [95% bootstrap "
                             "CI] per seed: " + "; ".join(d.md() for d in ds))
            if "clairvoyant" in first["stats"]:
                gaps = [r["stats"]["rl"]["vs_clairvoyant"] for r in rows]
                lines.append("- RL gap to clairvoyant (per seed): " + ", ".join(
                    f"{g['mean']:.3f} ({g['pct']:.2f}%)" for g in gaps))
            lines.append("")
        src = Path(first["_dir"])
        for fig in first.get("figures", []):
            dst = fig_dir / f"{scen}_{fig}"
            shutil.copyfile(src / fig, dst)
            lines += [f"![{scen} {fig}](figures/{dst.name})", ""]
    if tuned:
        lines += tuned_text(tuned, ensembles, seeds)
    if ablations:
        lines += ["## Ablations (beyond the paper)", "",
                  "Same training budget and seeds; each variant's greedy policy evaluated on the "
                  "same folders as the tables above. Mean (p95) total time.", "",
                  "| scenario | static | rl (paper obs, elapsed reward) | "
                  + " | ".join(ablations) + " |", "|---" * (3 + len(ablations)) + "|"]
        for scen in ABLATION_SCENARIOS:
            if scen not in evals:
                continue
            base = evals[scen]
            cells = [f"{np.mean([_tt(r['stats'], 'static') for r in base]):.3f}",
                     f"{np.mean([_tt(r['stats'], 'rl') for r in base]):.3f} "
                     f"({np.mean([_tt(r['stats'], 'rl', 'p95') for r in base]):.3f})"]
            for name in ablations:
                rows = ablations[name].get(scen, [])
                cells.append(f"{np.mean([_tt(r['stats'], 'rl') for r in rows]):.3f} "
                             f"({np.mean([_tt(r['stats'], 'rl', 'p95') for r in rows]):.3f})"
                             if rows else "—")
            lines.append(f"| {scen} | " + " | ".join(cells) + " |")
        lines.append("")
    path = out / "results.md"
    path.write_text("\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--scenarios", nargs="+", default=list(PAPER_SCENARIOS))
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument("--work", type=Path, default=Path("outputs/reproduce"))
    p.add_argument("--out", type=Path, default=Path("docs"))
    p.add_argument("--jobs", type=int, default=1, help="parallel training jobs (joblib)")
    p.add_argument("--ablations", nargs="+", choices=list(ABLATIONS), default=list(ABLATIONS),
                   metavar="NAME", help=f"which ablations to run (default: all of "
                   f"{', '.join(ABLATIONS)})")
    p.add_argument("--no-ablations", action="store_true")
    p.add_argument("--no-tuned", action="store_true", help="skip the +experiment=tuned runs")
    p.add_argument("--train-override", action="append", default=[],
                   help="extra Hydra override for every training run (e.g. train.episodes=200)")
    p.add_argument("--skip-train", action="store_true",
                   help="reuse the training runs already in --work (re-evaluate, rewrite report)")
    args = p.parse_args(argv)
    unknown = [s for s in args.scenarios if s not in PAPER_SCENARIOS]
    if unknown:
        p.error(f"--scenarios: unknown {unknown}; expected a subset of {list(PAPER_SCENARIOS)}")
    command = "python -m hrc_torchrl.reproduce " + " ".join(argv if argv is not None
                                                             else sys.argv[1:])
    work = args.work.resolve()
    log = print
    wall: dict[str, float] = {}
    t0 = time.perf_counter()
    scen = [s for s in ABLATION_SCENARIOS if s in args.scenarios]
    ablation_dirs = {name: scen for name in ABLATIONS if name in args.ablations} \
        if scen and not args.no_ablations else {}
    tuned_scens = scen if not args.no_tuned else []
    summary_path = work / "reproduce_summary.json"
    if args.skip_train:
        if not summary_path.is_file():
            p.error(f"--skip-train: no earlier run in {work} ({summary_path.name} missing)")
        earlier = json.loads(summary_path.read_text())
        wall = {k: v for k, v in earlier["wall_s"].items() if "training" in k}
        command = (f"{earlier['command']}` (training), report regenerated by `{command}")
    else:
        wall["training"] = train_multirun(work, "train", args.scenarios, args.seeds,
                                          args.train_override, args.jobs, log)
        t1 = time.perf_counter()
        for name, scens in ablation_dirs.items():
            train_multirun(work, f"ablation_{name}", scens, args.seeds,
                           ABLATIONS[name] + args.train_override, args.jobs, log)
        if ablation_dirs:
            wall["ablation training"] = time.perf_counter() - t1
        if tuned_scens:
            wall["tuned training"] = train_multirun(work, "tuned", tuned_scens, args.seeds,
                                                    TUNED + args.train_override, args.jobs, log)
    t2 = time.perf_counter()
    evals: dict[str, list[dict]] = {}
    for scen in args.scenarios:
        for seed in args.seeds:
            d = work / "eval" / f"{scen}-s{seed}"
            res = evaluate_run(work / "train" / f"{scen}-s{seed}", d, scen, args.eval_episodes,
                               None, [])
            res["_dir"] = str(d)
            evals.setdefault(scen, []).append(res)
            log(f"evaluated {scen} seed {seed}: rl mean {_tt(res['stats'], 'rl'):.3f}")
    ablations: dict[str, dict[str, list[dict]]] = {}
    for name, scens in ablation_dirs.items():
        for scen in scens:
            for seed in args.seeds:
                d = work / "eval" / f"{name}-{scen}-s{seed}"
                res = evaluate_run(work / f"ablation_{name}" / f"{scen}-s{seed}", d, scen,
                                   args.eval_episodes, ["static", "rl"],
                                   ["output.figures=false"])
                ablations.setdefault(name, {}).setdefault(scen, []).append(res)
    tuned: dict[str, list[dict]] = {}
    ensembles: dict[str, dict] = {}
    for scen in tuned_scens:
        for seed in args.seeds:
            d = work / "eval" / f"tuned-{scen}-s{seed}"
            res = evaluate_run(work / "tuned" / f"{scen}-s{seed}", d, scen, args.eval_episodes,
                               [*TUNED_BASELINES, "rl", "clairvoyant"], ["output.figures=false"])
            res["_dir"] = str(d)
            tuned.setdefault(scen, []).append(res)
            log(f"evaluated tuned {scen} seed {seed}: rl mean {_tt(res['stats'], 'rl'):.3f}")
        if len(args.seeds) > 1:
            d = work / "eval" / f"tuned-{scen}-ensemble"
            res = evaluate_run([work / "tuned" / f"{scen}-s{seed}" for seed in args.seeds], d,
                               scen, args.eval_episodes, [*TUNED_BASELINES, "rl"],
                               ["output.figures=false"])
            res["_dir"] = str(d)
            ensembles[scen] = res
            log(f"evaluated the tuned seed ensemble on {scen}: rl mean "
                f"{_tt(res['stats'], 'rl'):.3f}")
    wall["evaluation"] = time.perf_counter() - t2
    wall["total"] = sum(wall.values()) if args.skip_train else time.perf_counter() - t0
    path = write_report(args.out, work, evals, ablations, args.seeds, command, wall,
                        args.eval_episodes, args.train_override, tuned, ensembles)
    if not args.skip_train:
        summary_path.write_text(json.dumps(
            {"wall_s": wall, "command": command, "report": str(path)}, indent=2))
    log(f"report written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
