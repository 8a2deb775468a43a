"""The evaluation pipeline below the entry point: every applicable scheduler of the registry on
the same sampled (or replayed) folders, the statistics, the result files (``results.json``,
``episodes.csv``, ``config.yaml``), the figures and the W&B run. It takes typed objects only
(:class:`~hrc_torchrl.evaluation.settings.EvalSettings`, the Problem, the loaded policy)."""

from __future__ import annotations

import dataclasses
import platform
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from hrc_torchrl import files
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation import figures, report
from hrc_torchrl.evaluation.policies import LoadedPolicy
from hrc_torchrl.evaluation.replay import load_replay
from hrc_torchrl.evaluation.runner import (
    EpisodeResults,
    run_bound,
    run_gantt,
    run_scheduler,
    sample_folders,
)
from hrc_torchrl.evaluation.settings import EvalSettings, plain_config
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers import registry
from hrc_torchrl.schedulers.solver import nominal_schedule


def applicable(settings: EvalSettings, problem: Problem, has_policy: bool,
               log: Callable[[str], None] = print) -> tuple[list[str], dict[str, str]]:
    """The requested schedulers that apply to ``problem`` and, for the others, why not."""
    run, skipped = [], {}
    for n in settings.schedulers:
        why = registry.not_applicable(n, problem, has_policy)
        if why is None:
            run.append(n)
        else:
            skipped[n] = why
            log(f"note: skipping {n}: {why}")
    if not run:
        raise ConfigError(f"schedulers: none of {list(settings.schedulers)} applies to scenario "
                          f"{settings.scenario!r} ({skipped})")
    return run, skipped


def run_all(names: list[str], inputs: registry.BuildInputs, times, settings: EvalSettings,
            log: Callable[[str], None] = print) -> tuple[dict[str, EpisodeResults], dict]:
    """Build each scheduler from the registry and run it on ``times [E, I, T]``: policies in the
    env (:func:`run_scheduler`), bounds per folder (:func:`run_bound`)."""
    results: dict[str, EpisodeResults] = {}
    objects = {}
    for n in names:
        t0 = time.perf_counter()
        obj, info = registry.build(n, inputs)
        setup_s = time.perf_counter() - t0
        if registry.get(n).kind == "bound":
            res = run_bound(inputs.problem, obj, times)
        else:
            res = run_scheduler(inputs.problem, obj, times, device=settings.device,
                                max_envs=settings.max_envs)
        res.op_times = None
        res.info = {**info, **(obj.run_info() if hasattr(obj, "run_info") else {}),
                    "setup_s": setup_s}
        res.wall_s += setup_s
        results[n], objects[n] = res, obj
        log(f"{n}: {len(times)} episodes in {res.wall_s:.2f} s")
    return results, objects


def run_evaluation(settings: EvalSettings, problem: Problem, out_dir: str | Path, *,
                   policy: LoadedPolicy | None = None,
                   log: Callable[[str], None] = print) -> dict:
    """The evaluation of typed inputs: run, compute the statistics, write the outputs into
    ``out_dir``, log to W&B and print the table. Returns the content of ``results.json``."""
    t_start = time.perf_counter()
    replayed = load_replay(settings.replay, problem, imputation=settings.replay_imputation,
                           seed=settings.eval_seed) if settings.replay else None
    if replayed is not None:  # the episodes are the recorded ones
        settings = dataclasses.replace(settings, episodes=replayed.num_episodes)
    names, skipped = applicable(settings, problem, policy is not None, log)
    if settings.output.figures and not 0 <= settings.output.gantt_episode < settings.episodes:
        raise ConfigError(f"output.gantt_episode: expected 0..{settings.episodes - 1}, got "
                          f"{settings.output.gantt_episode}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    times = replayed.times if replayed is not None else \
        sample_folders(problem, settings.episodes, settings.eval_seed)
    nominal = nominal_schedule(problem.assembly)
    inputs = registry.BuildInputs(
        problem, nominal, settings.scheduler, policy=policy.module if policy else None,
        policy_obs_mode=policy.obs_mode if policy else "paper")
    results, objects = run_all(names, inputs, times, settings, log)
    threshold, iterations = problem.stress.threshold, problem.iterations
    stats = {n: report.scheduler_stats(r, results, threshold=threshold,
                                       bootstrap=settings.bootstrap, iterations=iterations,
                                       paired_with=settings.paired_with)
             for n, r in results.items()}
    payload = {"meta": _meta(settings, problem, nominal, names, skipped, policy), "stats": stats}
    if replayed is not None:
        payload["meta"]["replay"] = replayed.info()
    files.write_text(out / "config.yaml", _config_used(settings, policy if "rl" in names else None))
    if settings.output.csv:
        header, rows = report.episode_rows(results, iterations)
        files.write_csv(out / "episodes.csv", header, rows)
    if settings.output.figures:
        payload["figures"] = _figures(settings, problem, out, results, objects, times, nominal)
    payload["meta"]["wall_s"] = time.perf_counter() - t_start
    files.write_json(out / "results.json", payload)
    payload["table"] = report.markdown_table(stats, iterations, settings.paired_with)
    wandb_dir = log_to_wandb(settings, out, payload)
    if wandb_dir is not None:
        payload["wandb_dir"] = str(wandb_dir)
    if settings.output.print_table:
        _print_summary(settings, problem, payload, out, wandb_dir, log)
    return payload


def _meta(settings: EvalSettings, problem: Problem, nominal, names, skipped,
          policy: LoadedPolicy | None) -> dict:
    ids = problem.assembly.task_ids
    return {
        "scenario": settings.scenario, "assembly": problem.assembly.identity,
        "reward": settings.config.get("reward"), "episodes": settings.episodes,
        "eval_seed": settings.eval_seed, "iterations": problem.iterations,
        "threshold": problem.stress.threshold, "schedulers": names, "skipped": skipped,
        "checkpoint": plain_config(settings.config.get("checkpoint")),
        "checkpoint_files": list(policy.files) if policy else [],
        "rl_obs_mode": policy.obs_mode if policy and "rl" in names else None,
        "device": settings.device,
        "nominal": {"makespan": nominal.makespan, "optimal": nominal.optimal,
                    "cobot_order_ids": [ids[i] for i in nominal.cobot_order],
                    "operator_order_ids": [ids[i] for i in nominal.operator_order]},
        "units": "minutes",
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": _versions(),
    }


def _config_used(settings: EvalSettings, policy: LoadedPolicy | None) -> str:
    """The resolved config as YAML, with ``env.obs_mode`` the layout ``rl`` actually ran with."""
    cfg = OmegaConf.create(settings.config)
    if policy is not None and cfg.get("env") is not None:
        cfg.env.obs_mode = policy.obs_mode
    return OmegaConf.to_yaml(cfg)


def table_header(settings: EvalSettings, problem: Problem) -> str:
    """The line above the printed table: scenario, assembly (name, hash, tasks), folders, seed."""
    a = problem.assembly.identity
    return (f"{settings.scenario} on assembly {a['name']} ({a['num_tasks']} tasks, hash "
            f"{a['hash']}): {settings.episodes} folders, eval_seed {settings.eval_seed}, total "
            "time [min]")


def _print_summary(settings, problem, payload, out, wandb_dir, log) -> None:
    log(f"\n{table_header(settings, problem)}")
    if "replay" in payload["meta"]:
        r = payload["meta"]["replay"]
        by = ", ".join(f"{k} {v}" for k, v in r["imputed_by"].items())
        log(f"replayed from {r['file']}: {r['episodes']} episodes of {r['iterations']} recorded "
            f"folder(s); {r['imputed']} of {r['entries']} operator entries imputed "
            f"({r['imputation_mode']}: {by}); "
            f"{r['left_out_folders']} recorded folders left out")
    log("")
    log(payload["table"])
    if problem.iterations > 1:
        log("\nper-iteration median (IQR) of the iteration time [min]\n")
        log(report.iteration_table(payload["stats"], "iteration_time"))
        log("\nper-iteration median (IQR) of the stress Λ at iteration end\n")
        log(report.iteration_table(payload["stats"], "iteration_stress"))
    if payload["meta"]["checkpoint_files"]:
        log(f"\nrl: {', '.join(payload['meta']['checkpoint_files'])} "
            f"(obs_mode={payload['meta']['rl_obs_mode']})")
    log(f"\nresults in {out}")
    if wandb_dir is not None:
        log(f"W&B run in {wandb_dir}")


def summary_columns(iterations: int) -> list[str]:
    cols = ["scheduler", "n", "mean", "std", "median", "p90", "p95", "p99", "max", "cvar90",
            "outliers", "vs_static_mean", "vs_static_ci_low", "vs_static_ci_high",
            "gap_clairvoyant_mean", "gap_clairvoyant_pct"]
    if iterations > 1:
        cols += ["rests_mean", "steps_above_share", "final_stress_median", "return_mean"]
    return cols


def summary_rows(stats: dict, iterations: int) -> list[list]:
    """The summary table as rows of numbers (None where a value does not apply), in the order
    of :func:`summary_columns`."""
    rows = []
    for name, s in stats.items():
        t, d, g = s["total_time"], s.get("vs_static") or {}, s.get("vs_clairvoyant") or {}
        row = [name, t["n"], t["mean"], t["std"], t["median"], t["p90"], t["p95"], t["p99"],
               t["max"], t["cvar90"], t["outliers"], d.get("mean"), d.get("ci_low"),
               d.get("ci_high"), g.get("mean"), g.get("pct")]
        if iterations > 1:
            pol = "return" in s
            row += [s["num_rests"]["mean"] if pol else None,
                    s["steps_above_threshold"]["share"] if pol else None,
                    s["final_stress"]["median"] if pol and "final_stress" in s else None,
                    s["return"]["mean"] if pol else None]
        rows.append(row)
    return rows


def log_to_wandb(settings: EvalSettings, out: Path, payload: dict) -> Path | None:
    """One W&B run (``logger`` block, offline by default) holding the summary table, the
    per-iteration profiles (setup 2) and the figures; returns its directory, or None when
    ``logger.backend`` is not ``wandb`` or ``logger.mode`` is ``disabled``."""
    lcfg = settings.logger
    if lcfg.get("backend", "none") != "wandb" or lcfg.get("mode", "offline") == "disabled":
        return None
    import wandb

    from hrc_torchrl.run_logger import init_wandb

    stats, iterations = payload["stats"], int(payload["meta"]["iterations"])
    run = init_wandb(out, lcfg, dict(settings.config), settings.run_name)
    try:
        data = {"summary_table": wandb.Table(columns=summary_columns(iterations),
                                             data=summary_rows(stats, iterations))}
        if iterations > 1:
            for key in ("iteration_time", "iteration_stress"):
                rows = [[n, i + 1, p["median"][i], p["q1"][i], p["q3"][i]]
                        for n, s in stats.items() if key in s
                        for p in [s[key]] for i in range(len(p["median"]))]
                data[key] = wandb.Table(columns=["scheduler", "iteration", "median", "q1", "q3"],
                                        data=rows)
        for fig in payload.get("figures", []):
            data[f"figures/{Path(fig).stem}"] = wandb.Image(str(out / fig))
        run.log(data)
        for n, s in stats.items():
            run.summary[f"{n}/total_time_mean"] = s["total_time"]["mean"]
            run.summary[f"{n}/total_time_p95"] = s["total_time"]["p95"]
        run_dir = Path(run.dir).parent  # <out>/wandb/offline-run-* (run.dir is its files/)
    finally:
        run.finish()
        # finish() can return before the service has flushed an offline run (as in RunLogger)
        wandb.teardown()
    return run_dir


def _figures(settings: EvalSettings, problem: Problem, out: Path,
             results: dict[str, EpisodeResults], objects: dict, times, nominal) -> list[str]:
    """The figures of the run (file names, in ``out``): the box plot; setup 2: the iteration
    profiles; a Gantt chart per ``output.gantt`` scheduler that ran in the env."""
    written = []
    scen, iterations, o = settings.scenario, problem.iterations, settings.output
    written.append(figures.boxplot_total_time(
        {n: r.total_time for n, r in results.items()}, out / "boxplot_total_time.png",
        title=f"{scen}: total time per folder ({len(times)} folders)",
        reference=nominal.makespan if iterations == 1 else None))
    pol = {n: r for n, r in results.items() if r.is_policy}
    if iterations > 1 and pol:
        from hrc_torchrl.evaluation.metrics import iteration_profile

        written.append(figures.iteration_profile_plot(
            {n: iteration_profile(r.iteration_times) for n, r in pol.items()},
            out / "iteration_time.png", ylabel="iteration time [min]",
            title=f"{scen}: median ± IQR per iteration"))
        written.append(figures.iteration_profile_plot(
            {n: iteration_profile(r.iteration_stress) for n, r in pol.items()},
            out / "iteration_stress.png", ylabel="stress Λ at iteration end",
            title=f"{scen}: median ± IQR per iteration", threshold=problem.stress.threshold))
    ep, assembly = o.gantt_episode, problem.assembly
    common_ids = [assembly.tasks[i].id for i in assembly.common_tasks]
    shown = o.gantt_iterations if iterations > 1 else None
    part = f", first {shown} of {iterations} iterations" if shown and shown < iterations else ""
    for n in o.gantt:
        if n not in pol:
            continue
        rows, total = run_gantt(problem, objects[n], times, ep, device=settings.device)
        written.append(figures.gantt_chart(
            rows, out / f"gantt_{n}.png", common_ids=common_ids, max_iterations=shown,
            title=f"{scen}, folder {ep}, {n}: total {total:.3f} min{part} (hatched: common)"))
    return [p.name for p in written]


def _versions() -> dict:
    import tensordict
    import torch
    import torchrl

    return {"python": platform.python_version(), "torch": torch.__version__,
            "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
            "numpy": np.__version__}
