"""Paper reproduction: train + evaluate the four paper scenarios and write ``docs/results.md``.

    python -m hrc_torchrl.reproduce                      # seeds 0 1 2, 1000 evaluation folders
    python -m hrc_torchrl.reproduce --seeds 0 --eval-episodes 200 --out /tmp/report   # smaller

Steps (each one a command whose outputs stay under ``--work``):
1. a Hydra multirun of ``hrc_torchrl.train`` over scenario × seed (the four paper scenarios);
2. three ablation multiruns on ``high_variance`` and ``bimodal``: ``env.obs_mode=extended``,
   ``reward=task_duration`` (the paper's literal eq. 2) and ``reward.shaping=makespan``;
3. the ``+experiment=tuned`` multirun on the same two scenarios (beyond the paper: extended
   observation + potential-based shaping + 8x the budget, ``conf/experiment/tuned.yaml``), which
   answers the quality target (RL vs static, static_saa and dispatch on mean and p95);
4. ``hrc_torchrl.evaluate`` of every trained policy against every applicable baseline on the
   same evaluation folders (common random numbers, ``eval_seed`` disjoint from training seeds),
   and, with two or more seeds, of the tuned policies' seed ensemble (greedy on their mean Q);
5. the report: tables, the paper's claims answered with these numbers (the criteria are stated
   next to each verdict), and figures copied to ``<out>/figures``.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

PAPER_SCENARIOS = ("low_variance", "high_variance", "bimodal", "stress")
ABLATION_SCENARIOS = ("high_variance", "bimodal")
ABLATIONS = {"obs_extended": ["env.obs_mode=extended"], "reward_task_duration":
             ["reward=task_duration"], "reward_shaping": ["reward.shaping=makespan"]}
TUNED = ["+experiment=tuned"]
# the quality target's opponents; `dispatch` is our re-planning rule, `dispatch_greedy` the
# textbook rule the evaluation issue gives as its example of a dispatching rule
TUNED_BASELINES = ("static", "static_saa", "dispatch", "dispatch_greedy")
SIMILAR_PCT = 1.0  # claim 1: "RL ≈ static" means |mean paired difference| < 1% of static's mean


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
    from hrc_torchrl.evaluate import _load_policy, evaluate

    if isinstance(run_dir, list):
        ckpt = "[" + ",".join(str(_policy_checkpoint(r)) for r in run_dir) + "]"
    else:
        ckpt = str(_policy_checkpoint(run_dir))
    ovs = [f"scenario={scenario}", f"episodes={episodes}", f"checkpoint={ckpt}", "logger=none",
           *extra]
    if schedulers:
        ovs.append(f"schedulers=[{','.join(schedulers)}]")
    cfg = compose_config(ovs, config_name="evaluate")
    policy, obs_mode = _load_policy(cfg, log=lambda s: None)
    return evaluate(cfg, out_dir, policy=policy, policy_obs_mode=obs_mode, log=lambda s: None)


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


def _delta(stats: dict, name: str) -> tuple[float, float, float]:
    d = stats[name]["vs_static"]
    return float(d["mean"]), float(d["ci_low"]), float(d["ci_high"])


def claims_text(evals: dict[str, list[dict]]) -> list[str]:
    out = ["## The paper's claims, answered with these numbers", ""]

    def deltas(scen):
        return [_delta(r["stats"], "rl") for r in evals[scen]]

    if "low_variance" in evals:
        static = np.mean([_tt(r["stats"], "static") for r in evals["low_variance"]])
        ds = deltas("low_variance")
        pct = [100 * d[0] / static for d in ds]
        holds = all(abs(p) < SIMILAR_PCT for p in pct)
        out += [f"**(1) Low variance: RL ≈ static.** Criterion: the mean paired difference RL − "
                f"static is within ±{SIMILAR_PCT:.0f}% of static's mean, for every seed. Per seed: "
                + "; ".join(f"{d[0]:+.3f} min [{d[1]:+.3f}, {d[2]:+.3f}] ({p:+.2f}%)"
                            for d, p in zip(ds, pct, strict=True))
                + f". **{'Holds' if holds else 'Does not hold'}.**", ""]
    for k, scen in ((2, "high_variance"), (3, "bimodal")):
        if scen not in evals:
            continue
        ds = deltas(scen)
        beats = all(d[2] < 0 for d in ds)
        out_rl = [r["stats"]["rl"]["total_time"]["outliers"] for r in evals[scen]]
        out_st = [r["stats"]["static"]["total_time"]["outliers"] for r in evals[scen]]
        fewer = all(a < b for a, b in zip(out_rl, out_st, strict=True))
        out += [f"**({k}) {scen}: RL beats static, with far fewer outliers.** Criterion: the 95% "
                "bootstrap CI of the paired difference lies below 0 for every seed, and RL has "
                "fewer box-plot outliers (1.5·IQR) than static. Per seed Δ: "
                + "; ".join(f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]" for d in ds)
                + f"; outliers RL {out_rl} vs static {out_st}. Beats static: "
                f"**{'yes' if beats else 'no'}**; fewer outliers: **{'yes' if fewer else 'no'}**.",
                ""]
    for scen in ("high_variance", "bimodal"):
        if scen not in evals or "dispatch" not in evals[scen][0]["stats"]:
            continue
        ds = [paired_vs(r, "rl", "dispatch") for r in evals[scen]]
        verdict = ("RL is better" if all(d["ci_high"] < 0 for d in ds) else
                   "dispatch is better" if all(d["ci_low"] > 0 for d in ds) else "no clear winner")
        out += [f"**(beyond the paper) {scen}: RL vs the online `dispatch` rule.** Paired RL − "
                "dispatch per seed: " + "; ".join(
                    f"{d['mean']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]" for d in ds)
                + f". **{verdict}** (95% CI on every seed).", ""]
    if "stress" in evals:
        rows = evals["stress"]
        sh_rl = [r["stats"]["rl"]["steps_above_threshold"]["share"] for r in rows]
        sh_sr = [r["stats"]["static_rest"]["steps_above_threshold"]["share"] for r in rows]
        it_rl = [float(np.median(r["stats"]["rl"]["iteration_time"]["median"])) for r in rows]
        it_sr = [float(np.median(r["stats"]["static_rest"]["iteration_time"]["median"]))
                 for r in rows]
        ret_rl = [r["stats"]["rl"]["return"]["mean"] for r in rows]
        ret_sr = [r["stats"]["static_rest"]["return"]["mean"] for r in rows]
        below = all(a < b for a, b in zip(sh_rl, sh_sr, strict=True))
        longer = all(a > b for a, b in zip(it_rl, it_sr, strict=True))
        out += ["**(4) Stress: RL keeps stress below Λ* at the cost of a longer time per folder "
                "than static_rest.** Criterion: RL's share of decision steps with Λ ≥ Λ* is below "
                "static_rest's, and RL's median per-folder time is above static_rest's. Per seed: "
                "share above Λ* RL " + ", ".join(f"{x:.1%}" for x in sh_rl) + " vs static_rest "
                + ", ".join(f"{x:.1%}" for x in sh_sr) + "; median folder time RL "
                + ", ".join(f"{x:.3f}" for x in it_rl) + " vs static_rest "
                + ", ".join(f"{x:.3f}" for x in it_sr) + " min; return (eq. 3) RL "
                + ", ".join(f"{x:.1f}" for x in ret_rl) + " vs static_rest "
                + ", ".join(f"{x:.1f}" for x in ret_sr)
                + f". Less stress: **{'yes' if below else 'no'}**; longer folders: "
                f"**{'yes' if longer else 'no'}**.", ""]
    return out


def _target_line(rows: list[dict], base: str, head: str = "- ", per: str = "per seed ") -> str:
    """The quality target against ``base`` over ``rows`` (evaluations of one policy each):
    paired RL − base [CI] and p95 per row, and whether RL wins on every row."""
    ds = [paired_vs(r, "rl", base) for r in rows]
    p95 = [(_tt(r["stats"], "rl", "p95"), _tt(r["stats"], base, "p95")) for r in rows]
    mean_ok = all(d["ci_high"] < 0 for d in ds)
    p95_ok = all(a < b for a, b in p95)
    return (f"{head}vs {base}: paired RL − {base} {per}" + "; ".join(
                f"{d['mean']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]" for d in ds)
            + f"; p95 RL/{base} " + ", ".join(f"{a:.3f}/{b:.3f}" for a, b in p95)
            + f". Beats on mean: **{'yes' if mean_ok else 'no'}**; on p95: "
            f"**{'yes' if p95_ok else 'no'}**.")


def tuned_text(tuned: dict[str, list[dict]], ensembles: dict[str, dict] | None = None,
               seeds=()) -> list[str]:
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
        out += [_target_line(rows, base) for base in TUNED_BASELINES]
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
                    *(_target_line([ens], base, "  - ", per="") for base in TUNED_BASELINES)]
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
             f"- raw outputs: `{work}` (training run dirs with metrics.csv / checkpoints, "
             "evaluation dirs with results.json / episodes.csv)", "",
             "- training: the defaults of `conf/config.yaml` (docs/model.md Table II: 2×[32, ReLU], lr "
             "1e-3, batch 128, replay 1e5, γ = 1, τ = 1e-3; 6000 episodes in setup 1, 500 in "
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
                ds = [paired_vs(r, "rl", base) for r in rows]
                lines.append(f"- RL − {base}, paired over the same folders, mean [95% bootstrap "
                             "CI] per seed: " + "; ".join(
                                 f"{d['mean']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]"
                                 for d in ds))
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
    ablation_dirs = {name: scen for name in ABLATIONS} if scen and not args.no_ablations else {}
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
