"""Evaluation entry point (docs/model.md §6): every applicable scheduler on the same sampled folders.

    python -m hrc_torchrl.evaluate scenario=high_variance checkpoint=PATH
    python -m hrc_torchrl.evaluate scenario=stress episodes=200
    python -m hrc_torchrl.evaluate scenario=high_variance "checkpoint=[RUN_A,RUN_B]"   # seed ensemble

Writes into the Hydra run dir: ``results.json`` (statistics per scheduler, paired differences
vs ``static`` with bootstrap CIs, gaps to ``clairvoyant``), ``episodes.csv`` (one row per folder
and scheduler), the figures (``boxplot_total_time.png``; setup 2: ``iteration_time.png``,
``iteration_stress.png``; ``gantt_<scheduler>.png``) and ``config.yaml`` (the resolved config
actually used), all atomically; prints a markdown summary table. Without a checkpoint only the
non-learning schedulers run. With ``logger=wandb`` (the default, offline) the summary table
(``wandb.Table``) and the figures (``wandb.Image``) also go to one W&B run (group = scenario,
job_type = eval) under ``<run dir>/wandb``; ``logger=none`` turns that off. :func:`evaluate` is
the same pipeline callable without Hydra.
"""

from __future__ import annotations

import importlib
import platform
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig, ListConfig, OmegaConf

from hrc_torchrl import files
from hrc_torchrl import schedulers as sch
from hrc_torchrl.config import assembly_from_cfg
from hrc_torchrl.errors import AssemblyError, ConfigError
from hrc_torchrl.evaluation import figures, report
from hrc_torchrl.evaluation.runner import (
    EpisodeResults,
    applicable,
    run_clairvoyant,
    run_gantt,
    run_scheduler,
    sample_folders,
    scenario_model,
)
from hrc_torchrl.problem.operator_models import expected_durations
from hrc_torchrl.schedulers.lookahead import RolloutScheduler

LOGGER_BACKENDS = ("wandb", "csv", "none")  # csv = none here: the result files are always written


def _int(cfg: DictConfig, key: str, minimum: int | None = None) -> int:
    v = OmegaConf.select(cfg, key)
    if not isinstance(v, int) or isinstance(v, bool) or (minimum is not None and v < minimum):
        need = f"an integer >= {minimum}" if minimum is not None else "an integer"
        raise ConfigError(f"{key}: expected {need}, got {v!r}")
    return v


def validate(cfg: DictConfig) -> list[str]:
    """Check the evaluation keys before any work; return the requested scheduler names."""
    _int(cfg, "episodes", 1)
    _int(cfg, "eval_seed")
    _int(cfg, "max_envs", 1)
    if cfg.get("num_threads") is not None:
        _int(cfg, "num_threads", 1)
    names = cfg.get("schedulers")
    if names is None or isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"schedulers: expected a list of names from "
                          f"{list(sch.SCHEDULER_NAMES)}, got {names!r}")
    unknown = [n for n in names if n not in sch.SCHEDULER_NAMES]
    if unknown:
        raise ConfigError(f"schedulers: unknown scheduler(s) {unknown}; expected names from "
                          f"{list(sch.SCHEDULER_NAMES)}")
    if len(names) == 0:
        raise ConfigError("schedulers: expected at least one scheduler")
    refs = cfg.get("paired_with", ["static"])
    if refs is None or isinstance(refs, str) or not all(
            isinstance(n, str) and n in sch.SCHEDULER_NAMES for n in refs):
        raise ConfigError(f"paired_with: expected a list of scheduler names from "
                          f"{list(sch.SCHEDULER_NAMES)}, got {refs!r}")
    backend = OmegaConf.select(cfg, "logger.backend", default="none")
    if backend not in LOGGER_BACKENDS:
        raise ConfigError(f"logger.backend: expected one of {list(LOGGER_BACKENDS)}, got "
                          f"{backend!r}")
    mode = OmegaConf.select(cfg, "logger.mode", default="offline")
    if backend == "wandb" and mode not in ("offline", "online", "disabled"):
        raise ConfigError(f"logger.mode: expected offline, online or disabled, got {mode!r}")
    for ckpt in checkpoint_paths(cfg):
        if not isinstance(ckpt, str) or not Path(ckpt).exists():
            raise ConfigError(f"checkpoint: file or run directory not found: {ckpt!r}")
    expected = OmegaConf.select(cfg, "dispatch.expected_times", default="model")
    if expected not in ("model", "nominal"):
        raise ConfigError(f"dispatch.expected_times: expected 'model' or 'nominal', got "
                          f"{expected!r}")
    rule = OmegaConf.select(cfg, "dispatch.rule", default="replan")
    if rule not in sch.DispatchScheduler.RULES:
        raise ConfigError(f"dispatch.rule: expected one of {list(sch.DispatchScheduler.RULES)}, "
                          f"got {rule!r}")
    if "rollout" in names:
        try:
            RolloutScheduler(None, **_rollout_kwargs(cfg))
        except (ValueError, TypeError) as exc:
            raise ConfigError(str(exc)) from None
    return list(dict.fromkeys(names))


def checkpoint_paths(cfg: DictConfig) -> list:
    """``checkpoint`` as a list: [] (none), [path], or the members of a seed ensemble
    (``checkpoint=[run_a,run_b]``: ``rl`` acts greedily on the mean of their Q-values)."""
    ckpt = cfg.get("checkpoint")
    if ckpt is None:
        return []
    if isinstance(ckpt, ListConfig | list | tuple):
        paths = list(ckpt)
        if not paths:
            raise ConfigError("checkpoint: expected a path or a non-empty list of paths, got []")
        return paths
    return [ckpt]


def _rollout_kwargs(cfg: DictConfig) -> dict:
    r = cfg.get("rollout") or {}
    return {k: r[k] for k in ("samples", "z", "seed", "max_envs", "max_tries") if k in r}


def _dispatch_means(cfg: DictConfig, assembly) -> list[float] | None:
    """The operator's expected durations both dispatching rules rank by (``dispatch.
    expected_times``: ``model`` = Monte Carlo mean of the scenario's model; ``nominal`` = None,
    the assembly's means)."""
    d = cfg.dispatch
    if d.get("expected_times", "model") != "model":
        return None
    return expected_durations(scenario_model(cfg, assembly), samples=int(d.samples),
                              seed=int(d.seed))


def _build(name: str, cfg: DictConfig, assembly, nominal, policy, policy_obs_mode):
    """Scheduler object and extra report info for ``name``."""
    if name in ("static", "static_rest"):
        return sch.static_scheduler(assembly, schedule=nominal,
                                    rest_at_threshold=name == "static_rest"), {}
    if name == "static_saa":
        s = cfg.static_saa
        sched, res = sch.static_saa_scheduler(
            assembly, scenario_model(cfg, assembly), samples=int(s.samples), seed=int(s.seed),
            max_candidates=int(s.get("max_candidates", 256)))
        info = {"saa": {"operator_common_ids": [assembly.tasks[i].id for i in res.operator_common],
                        "sample_mean": res.sample_mean, "nominal_sample_mean": res.nominal_mean,
                        "samples": res.samples, "method": res.method,
                        "candidates": res.candidates}}
        return sched, info
    if name in ("dispatch", "dispatch_greedy"):
        d = cfg.dispatch
        rule = "greedy" if name == "dispatch_greedy" else d.rule
        sched = sch.DispatchScheduler(rule=rule, operator_means=_dispatch_means(cfg, assembly),
                                      name=name)
        return sched, {"rule": rule, "expected_times": d.get("expected_times", "model")}
    if name == "rollout":  # the look-ahead's base is the replan rule, whatever dispatch.rule says
        sched = RolloutScheduler(scenario_model(cfg, assembly),
                                 operator_means=_dispatch_means(cfg, assembly),
                                 **_rollout_kwargs(cfg))
        return sched, {"base": "dispatch (replan)",
                       "expected_times": cfg.dispatch.get("expected_times", "model")}
    if name == "random":
        return sch.RandomScheduler(seed=int(cfg.random.seed)), {}
    if name == "rl":
        return sch.PolicyScheduler(policy, obs_mode=policy_obs_mode), {"obs_mode": policy_obs_mode}
    if name == "clairvoyant":
        return sch.Clairvoyant(time_limit_s=float(cfg.clairvoyant.time_limit_s)), {}
    raise ConfigError(f"unknown scheduler {name!r}")


def evaluate(cfg: DictConfig, out_dir: str | Path, *, policy: Callable | None = None,
             policy_obs_mode: str = "paper", log: Callable[[str], None] = print) -> dict:
    """Run the evaluation of ``cfg`` (conf/evaluate.yaml) and write the outputs into ``out_dir``.

    ``policy`` is the module the ``rl`` scheduler wraps (already loaded). Returns the content of
    ``results.json``.
    """
    t_start = time.perf_counter()
    names = validate(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    episodes, seed = int(cfg.episodes), int(cfg.eval_seed)
    iterations = int(cfg.scenario.get("iterations", 1))
    threshold = float(OmegaConf.select(cfg, "scenario.stress.threshold", default=0.6))
    device = str(cfg.get("device", "cpu"))
    skipped = {}
    run_names = []
    for n in names:
        ok, why = applicable(n, cfg, policy is not None)
        if ok:
            run_names.append(n)
        else:
            skipped[n] = why
            log(f"note: skipping {n}: {why}")
    if not run_names:
        raise ConfigError(f"schedulers: none of {names} applies to scenario "
                          f"{cfg.scenario.name!r} ({skipped})")

    assembly = assembly_from_cfg(cfg)
    times = sample_folders(cfg, episodes, seed)
    nominal = sch.nominal_schedule(assembly)
    results: dict[str, EpisodeResults] = {}
    objects = {}
    for n in run_names:
        t0 = time.perf_counter()
        obj, info = _build(n, cfg, assembly, nominal, policy, policy_obs_mode)
        setup_s = time.perf_counter() - t0
        if getattr(obj, "is_policy", True):
            res = run_scheduler(cfg, obj, times, device=device, max_envs=int(cfg.max_envs))
        else:
            res = run_clairvoyant(cfg, obj, times)
        res.op_times = None
        res.info = {**info, **(obj.run_info() if hasattr(obj, "run_info") else {}),
                    "setup_s": setup_s}
        res.wall_s += setup_s
        results[n], objects[n] = res, obj
        log(f"{n}: {episodes} episodes in {res.wall_s:.2f} s")

    paired_with = list(cfg.get("paired_with", ["static"]))
    stats = {n: report.scheduler_stats(r, results, threshold=threshold,
                                       bootstrap=cfg.bootstrap, iterations=iterations,
                                       paired_with=paired_with)
             for n, r in results.items()}
    ids = assembly.task_ids
    payload = {
        "meta": {
            "scenario": cfg.scenario.name, "assembly": assembly.name,
            "reward": OmegaConf.to_container(cfg.reward, resolve=True),
            "episodes": episodes, "eval_seed": seed, "iterations": iterations,
            "threshold": threshold, "schedulers": run_names, "skipped": skipped,
            "checkpoint": _plain(cfg.get("checkpoint")), "device": device,
            "nominal": {"makespan": nominal.makespan, "optimal": nominal.optimal,
                        "cobot_order_ids": [ids[i] for i in nominal.cobot_order],
                        "operator_order_ids": [ids[i] for i in nominal.operator_order]},
            "units": "minutes",
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "versions": _versions(),
        },
        "stats": stats,
    }
    files.write_text(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    if cfg.output.get("csv", True):
        header, rows = report.episode_rows(results, iterations)
        files.write_csv(out / "episodes.csv", header, rows)
    if cfg.output.get("figures", True):
        payload["figures"] = _figures(cfg, out, results, objects, times, nominal, assembly,
                                      iterations, threshold, device)
    payload["meta"]["wall_s"] = time.perf_counter() - t_start
    files.write_json(out / "results.json", payload)
    table = report.markdown_table(stats, iterations, paired_with)
    payload["table"] = table
    wandb_dir = log_to_wandb(cfg, out, payload)
    if wandb_dir is not None:
        payload["wandb_dir"] = str(wandb_dir)
    if cfg.output.get("print_table", True):
        log(f"\n{cfg.scenario.name}: {episodes} folders, eval_seed {seed}, total time [min]\n")
        log(table)
        if iterations > 1:
            log("\nper-iteration median (IQR) of the iteration time [min]\n")
            log(report.iteration_table(stats, "iteration_time"))
            log("\nper-iteration median (IQR) of the stress Λ at iteration end\n")
            log(report.iteration_table(stats, "iteration_stress"))
        log(f"\nresults in {out}")
        if wandb_dir is not None:
            log(f"W&B run in {wandb_dir}")
    return payload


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


def log_to_wandb(cfg: DictConfig, out: Path, payload: dict) -> Path | None:
    """One W&B run (``logger`` block, offline by default) holding the summary table, the
    per-iteration profiles (setup 2) and the figures; returns its directory, or None when
    ``logger.backend`` is not ``wandb`` or ``logger.mode`` is ``disabled``."""
    lcfg = cfg.get("logger")
    if lcfg is None or lcfg.get("backend", "none") != "wandb" or \
            lcfg.get("mode", "offline") == "disabled":
        return None
    import wandb

    from hrc_torchrl.run_logger import _init_wandb

    stats, iterations = payload["stats"], int(payload["meta"]["iterations"])
    name = cfg.get("run_name") or f"{cfg.scenario.name}-eval-e{cfg.eval_seed}"
    run = _init_wandb(out, lcfg, OmegaConf.to_container(cfg, resolve=True), str(name))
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


def _figures(cfg, out, results, objects, times, nominal, assembly, iterations, threshold,
             device) -> list[str]:
    written = []
    scen = cfg.scenario.name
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
            title=f"{scen}: median ± IQR per iteration", threshold=threshold))
    ep = int(cfg.output.get("gantt_episode", 0))
    if not 0 <= ep < len(times):
        raise ConfigError(f"output.gantt_episode: expected 0..{len(times) - 1}, got {ep}")
    common_ids = [assembly.tasks[i].id for i in assembly.common_tasks]
    shown = cfg.output.get("gantt_iterations") if iterations > 1 else None
    part = f", first {shown} of {iterations} iterations" if shown and shown < iterations else ""
    for n in cfg.output.get("gantt", []) or []:
        if n not in pol:
            continue
        rows, total = run_gantt(cfg, objects[n], times, ep, device=device)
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


def _plain(value):
    return OmegaConf.to_container(value) if isinstance(value, ListConfig) else value


def _load_policy(cfg: DictConfig, log=print):
    """The ``rl`` actor of ``cfg.checkpoint`` (one path, or a list: their mean-Q ensemble) and
    the observation mode to build its env with."""
    try:
        ck = importlib.import_module("hrc_torchrl.learn.checkpoint")
    except ImportError as exc:
        raise ConfigError(f"checkpoint: cannot load policies: hrc_torchrl.learn.checkpoint is "
                          f"not available ({exc})") from None
    paths = [str(p) for p in checkpoint_paths(cfg)]
    device = str(cfg.get("device", "cpu"))
    try:
        if len(paths) == 1:
            policy, train_cfg = ck.load_policy(paths[0], device)
            train_cfgs = [train_cfg]
        else:
            policy, train_cfgs = ck.load_ensemble_policy(paths, device)
            log(f"rl: greedy on the mean Q of {len(paths)} checkpoints")
    except ValueError as exc:  # CheckpointError: unreadable, wrong format, shape mismatch
        where = paths[0] if len(paths) == 1 else paths
        raise ConfigError(f"checkpoint {where!r}: {exc}") from None
    for train_cfg in train_cfgs:
        train_scen = OmegaConf.select(train_cfg, "scenario.name")
        if train_scen is not None and train_scen != cfg.scenario.name:
            log(f"note: the policy was trained on scenario {train_scen!r}, evaluated on "
                f"{cfg.scenario.name!r}")
        train_rew = OmegaConf.select(train_cfg, "reward.kind")
        if train_rew is not None and train_rew != cfg.reward.get("kind"):
            log(f"note: the policy was trained with reward {train_rew!r}; returns use "
                f"{cfg.reward.get('kind')!r}")
    return policy, OmegaConf.select(train_cfgs[0], "env.obs_mode", default="paper")


@hydra.main(config_path="../conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    try:
        validate(cfg)
        threads = cfg.get("num_threads")
        if threads:
            import torch

            torch.set_num_threads(int(threads))
        policy, obs_mode = (None, "paper")
        if checkpoint_paths(cfg):
            policy, obs_mode = _load_policy(cfg)
        evaluate(cfg, hc.runtime.output_dir, policy=policy, policy_obs_mode=obs_mode)
    except (ConfigError, AssemblyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
