"""Evaluation entry point (docs/model.md §6): every applicable scheduler on the same sampled folders.

    python -m hrc_torchrl.evaluate scenario=high_variance checkpoint=PATH
    python -m hrc_torchrl.evaluate scenario=stress episodes=200
    python -m hrc_torchrl.evaluate scenario=high_variance "checkpoint=[RUN_A,RUN_B]"   # seed ensemble

Writes into the Hydra run dir: ``results.json`` (statistics per scheduler, paired differences
vs ``static`` with bootstrap CIs, gaps to ``clairvoyant``; ``meta`` names the scenario, the
assembly actually used (name, content hash, number of tasks), the checkpoint files and the
observation layout ``rl`` ran with), ``episodes.csv`` (one row per folder and scheduler), the
figures (``boxplot_total_time.png``; setup 2: ``iteration_time.png``, ``iteration_stress.png``;
``gantt_<scheduler>.png``) and ``config.yaml`` (the resolved config actually used), all
atomically; prints a markdown summary table. Without a checkpoint only the non-learning
schedulers run; a checkpoint trained on another assembly, or an ``env.obs_mode`` other than the
checkpoint's, is refused before anything is written. With ``logger=wandb`` (the default, offline)
the summary table (``wandb.Table``) and the figures (``wandb.Image``) also go to one W&B run
(group = scenario, job_type = eval) under ``<run dir>/wandb``; ``logger=none`` turns that off.

The config is read once, here: :meth:`EvalSettings.from_cfg` (the run settings, validated),
:func:`~hrc_torchrl.config.problem_from_cfg` (the problem) and the scheduler registry
(:mod:`hrc_torchrl.schedulers.registry`); :func:`run_evaluation` and everything below it take
those typed objects. :func:`evaluate` is the same pipeline callable without Hydra.
"""

from __future__ import annotations

import dataclasses
import platform
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, ListConfig, OmegaConf

from hrc_torchrl import files
from hrc_torchrl.config import discard_stub_run_dir, problem_from_cfg, refuse_unknown_appended_keys
from hrc_torchrl.errors import AssemblyError, ConfigError, check_choice, check_int, short_repr
from hrc_torchrl.evaluation import figures, report
from hrc_torchrl.evaluation.replay import load_replay
from hrc_torchrl.evaluation.runner import (
    EpisodeResults,
    run_bound,
    run_gantt,
    run_scheduler,
    sample_folders,
)
from hrc_torchrl.learn import checkpoint as ckpt_io
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.problem.settings import OBS_MODES
from hrc_torchrl.schedulers import registry
from hrc_torchrl.schedulers.solver import nominal_schedule

LOGGER_BACKENDS = ("wandb", "csv", "none")  # csv = none here: the result files are always written
LOGGER_MODES = ("offline", "online", "disabled")


# ---- settings: the config, read and validated once ---------------------------------------------
@dataclass(frozen=True)
class OutputSettings:
    """``output`` block: which files to write and what to print."""

    csv: bool = True
    figures: bool = True
    gantt: tuple[str, ...] = ()
    gantt_episode: int = 0
    gantt_iterations: int | None = None
    print_table: bool = True


@dataclass(frozen=True)
class EvalSettings:
    """Everything an evaluation run reads from its config besides the problem, validated.

    ``schedulers``: the requested names (registry order is not imposed; duplicates dropped);
    ``checkpoints``: ``[]``, one path, or the members of a seed ensemble; ``obs_mode``:
    ``env.obs_mode`` (the layout of the non-learning schedulers' envs); ``obs_mode_requested``:
    whether it was asked for (then a checkpoint must have it); ``scheduler``: one plain settings
    block per registry block (``scheduler["dispatch"]["rule"]``); ``config``: the whole resolved
    config as plain data (written to ``config.yaml`` and given to W&B).
    """

    scenario: str
    episodes: int
    eval_seed: int
    max_envs: int
    device: str
    schedulers: tuple[str, ...]
    paired_with: tuple[str, ...]
    checkpoints: tuple[str, ...]
    obs_mode: str
    obs_mode_requested: bool
    scheduler: Mapping[str, Mapping[str, Any]]
    bootstrap: Mapping[str, Any]
    output: OutputSettings
    logger: Mapping[str, Any]
    run_name: str
    num_threads: int | None = None
    config: Mapping[str, Any] = field(default_factory=dict)
    replay: str | None = None

    @classmethod
    def from_cfg(cls, cfg: DictConfig, *, obs_mode_requested: bool | None = None
                 ) -> EvalSettings:
        """Validate the evaluation keys of a composed ``conf/evaluate.yaml``; a bad value raises
        :class:`ConfigError` naming the key. ``obs_mode_requested``: whether ``env.obs_mode``
        was given (the CLI knows from its overrides); None: when it is not the default
        ``paper``."""
        names = _names("schedulers", cfg.get("schedulers"))
        if not names:
            raise ConfigError("schedulers: expected at least one scheduler")
        paired = _names("paired_with", cfg.get("paired_with", ["static"]))
        threads = cfg.get("num_threads")
        lcfg = _plain(cfg.get("logger")) or {}
        backend = check_choice("logger.backend", lcfg.get("backend", "none"), LOGGER_BACKENDS)
        if backend == "wandb":
            check_choice("logger.mode", lcfg.get("mode", "offline"), LOGGER_MODES)
        obs_mode = check_choice("env.obs_mode", OmegaConf.select(cfg, "env.obs_mode",
                                                                 default="paper"), OBS_MODES)
        if obs_mode_requested is None:
            obs_mode_requested = obs_mode != "paper"
        scheduler = registry.check_settings(_plain(cfg.get("scheduler")), names)
        out = _plain(cfg.get("output")) or {}
        gi = out.get("gantt_iterations")
        output = OutputSettings(
            csv=bool(out.get("csv", True)), figures=bool(out.get("figures", True)),
            gantt=tuple(out.get("gantt") or ()),
            gantt_episode=check_int("output.gantt_episode", out.get("gantt_episode", 0)),
            gantt_iterations=None if gi is None else check_int("output.gantt_iterations", gi,
                                                               minimum=1),
            print_table=bool(out.get("print_table", True)))
        return cls(
            scenario=str(OmegaConf.select(cfg, "scenario.name", default="custom")),
            episodes=check_int("episodes", cfg.get("episodes"), minimum=1),
            eval_seed=check_int("eval_seed", cfg.get("eval_seed")),
            max_envs=check_int("max_envs", cfg.get("max_envs"), minimum=1),
            device=str(cfg.get("device", "cpu")), schedulers=names, paired_with=paired,
            checkpoints=tuple(checkpoint_paths(cfg)), obs_mode=obs_mode,
            obs_mode_requested=obs_mode_requested, scheduler=scheduler,
            bootstrap=_plain(cfg.get("bootstrap")) or {}, output=output, logger=lcfg,
            run_name=str(cfg.get("run_name") or f"{cfg.scenario.name}-eval-e{cfg.eval_seed}"),
            num_threads=None if threads is None else check_int("num_threads", threads, minimum=1),
            config=OmegaConf.to_container(cfg, resolve=True), replay=_replay_path(cfg))


def _replay_path(cfg: DictConfig) -> str | None:
    """``replay``: None, or the path of a recorded-executions CSV (docs/populations.md §5)."""
    value = cfg.get("replay")
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"replay: expected the path of a recorded-executions CSV, got "
                          f"{short_repr(_plain(value))}")
    return value


def _names(key: str, names) -> tuple[str, ...]:
    """A list of registered scheduler names, deduplicated in order."""
    known = list(registry.SCHEDULER_NAMES)
    if names is None or isinstance(names, str) or not all(isinstance(n, str) for n in names):
        what = "a list of names" if key == "schedulers" else "a list of scheduler names"
        raise ConfigError(f"{key}: expected {what} from {known}, got {short_repr(_plain(names))}")
    unknown = [n for n in names if n not in registry.REGISTRY]
    if unknown:
        if key == "schedulers":
            raise ConfigError(f"schedulers: unknown scheduler(s) {unknown}; expected names from "
                              f"{known}")
        raise ConfigError(f"{key}: expected a list of scheduler names from {known}, got "
                          f"{short_repr(_plain(names))}")
    return tuple(dict.fromkeys(names))


def validate(cfg: DictConfig) -> list[str]:
    """Check the evaluation keys before any work; return the requested scheduler names."""
    return list(EvalSettings.from_cfg(cfg).schedulers)


def checkpoint_paths(cfg: DictConfig) -> list:
    """``checkpoint`` as a list: [] (none), [path], or the members of a seed ensemble
    (``checkpoint=[run_a,run_b]``: ``rl`` acts greedily on the mean of their Q-values); every
    one must exist (a ``.pt`` file or a run directory)."""
    ckpt = cfg.get("checkpoint")
    if ckpt is None:
        return []
    paths = list(ckpt) if isinstance(ckpt, ListConfig | list | tuple) else [ckpt]
    if not paths:
        raise ConfigError("checkpoint: expected a path or a non-empty list of paths, got []")
    for p in paths:
        if not isinstance(p, str) or not Path(p).exists():
            raise ConfigError(f"checkpoint: file or run directory not found: {p!r}")
    return paths


def eval_problem(cfg: DictConfig, settings: EvalSettings) -> Problem:
    """The evaluation problem (its operator model samples on the CPU, so the folders do not
    depend on ``device``), with observation layout ``env.obs_mode`` (``rl`` runs with its
    checkpoint's)."""
    return problem_from_cfg(cfg, obs_mode=settings.obs_mode)


def obs_mode_overridden(task_overrides: list[str]) -> bool:
    """Whether the command line sets ``env.obs_mode`` (or swaps the ``env`` group)."""
    keys = [ov.lstrip("+~").partition("=")[0] for ov in task_overrides]
    return any(k in ("env.obs_mode", "env") for k in keys)


# ---- checkpoints: what they were trained on, checked at start-up -------------------------------
@dataclass(frozen=True)
class LoadedPolicy:
    """The ``rl`` policy: ``module`` (one actor or a mean-Q ensemble), the observation layout it
    was trained on, and the resolved ``.pt`` files it was read from."""

    module: Callable
    obs_mode: str
    files: tuple[str, ...]


def check_checkpoints(settings: EvalSettings, problem: Problem, log=print) -> list[dict]:
    """Read each checkpoint's header and refuse (one :class:`ConfigError` line naming the
    mismatch and what to pass) when it was trained on another assembly (content hash) than
    ``problem``'s, when ``env.obs_mode`` was set to another layout than its own, or when it was
    trained with another ``env.waiting`` than ``problem``'s (the policy would run with its wait
    action masked, or offered one it never learned). Returns one
    ``{"file", "assembly", "scenario", "obs_mode"}`` per checkpoint (``file``: resolved path)."""
    out = []
    here = problem.assembly.identity
    for path in settings.checkpoints:
        try:
            ck = ckpt_io.read_checkpoint(path, prefer=ckpt_io.POLICY_PREFER)
        except ckpt_io.CheckpointError as exc:
            raise ConfigError(str(exc)) from None
        ident = ckpt_io.checkpoint_identity(ck)
        asm, where = ident["assembly"], ck["path"]
        if asm is not None and asm["hash"] != here["hash"]:
            named = ck["config"].get("assembly")
            hint = f"assembly={named}" if isinstance(named, str) else \
                "assembly=<the YAML it was trained on>"
            raise ConfigError(
                f"checkpoint {where!r} was trained on assembly {asm['name']!r} (hash "
                f"{asm['hash']}, {asm['num_tasks']} tasks) but this evaluation uses "
                f"{here['name']!r} (hash {here['hash']}, {here['num_tasks']} tasks); pass {hint}")
        if settings.obs_mode_requested and settings.obs_mode != ident["obs_mode"]:
            raise ConfigError(
                f"env.obs_mode={settings.obs_mode} but checkpoint {where!r} was trained with "
                f"obs_mode={ident['obs_mode']}; drop env.obs_mode (rl runs with the "
                "checkpoint's) or pass a checkpoint trained with it")
        trained_waiting = bool((ck["config"].get("env") or {}).get("waiting", False))
        if trained_waiting != problem.waiting:
            want = str(trained_waiting).lower()
            raise ConfigError(
                f"checkpoint {where!r} was trained with env.waiting={want} but this evaluation "
                f"has env.waiting={str(problem.waiting).lower()}; pass env.waiting={want} (the "
                "wait action is part of the decision process every scheduler is compared on)")
        if ident["scenario"] is not None and ident["scenario"] != problem.scenario:
            log(f"note: the policy was trained on scenario {ident['scenario']!r}, evaluated on "
                f"{problem.scenario!r}")
        out.append({"file": str(Path(where).resolve()), **ident})
    return out


def load_checkpoint_policy(settings: EvalSettings, problem: Problem, log=print) -> LoadedPolicy:
    """Check the checkpoints (:func:`check_checkpoints`) and load the ``rl`` actor: one path, or
    the mean-Q ensemble of several."""
    headers = check_checkpoints(settings, problem, log)
    paths = list(settings.checkpoints)
    try:
        if len(paths) == 1:
            module, train_cfg = ckpt_io.load_policy(paths[0], settings.device)
            train_cfgs = [train_cfg]
        else:
            module, train_cfgs = ckpt_io.load_ensemble_policy(paths, settings.device)
            log(f"rl: greedy on the mean Q of {len(paths)} checkpoints")
    except ValueError as exc:  # CheckpointError: unreadable, wrong format, shape mismatch
        raise ConfigError(str(exc)) from None
    kind = (settings.config.get("reward") or {}).get("kind")
    for train_cfg in train_cfgs:
        train_rew = OmegaConf.select(train_cfg, "reward.kind")
        if train_rew is not None and train_rew != kind:
            log(f"note: the policy was trained with reward {train_rew!r}; returns use {kind!r}")
    return LoadedPolicy(module, headers[0]["obs_mode"], tuple(h["file"] for h in headers))


def _load_policy(cfg: DictConfig, log=print):
    """``(actor, obs_mode)`` of ``cfg.checkpoint`` (the former private entry; use
    :func:`load_checkpoint_policy`)."""
    settings = EvalSettings.from_cfg(cfg)
    loaded = load_checkpoint_policy(settings, eval_problem(cfg, settings), log)
    return loaded.module, loaded.obs_mode


# ---- the pipeline ------------------------------------------------------------------------------
def evaluate(cfg: DictConfig, out_dir: str | Path, *, policy: Callable | None = None,
             policy_obs_mode: str = "paper", log: Callable[[str], None] = print) -> dict:
    """Run the evaluation of ``cfg`` (conf/evaluate.yaml) and write the outputs into ``out_dir``.

    ``policy`` is the module the ``rl`` scheduler wraps (already loaded, trained with
    ``policy_obs_mode``); without it, ``cfg.checkpoint`` (if any) is checked and loaded here.
    Returns the content of ``results.json``.
    """
    settings = EvalSettings.from_cfg(cfg)
    problem = eval_problem(cfg, settings)
    loaded = None
    if policy is not None:
        files_used = tuple(h["file"] for h in check_checkpoints(settings, problem, log)) \
            if settings.checkpoints else ()
        loaded = LoadedPolicy(policy, policy_obs_mode, files_used)
    elif settings.checkpoints:
        loaded = load_checkpoint_policy(settings, problem, log)
    return run_evaluation(settings, problem, out_dir, policy=loaded, log=log)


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
    replayed = load_replay(settings.replay, problem) if settings.replay else None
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
        "checkpoint": _plain(settings.config.get("checkpoint")),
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
            f"folder(s); {r['imputed']} of {r['entries']} operator entries imputed ({by}); "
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


def _plain(value):
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True)
    return value


@hydra.main(config_path="../conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """The CLI: refuse bad input (unknown appended keys, bad values, a checkpoint that does not
    fit) before anything is written, then run :func:`run_evaluation`."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    try:
        refuse_unknown_appended_keys(cfg, list(hc.overrides.task), config_name="evaluate")
        settings = EvalSettings.from_cfg(
            cfg, obs_mode_requested=obs_mode_overridden(list(hc.overrides.task)))
        if settings.num_threads:
            import torch

            torch.set_num_threads(settings.num_threads)
        problem = eval_problem(cfg, settings)
        policy = load_checkpoint_policy(settings, problem) if settings.checkpoints else None
        run_evaluation(settings, problem, hc.runtime.output_dir, policy=policy)
    except (ConfigError, AssemblyError) as exc:
        discard_stub_run_dir(hc.runtime.output_dir)
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
