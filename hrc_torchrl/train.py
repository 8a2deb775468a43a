"""Entry point: Double DQN training, ``python -m hrc_torchrl.train scenario=bimodal``.

Leaves in the run directory (``outputs/train/<scenario>/<time>-<assembly>-s<seed>``):
``config.yaml`` (resolved config), ``assembly.yaml`` (the assembly trained on), ``metrics.csv``
(deterministic for a seed on CPU), ``timings.csv`` (steps/s, wall time), ``checkpoints/last.pt``
(every ``checkpointing.every_frames``), ``checkpoints/final.pt`` (the last policy),
``checkpoints/best.pt`` (highest greedy validation return, frame 0 included),
``checkpoints/averaged.pt`` (with ``train.weight_average_from``: the weight average, see
:mod:`hrc_torchrl.learn.validator`), ``eval_summary.json`` (the policy ``evaluate
checkpoint=<run dir>`` uses, ``best.pt`` or else ``final.pt``, greedy on
``train.final_eval_episodes`` evaluation folders; ``checkpoint`` names the file, ``assembly``
the assembly's name, content hash and size), and ``wandb/`` (offline run). Every checkpoint
also carries the assembly and the scenario. Training stops at exactly ``train.episodes``
episodes.

The loop, top to bottom: set ε -> collect a batch -> store -> k gradient updates (sample, loss,
backward, clip, step, soft target update) -> log -> validate -> checkpoint. Its parts live in
:mod:`hrc_torchrl.learn`: ``settings`` (the validated config), ``state`` (the counters),
``learner`` (networks, loss, optimizer), ``validator`` (greedy validation, weight average) and
``checkpointer`` (save / resume / best).

The CLI refuses bad input (unknown keys included, even appended with ``+``) with one line and
exit status 2, leaving no run directory; it ends with a few lines naming the run directory, the
evaluated checkpoint and its greedy mean / p95 total time.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
import torch
import yaml
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from hrc_torchrl.config import discard_stub_run_dir, make_env_from_cfg, refuse_unknown_appended_keys
from hrc_torchrl.errors import AssemblyError, ConfigError
from hrc_torchrl.files import write_json, write_text
from hrc_torchrl.learn import validator as validation
from hrc_torchrl.learn.checkpoint import FORMAT, CheckpointError, check_compatible, load_policy
from hrc_torchrl.learn.checkpointer import Checkpointer, open_resume, seed_everything
from hrc_torchrl.learn.dqn import PRIOR_REST_RULE, PRIOR_RULES, EpsilonSchedule
from hrc_torchrl.learn.learner import Learner
from hrc_torchrl.learn.settings import TrainSettings
from hrc_torchrl.learn.state import RecentEpisodes, TrainState
from hrc_torchrl.problem.assembly import default_conf_dir
from hrc_torchrl.run_logger import RunLogger, TimingsLog

BUFFER_KEYS = ("observation", "action_mask", "action", ("next", "observation"),
               ("next", "action_mask"), ("next", "reward"), ("next", "done"),
               ("next", "terminated"))


class _StopRequested(Exception):
    pass


def train(cfg: DictConfig, run_dir: str | Path, *, interactive: bool | None = None
          ) -> dict[str, Any]:
    """Train Double DQN as configured; return the final summary (``eval_summary.json``; its
    ``run_dir`` is where the run was written: the original one when resuming). ``interactive``
    (default: whether stderr is a terminal) decides ``train.progress_bar=auto``. See the module
    docstring."""
    s = TrainSettings.from_cfg(cfg)
    ckpt, run_dir = open_resume(s.resume, cfg, Path(run_dir))
    if s.num_threads:
        torch.set_num_threads(s.num_threads)
    seed_everything(s.seed)
    env = make_env_from_cfg(cfg, num_envs=s.num_envs, seed=s.seed)  # validates the problem
    if ckpt is not None:
        check_compatible(ckpt, env.obs_dim, env.A)
    # nothing is written before the whole configuration has been validated
    resolved = OmegaConf.to_container(cfg, resolve=True)
    learner = Learner(s, env)
    # no batch_size here: every draw names its own (n_updates batches at once, see below)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(s.buffer_size, device=s.device))
    eval_env = make_env_from_cfg(cfg, num_envs=s.eval_episodes, seed=s.seed)
    ckpt_er = Checkpointer(run_dir, _header(env, resolved), env, learner.actor,
                           learner.loss_module, learner.optim, buffer, learner.weight_average)
    ckpt_er.prepare()
    if ckpt is None:
        (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
        write_text(run_dir / "assembly.yaml", yaml.safe_dump(env.assembly.to_dict(),
                                                             sort_keys=False))
    validate = _validator(s, learner, eval_env, ckpt_er)
    state = TrainState() if ckpt is None else _resumed(ckpt_er, ckpt, run_dir)
    epsilon = _epsilon_schedule(s, env)
    logger = RunLogger(run_dir, s.logger, resolved, s.run_name, resume=ckpt is not None,
                       average_columns=s.weight_average_from is not None)
    timings = TimingsLog(run_dir / "timings.csv", resume=ckpt is not None)
    collector = Collector(env, learner.policy, frames_per_batch=s.frames_per_batch,
                          total_frames=-1, device=s.device, auto_register_policy_transforms=False)
    bar = _ProgressBar(s.episodes, state.episodes, s.progress_bar, interactive)
    recent = RecentEpisodes()
    t_start = time.perf_counter() - state.wall_s
    if ckpt is None and s.eval_every_frames:
        # the initial policy is a candidate too (with network.prior it is the dispatch rule)
        logger.log({"frames": 0, "episodes": 0, "updates": 0, "epsilon": s.eps_init,
                    **validate(state)})
    try:
        with _sigterm_requests_stop() as stop:
            eps = learner.set_epsilon(epsilon(state.frames))
            t0 = time.perf_counter()
            # a resumed run that had already reached its target goes straight to the final save
            for batch in collector if state.episodes < s.episodes else ():
                # ---- collect & store
                t_collect = time.perf_counter() - t0
                n = _store(batch, buffer, state, recent, s.episodes)
                # ---- gradient updates: sample, loss, backward, clip, step, soft target update
                t1 = time.perf_counter()
                learner.set_progress(min(1.0, state.episodes / s.episodes))
                n_updates = _updates_due(state, s, n, len(buffer))
                # uniform sampling with replacement and no buffer change in between: one draw
                # of n_updates batches is the same distribution as n_updates draws, 1/n the cost
                samples = buffer.sample(n_updates * s.batch_size).split(s.batch_size) \
                    if n_updates else ()
                learner.update(samples, state, on_nonfinite=lambda: ckpt_er.save("last.pt", state))
                t_update = time.perf_counter() - t1
                eps = learner.set_epsilon(epsilon(state.frames))
                collector.update_policy_weights_()
                state.wall_s = time.perf_counter() - t_start
                finished = state.episodes >= s.episodes
                # ---- validate, log, checkpoint
                evaluation = validate(state) if s.eval_every_frames and (
                    state.frames - state.last_eval_frames >= s.eval_every_frames
                    or finished) else None
                if evaluation is not None or finished or \
                        state.frames - state.last_log_frames >= s.log_every_frames:
                    speed = {"collect_sps": n / max(t_collect, 1e-9),
                             "update_sps": n_updates / max(t_update, 1e-9) if n_updates
                             else None, "wall_s": state.wall_s}
                    logger.log({"frames": state.frames, "episodes": state.episodes,
                                "updates": state.updates, "epsilon": eps, **learner.last,
                                **recent.metrics(), **(evaluation or {}), **speed})
                    timings.log(state.frames, **speed)
                    state.last_log_frames = state.frames
                bar.show(state, eps=f"{eps:.3f}", loss=f"{learner.last['loss']:.3g}",
                         time=f"{recent.metrics()['train_total_time_mean']:.3f}",
                         sps=f"{n / max(t_collect + t_update, 1e-9):.0f}")
                if state.frames - state.last_ckpt_frames >= s.ckpt_every_frames:
                    state.last_ckpt_frames = state.frames
                    ckpt_er.save("last.pt", state, with_buffer=s.save_buffer)
                if finished:
                    break
                if stop.requested:
                    raise _StopRequested
                t0 = time.perf_counter()
    except (_StopRequested, KeyboardInterrupt):
        path = ckpt_er.save("last.pt", state, with_buffer=s.save_buffer)
        print(f"[hrc_torchrl] stopped at frame {state.frames}; resume with resume={path}")
        raise SystemExit(130) from None
    finally:
        collector.shutdown()
        bar.close()
        timings.close()

    return _finish(cfg, s, state, learner, ckpt_er, logger, run_dir)


def _store(batch, buffer: TensorDictReplayBuffer, state: TrainState, recent: RecentEpisodes,
           budget: int) -> int:
    """Count a collected batch ``[num_envs, steps]`` (frames, finished episodes) and store its
    transitions; return the frames counted.

    Training stops at exactly ``budget`` episodes: the batch that reaches it is cut after the
    step in which the ``budget``-th episode ends (its later steps are neither stored nor
    counted), and episodes beyond the budget that end in that same step (other envs) are not
    counted (their last transitions are stored, like those of the episodes still running).
    """
    done = batch["next", "done"].squeeze(-1)  # [E, S]
    needed = budget - state.episodes
    by_step = done.sum(0).cumsum(0)  # [S] episodes finished up to each step
    if int(by_step[-1]) >= needed:
        last = int(torch.searchsorted(by_step, by_step.new_tensor(needed)))
        batch, done = batch[:, :last + 1], done[:, :last + 1].clone()
        ended = done[:, -1].nonzero().squeeze(-1)  # envs (in index order) ending at that step
        done[ended[needed - int(done[:, :-1].sum()):], -1] = False
    n = batch.numel()
    state.frames += n
    state.batches += 1
    state.episodes += int(done.sum())
    if bool(done.any()):
        recent.add(batch["next", "episode"][done])
    buffer.extend(batch.select(*BUFFER_KEYS).reshape(-1))
    return n


def _epsilon_schedule(s: TrainSettings, env) -> EpsilonSchedule:
    """ε linear in frames over :meth:`TrainSettings.eps_anneal_folders` folders (``env.T``
    decisions each); says so when the budget caps ``collector.eps_anneal_iterations``."""
    folders = s.eps_anneal_folders(env.iterations)
    if folders < s.eps_anneal_iterations:
        print(f"[hrc_torchrl] ε anneals over {folders} folders, not collector."
              f"eps_anneal_iterations={s.eps_anneal_iterations}: collector.eps_anneal_fraction="
              f"{s.eps_anneal_fraction:g} of the budget (train.episodes={s.episodes} x "
              f"{env.iterations} folders)")
    return EpsilonSchedule(s.eps_init, s.eps_end, folders * env.T)


def _finish(cfg: DictConfig, s: TrainSettings, state: TrainState, learner: Learner,
            checkpointer: Checkpointer, logger: RunLogger, run_dir: Path) -> dict[str, Any]:
    """The last checkpoints (``last.pt``, ``final.pt``, ``averaged.pt``) and the summary
    (``eval_summary.json``, W&B), which it returns."""
    checkpointer.save("last.pt", state, with_buffer=s.save_buffer)
    final_path = checkpointer.save("final.pt", state)
    if checkpointer.averaged_snapshots:
        checkpointer.save("averaged.pt", state, policy=learner.weight_average.module)
    summary = final_summary(cfg, s, state, run_dir, final_path, checkpointer.averaged_snapshots)
    write_json(run_dir / "eval_summary.json", summary)
    logger.log_summary({k: v for k, v in summary.items() if isinstance(v, (int, float))})
    logger.close()
    return summary


def _resumed(checkpointer: Checkpointer, ckpt: dict[str, Any], run_dir: Path) -> TrainState:
    """Restore a checkpoint and drop the metric rows logged after it."""
    state = checkpointer.restore(ckpt)
    RunLogger.truncate_after(run_dir / "metrics.csv", state.frames)
    RunLogger.truncate_after(run_dir / "timings.csv", state.frames)
    print(f"[hrc_torchrl] resumed from {ckpt['path']} at frame {state.frames}, "
          f"episode {state.episodes}; writing to {run_dir}")
    return state


def _updates_due(state: TrainState, s: TrainSettings, new_frames: int, stored: int) -> int:
    """Gradient steps owed for ``new_frames`` collected frames (``optim.updates_per_frame``,
    the fraction carried over), once ``collector.init_random_frames`` frames and a batch are in
    the buffer."""
    if state.frames < s.init_random_frames or stored < s.batch_size:
        return 0
    state.update_credit += s.updates_per_frame * new_frames
    n_updates = int(state.update_credit)
    state.update_credit -= n_updates
    return n_updates


@contextmanager
def _sigterm_requests_stop():
    """SIGTERM sets ``.requested``; the loop then saves ``last.pt`` and exits 130."""
    class Stop:
        requested = False

    stop = Stop()

    def handler(*_):
        stop.requested = True

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGTERM, old)


class _ProgressBar:
    """A tqdm bar over the episode budget; does nothing when off. ``setting``:
    ``train.progress_bar`` (True, False or "auto": on when ``interactive``, by default when
    stderr is a terminal)."""

    def __init__(self, total: int, done: int, setting: bool | str, interactive: bool | None):
        self.total, self._bar = total, None
        if interactive is None:
            interactive = sys.stderr.isatty()
        if setting is True or (setting == "auto" and interactive):
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=min(done, total), unit="ep",
                             dynamic_ncols=True)

    def show(self, state: TrainState, **postfix: str) -> None:
        if self._bar is not None:
            self._bar.update(min(state.episodes, self.total) - self._bar.n)
            self._bar.set_postfix(frames=state.frames, **postfix)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _header(env, resolved: dict[str, Any]) -> dict[str, Any]:
    """What every checkpoint of the run carries besides its state: format, the shape signature
    (observation size, actions, observation mode, tasks), the resolved config, and the problem
    actually trained on (the assembly as :meth:`~hrc_torchrl.problem.assembly.Assembly.to_dict`
    writes it, its identity, the scenario)."""
    return {"format": FORMAT, "obs_dim": env.obs_dim, "num_actions": env.A,
            "obs_mode": env.obs_mode, "num_tasks": env.T, "config": resolved,
            "assembly": env.assembly.to_dict(), "assembly_identity": env.assembly.identity,
            "scenario": resolved["scenario"]["name"]}


def _validator(s: TrainSettings, learner: Learner, eval_env,
               checkpointer: Checkpointer) -> validation.Validator:
    """Validation on ``train.eval_episodes`` folders drawn with ``train.eval_seed``."""
    average_from = None if s.weight_average_from is None else s.weight_average_from * s.episodes
    return validation.Validator(
        learner.actor, eval_env, validation.folder_bank(eval_env, s.eval_episodes, s.eval_seed),
        checkpointer, keep_best=s.keep_best, weight_average=learner.weight_average,
        average_from_episodes=average_from, paired_gate=s.best_gate == "paired")


def final_summary(cfg: DictConfig, s: TrainSettings, state: TrainState, run_dir: Path,
                  final_path: Path, averaged_snapshots: int = 0) -> dict[str, Any]:
    """The run's policy, greedy on ``train.final_eval_episodes`` evaluation folders
    (``train.eval_seed``): the policy ``evaluate checkpoint=<run dir>`` uses, read back from its
    file (``best.pt`` when validation kept one, else ``final.pt``); ``checkpoint`` names it."""
    best = final_path.with_name("best.pt")
    path = best if s.keep_best and best.is_file() else final_path
    actor, _ = load_policy(path, device=s.device)
    n = s.final_eval_episodes
    env = make_env_from_cfg(cfg, num_envs=n, seed=s.seed)
    stats = validation.greedy_eval(actor, env, validation.folder_bank(env, n, s.eval_seed))
    return {"scenario": cfg.scenario.name, "assembly": env.assembly.identity, "seed": s.seed,
            "run_dir": str(run_dir), "checkpoint": str(path), "final_checkpoint": str(final_path),
            "episodes_evaluated": n, "eval_seed": s.eval_seed, "obs_mode": env.obs_mode,
            "network_prior": str(OmegaConf.select(cfg, "network.prior", default="none")),
            "observes_stress_gain": "stress_gain" in env.obs_layout,
            "frames": state.frames, "train_episodes": state.episodes,
            "updates": state.updates, "wall_s": round(state.wall_s, 2),
            "best_checkpoint_frames": state.best_frames,
            "best_is_weight_average": state.best_is_average, "best_gate": s.best_gate,
            "weight_average_snapshots": averaged_snapshots,
            "best_validation_return": state.best_return
            if math.isfinite(state.best_return) else None, **stats}


def problem_overrides(overrides: list[str]) -> list[str]:
    """The command-line overrides that define the problem (the assembly, the scenario's keys,
    an operator population from the ``population`` group), which the evaluation must be given
    too: the other ones (learner, budget, logging) do not concern it. ``scenario=`` itself is
    excluded (the summary names it)."""
    keep = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        if key == "assembly" or key.startswith(("scenario.", "population@")):
            keep.append(o if " " not in o else f'"{o}"')
    return keep


def format_summary(summary: dict[str, Any], overrides: list[str] | None = None) -> str:
    """The few lines the CLI ends with: where the run is, which policy was evaluated, how it
    did, and the command that compares it with the baselines (with ``overrides``, the
    problem-defining overrides of the run: :func:`problem_overrides`)."""
    run_dir, ckpt = Path(summary["run_dir"]), Path(summary["checkpoint"])
    asm = summary["assembly"]
    which = (f"best greedy validation return, frame {summary['best_checkpoint_frames']}"
             + (", weight average" if summary["best_is_weight_average"] else "")
             if ckpt.name == "best.pt" else "the last policy")
    if (ckpt.name == "best.pt" and summary["best_checkpoint_frames"] == 0
            and summary.get("network_prior") == "makespan"):
        rule = PRIOR_RULES.get(summary.get("obs_mode"), "its rule")
        if summary.get("observes_stress_gain"):
            rule += f" with {PRIOR_REST_RULE}"
        which += (f": the untrained residual, i.e. {rule}; no trained network beat it on the "
                  "validation folders" + (" with a paired 95 % interval above 0"
                                          if summary.get("best_gate") == "paired" else ""))
    return "\n".join([
        f"run directory: {run_dir}",
        f"trained:       {summary['train_episodes']} episodes, {summary['frames']} frames, "
        f"{summary['updates']} updates in {summary['wall_s']:.0f} s; scenario "
        f"{summary['scenario']}, assembly {asm['name']} ({asm['num_tasks']} tasks, "
        f"{asm['hash']})",
        f"checkpoint:    {ckpt.relative_to(run_dir) if ckpt.is_relative_to(run_dir) else ckpt}"
        f" ({which})",
        f"greedy on {summary['episodes_evaluated']} evaluation episodes (eval_seed "
        f"{summary['eval_seed']}): total time mean {summary['eval_total_time_mean']:.3f} min, "
        f"p95 {summary['eval_total_time_p95']:.3f} min",
        f"vs the baselines: python -m hrc_torchrl.evaluate scenario={summary['scenario']} "
        + "".join(f"{o} " for o in overrides or []) + f"checkpoint={run_dir}"])


def _discard_stub(hydra_dir: Path) -> None:
    """A refused run, or a resume (it continues in the original run directory), leaves only
    Hydra's stub in its run directory: remove it, and the folders above it (below the working
    directory) that it leaves empty."""
    if not discard_stub_run_dir(hydra_dir):
        return
    cwd = Path.cwd().resolve()
    for parent in hydra_dir.resolve().parents:
        if parent == cwd or cwd not in parent.parents or any(parent.iterdir()):
            break
        parent.rmdir()


@hydra.main(config_path=str(default_conf_dir()), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hydra_cfg = HydraConfig.get()
    hydra_dir = Path(hydra_cfg.runtime.output_dir)
    if "RL_LOGGING_LEVEL" not in os.environ:
        # torchrl logs e.g. each storage's allocation at INFO, on stdout, with ANSI colour codes
        logging.getLogger("torchrl").setLevel(logging.WARNING)
    try:
        refuse_unknown_appended_keys(cfg, list(hydra_cfg.overrides.task))
        summary = train(cfg, hydra_dir, interactive=sys.stderr.isatty()
                        and hydra_cfg.mode != RunMode.MULTIRUN)
    except (ConfigError, AssemblyError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    finally:
        _discard_stub(hydra_dir)
    print(format_summary(summary, problem_overrides(list(hydra_cfg.overrides.task))))
    return summary["eval_total_time_mean"]  # the objective of Hydra sweepers (Optuna)


if __name__ == "__main__":
    main()
