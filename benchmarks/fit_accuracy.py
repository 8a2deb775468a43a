"""How well does ``python -m hrc_torchrl.fit`` recover a population it was drawn from?

    python benchmarks/fit_accuracy.py                          # defaults, 20 data sets of 40 x 20
    python benchmarks/fit_accuracy.py --sets 12 --operators 24 --folders 15 sd_operator_task=0.08

Draws ``--sets`` recordings of ``--operators`` operators x ``--folders`` folders from the
population model (the defaults of ``conf/population/default.yaml``, changed by trailing
``key=value`` arguments, YAML values; ``experience: [0, 0]`` as in the shipped example), with
``--missing`` of the operator's entries left unrecorded, fits each (without a bootstrap unless
``--bootstrap``) and
prints, per parameter, the truth and the mean and sd of the estimates over the data sets (task
log-sd and task means as their averages over tasks, the means as a ratio to the truth; the
interruptions' mean delay over the data sets where they were kept), in how many data sets
interruptions were kept, and the seconds per point fit.

    python benchmarks/fit_accuracy.py interruption_rate=0.03 interruption_minutes=1
    python benchmarks/fit_accuracy.py --interruptions off interruption_rate=0.03   # step 7 off
    python benchmarks/fit_accuracy.py --bootstrap 200 --sets 40 interruption_rate=0.03
    python benchmarks/fit_accuracy.py fatigue=0.2            # with a recorded stress column

With ``--bootstrap B`` each data set is fitted with ``B`` resamples, and a last column counts
the data sets whose 95 % interval covers the truth (the interval's own nominal rate: 95 %).
With ``fatigue`` > 0 the recordings get a ``stress`` column, one value per folder uniform on
``[0, --stress-max]``, and each duration is multiplied by ``exp(fatigue x stress)`` (the
environments' ``fatigued_duration``); with 0 they have no stress column. Recordings whose stress
builds up task by task, as the simulator's: ``examples/simulate_stress_recordings.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np
import torch
import yaml

from hrc_torchrl.fit import fit_population
from hrc_torchrl.problem.assembly import load_assembly
from hrc_torchrl.problem.operator_models import make_operator_model
from hrc_torchrl.problem.recordings import recordings_from_times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", type=int, default=20)
    ap.add_argument("--operators", type=int, default=40)
    ap.add_argument("--folders", type=int, default=20)
    ap.add_argument("--missing", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--interruptions", choices=("auto", "off"), default="auto",
                    help="fit's step 7 (off: fit as if there were no interruptions)")
    ap.add_argument("--bootstrap", type=int, default=0,
                    help="bootstrap resamples per fit (> 0: report the intervals' coverage)")
    ap.add_argument("--stress-max", type=float, default=1.0,
                    help="with fatigue > 0: each folder's recorded stress ~ U[0, this]")
    ap.add_argument("params", nargs="*", help="population parameters (key=value)")
    args = ap.parse_args()
    asm = load_assembly("folder")
    cfg = {"kind": "population", "experience": [0, 0]}
    for item in args.params:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"error: expected key=value, got {item!r}")
        cfg[key] = yaml.safe_load(value)
    model = make_operator_model(asm, cfg)
    truth = model.to_cfg()
    names = ("sd_operator", "sd_folder", "sd_operator_task", "learning_slope",
             "interruption_rate", "fatigue")
    est: dict[str, list[float]] = {n: [] for n in (*names, "interruption_minutes",
                                                   "task_log_sd", "task_means")}
    kept = 0
    covered: dict[str, list[int]] = {}  # parameter -> [intervals covering the truth, intervals]
    seconds, rows = [], []
    true_means = np.array(list(truth["task_means"].values()))
    for r in range(args.sets):
        gen = torch.Generator().manual_seed(args.seed + r)
        t = model.sample((args.operators, args.folders), gen).double()
        t[torch.rand(t.shape, generator=gen, dtype=torch.float64) < args.missing] = math.nan
        rec = recordings_from_times(asm, t)
        if model.fatigue > 0:
            per_folder = np.random.default_rng(args.seed + r).uniform(
                0.0, args.stress_max, (args.operators, args.folders))
            lam = per_folder[rec.operator, rec.folder]
            rec = dataclasses.replace(rec, stress=lam, columns=(*rec.columns, "stress"),
                                      duration=rec.duration * np.exp(model.fatigue * lam))
        t0 = time.perf_counter()
        fit = fit_population(rec, bootstrap=args.bootstrap, seed=args.seed + r,
                             interruptions=args.interruptions == "auto")
        for n, (lo, hi) in fit.intervals.items():
            if n in truth:
                c = covered.setdefault(n, [0, 0])
                c[0] += int(lo <= truth[n] <= hi)
                c[1] += 1
        seconds.append(time.perf_counter() - t0)
        rows.append(rec.num_rows)
        for n in names:
            est[n].append(getattr(fit, n))
        if fit.interruption_test is not None and fit.interruption_test.verdict == "kept":
            kept += 1
            est["interruption_minutes"].append(fit.interruption_minutes)
        est["task_log_sd"].append(float(np.mean(fit.task_log_sd)))
        est["task_means"].append(float(np.mean(fit.task_means / true_means)))
    want = {n: truth[n] for n in (*names, "interruption_minutes")}
    want["task_log_sd"] = float(np.mean(list(truth["task_log_sd"].values())))
    want["task_means"] = 1.0
    print(f"{args.sets} data sets of {args.operators} operators x {args.folders} folders "
          f"({np.mean(rows):.0f} rows on average); "
          f"{'point fit' if not args.bootstrap else f'fit with {args.bootstrap} resamples'} "
          f"{np.mean(seconds):.3f} s each; "
          f"interruptions kept in {kept}")
    print(f"{'parameter':<18}{'truth':>9}{'mean':>9}{'sd':>9}"
          + (f"  {'95 % interval covers':>20}" if args.bootstrap else ""))
    for n, v in est.items():
        if len(v) < 2:
            print(f"{n:<18}{want[n]:>9.4f}  (kept in {len(v)} data sets)")
            continue
        label = "task_means/truth" if n == "task_means" else n
        cover = f"  {covered[n][0]:>12} of {covered[n][1]:<5}" if n in covered else ""
        print(f"{label:<18}{want[n]:>9.4f}{np.mean(v):>9.4f}{np.std(v, ddof=1):>9.4f}{cover}")


if __name__ == "__main__":
    main()
