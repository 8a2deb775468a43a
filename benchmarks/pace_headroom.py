"""How much of ``dispatch``'s gap to the clairvoyant bound is knowing the operator's pace?

    python benchmarks/pace_headroom.py              # population and shift, 1000 episodes
    python benchmarks/pace_headroom.py --scenario shift --episodes 200
    python benchmarks/pace_headroom.py --scenario shift --prior-sd-task 0 0.1 \
        scenario.operator_model.sd_operator_task=0.1 scenario.operator_model.task_log_sd=0.083
    python benchmarks/pace_headroom.py --prior-outlier-rate 0 \
        scenario.operator_model.interruption_rate=0.03
    python benchmarks/pace_headroom.py --scenario shift --prior-population fitted.yaml
    python benchmarks/pace_headroom.py --scenario shift --explore-sample --explore-optimism 0.25 1

On the evaluation's folders (the same ``eval_seed`` and sampler as ``python -m
hrc_torchrl.evaluate``) it runs ``dispatch`` (the population's expected times),
``dispatch_adaptive`` (an online estimate of this operator's pace), ``dispatch_hedged`` (the same,
ranking by the expected makespan under the estimate's uncertainty) and ``dispatch_pace_oracle``
(told each folder's true levels ``u + w_k + v + L``: operator, its task profile, day and
learning, but not the task-level noise), and the clairvoyant bound (the sum of per-folder optima
for a shift). For each it prints the mean, the paired difference to ``dispatch`` (mean and p95,
95 % bootstrap CIs) and the share of ``dispatch``'s gap to the bound it closes. The oracle's share
is an upper limit for any scheduler that re-plans on expected times, however well it learns who
it works with; what is left is the task-level noise and the certainty-equivalent plan (which
``dispatch_hedged`` addresses in part; ``dispatch_pace_oracle_hedged`` is the oracle ranking by
the expected makespan under the task-level noise alone). ``--prior-population`` adds
``dispatch_hedged`` on the prior of another population block (``operator_model`` YAML, e.g.
written by ``python -m hrc_torchrl.fit``): a site's fitted population run on the true one.
``--explore-sample`` / ``--explore-optimism K ...`` add ``dispatch_hedged`` variants that
explore to learn the operator's task profile sooner
(:class:`~hrc_torchrl.schedulers.adaptive.ExploringDispatchScheduler`: posterior sampling per
folder; optimism of ``K`` posterior sds on each task's profile), each paired with
``dispatch_hedged``: what exploring is worth against planning on the posterior mean.
Scenarios with a population operator model only (``kind: population``); ``key=value``
arguments are config overrides for every scenario.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import OmegaConf

from hrc_torchrl.config import compose_config, problem_from_cfg
from hrc_torchrl.evaluation.metrics import paired_difference, paired_quantile_difference
from hrc_torchrl.evaluation.runner import run_bound, run_scheduler, sample_folders
from hrc_torchrl.problem.operator_models import PopulationTimeModel, make_operator_model
from hrc_torchrl.problem.pace import PacePrior
from hrc_torchrl.schedulers import registry
from hrc_torchrl.schedulers.adaptive import (
    AdaptiveDispatchScheduler,
    ExploringDispatchScheduler,
    FolderClairvoyant,
    PaceOracleDispatchScheduler,
)
from hrc_torchrl.schedulers.bounds import Clairvoyant
from hrc_torchrl.schedulers.solver import nominal_schedule


def headroom(scenario: str, episodes: int, eval_seed: int, resamples: int,
             overrides: tuple[str, ...] = (), prior_sd_task: tuple[float, ...] = (),
             prior_outlier_rate: tuple[float, ...] = (),
             prior_population: tuple[str, ...] = (), explore_sample: bool = False,
             explore_optimism: tuple[float, ...] = ()) -> list[dict]:
    """One row per scheduler: ``name``, ``mean``, ``vs_dispatch`` / ``p95_vs_dispatch``
    (paired, with CIs), ``closes`` (share of ``dispatch``'s gap to the bound closed); a row
    with another prior also ``vs_hedged`` (paired with ``dispatch_hedged`` on the model's own).
    ``prior_sd_task``: also ``dispatch_hedged`` with its prior's operator x task spread set to
    each of these values instead of the model's (a prior that is wrong about the profiles);
    ``prior_outlier_rate``: the same with the estimate's outlier rate (0: the plain filter,
    which believes every completion) instead of the model's interruption rate;
    ``prior_population``: the same on the prior (and the expected times before any
    observation) of each of these population blocks (YAML files). ``explore_sample`` /
    ``explore_optimism``: also the exploring variants of ``dispatch_hedged`` (posterior sampling;
    optimism of each of these ``kappa``), paired with it too."""
    cfg = compose_config([f"scenario={scenario}", *overrides], config_name="evaluate")
    problem = problem_from_cfg(cfg)
    model = problem.operator_model
    if not isinstance(model, PopulationTimeModel):
        raise SystemExit(f"error: scenario={scenario} has a {type(model).__name__}; the pace "
                         "oracle needs a population operator model (kind: population)")
    gen = torch.Generator(device=model.device).manual_seed(eval_seed)
    times, level = model.sample_with_levels((episodes, problem.iterations), gen)
    assert torch.equal(times.cpu().nan_to_num(-1),
                       sample_folders(problem, episodes, eval_seed).nan_to_num(-1))
    # the rules as the evaluation builds them (its scheduler settings), the oracles on the same
    # prior and expected times
    inputs = registry.BuildInputs(problem, nominal_schedule(problem.assembly),
                                  registry.check_settings(OmegaConf.to_container(cfg.scheduler)))
    prior, means = registry.pace_prior(inputs), registry.dispatch_means(inputs)
    schedulers = [registry.build(name, inputs)[0]
                  for name in ("dispatch", "dispatch_adaptive", "dispatch_hedged")]
    others = [(f"sd_task={sd:g}", {"sd_task": sd}) for sd in prior_sd_task] + \
        [(f"outlier_rate={p:g}", {"outlier_rate": p}) for p in prior_outlier_rate]
    for label, kwargs in others:
        other = PacePrior.from_model(model, problem.iterations, **kwargs)
        schedulers.append(AdaptiveDispatchScheduler(
            other, hedge=True, operator_means=means, name=f"dispatch_hedged (prior {label})"))
    for path in prior_population:
        block = make_operator_model(problem.assembly, _load_block(path))
        if not isinstance(block, PopulationTimeModel):
            raise SystemExit(f"error: {path}: expected a population block (kind: population)")
        # the registry's dispatch_hedged, built as if the block were the scenario's model
        told = dataclasses.replace(inputs, problem=dataclasses.replace(problem,
                                                                       operator_model=block))
        rule = registry.build("dispatch_hedged", told)[0]
        rule.name = f"dispatch_hedged (prior {Path(path).name})"
        schedulers.append(rule)
    explore = [{"explore": "sample"}] if explore_sample else []
    explore += [{"explore": "optimism", "kappa": k} for k in explore_optimism]
    schedulers += [ExploringDispatchScheduler(prior, operator_means=means, **kw) for kw in explore]
    schedulers += [PaceOracleDispatchScheduler(prior, level.cpu(), operator_means=means),
                  PaceOracleDispatchScheduler(prior, level.cpu(), hedge=True, operator_means=means,
                                              name="dispatch_pace_oracle_hedged")]
    totals = {}
    for s in schedulers:
        t0 = time.perf_counter()
        totals[s.name] = run_scheduler(problem, s, times).total_time
        print(f"  {s.name}: {time.perf_counter() - t0:.1f} s", flush=True)
    bound = FolderClairvoyant() if problem.iterations > 1 else Clairvoyant()
    totals["bound"] = np.asarray(run_bound(problem, bound, times).total_time)
    gap = totals["dispatch"].mean() - totals["bound"].mean()
    rows = []
    for name, x in totals.items():
        row = {"name": name, "mean": float(x.mean()), "p95": float(np.percentile(x, 95))}
        if name not in ("dispatch", "bound"):
            row["vs_dispatch"] = paired_difference(x, totals["dispatch"], resamples=resamples)
            row["p95_vs_dispatch"] = paired_quantile_difference(x, totals["dispatch"],
                                                                resamples=resamples)
            row["closes"] = float(-row["vs_dispatch"]["mean"] / gap)
        if name.startswith("dispatch_hedged ("):  # another prior: paired with the model's own
            row["vs_hedged"] = paired_difference(x, totals["dispatch_hedged"],
                                                 resamples=resamples)
        rows.append(row)
    return rows


def _load_block(path: str) -> dict:
    try:
        block = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SystemExit(f"error: {path}: {exc}") from None
    if not isinstance(block, dict):
        raise SystemExit(f"error: {path}: expected an operator_model mapping")
    return block


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", nargs="+", default=["population", "shift"])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--eval-seed", type=int, default=10_000)
    ap.add_argument("--resamples", type=int, default=4000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--prior-sd-task", type=float, nargs="+", default=[],
                    help="add dispatch_hedged with these operator x task spreads in its prior")
    ap.add_argument("--prior-outlier-rate", type=float, nargs="+", default=[],
                    help="add dispatch_hedged with these outlier rates in its prior")
    ap.add_argument("--prior-population", nargs="+", default=[],
                    help="add dispatch_hedged on the prior of these population blocks (YAML)")
    ap.add_argument("--explore-sample", action="store_true",
                    help="add dispatch_hedged exploring by posterior sampling (a draw per folder)")
    ap.add_argument("--explore-optimism", type=float, nargs="+", default=[],
                    help="add dispatch_hedged exploring by optimism of these many posterior sds")
    argv = sys.argv[1:]  # key=value anywhere on the line: config overrides
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    args = ap.parse_args([a for a in argv if a not in overrides])
    torch.set_num_threads(args.threads)
    print("| scenario | scheduler | mean | p95 | Δ mean vs dispatch [95% CI] "
          "| Δ p95 vs dispatch [95% CI] | share of dispatch's gap closed "
          "| Δ mean vs dispatch_hedged [95% CI] |")
    print("|---|---|---|---|---|---|---|---|")
    for scenario in args.scenario:
        for r in headroom(scenario, args.episodes, args.eval_seed, args.resamples,
                          tuple(overrides), tuple(args.prior_sd_task),
                          tuple(args.prior_outlier_rate), tuple(args.prior_population),
                          args.explore_sample, tuple(args.explore_optimism)):
            d, q, h = r.get("vs_dispatch"), r.get("p95_vs_dispatch"), r.get("vs_hedged")
            cells = [scenario, r["name"], f"{r['mean']:.3f}", f"{r['p95']:.3f}",
                     f"{d['mean']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]" if d else "—",
                     f"{q['diff']:+.3f} [{q['ci_low']:+.3f}, {q['ci_high']:+.3f}]" if q else "—",
                     f"{100 * r['closes']:.0f} %" if "closes" in r else "—",
                     f"{h['mean']:+.3f} [{h['ci_low']:+.3f}, {h['ci_high']:+.3f}]" if h else "—"]
            print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
