"""Entry point: Double DQN training, ``python -m hrc_torchrl.train scenario=bimodal``.

Leaves in the run directory: ``config.yaml`` (resolved config), ``metrics.csv`` (deterministic
for a seed on CPU), ``timings.csv`` (steps/s, wall time), ``checkpoints/last.pt`` (every
``checkpointing.every_frames``), ``checkpoints/final.pt`` (the last policy) and
``checkpoints/best.pt`` (highest greedy validation return, frame 0 included),
``checkpoints/averaged.pt`` (with ``train.weight_average_from``: the weight average, see below),
``eval_summary.json`` (final greedy policy on ``train.final_eval_episodes`` evaluation folders),
and ``wandb/`` (offline run).

The loop (one screen, top to bottom): set ε -> collect a batch -> store -> k gradient updates
(sample, loss, backward, clip, step, soft target update) -> log -> evaluate -> checkpoint.

Weight averaging (``train.weight_average_from``, stochastic weight averaging, Izmailov et al.
2018): from that fraction of ``train.episodes`` on, the online network's weights at every
validation are folded into a uniform running mean (a separate network of the same shape, never
trained). The mean is validated on the same folders right after the online network, logged as
``eval_avg_*`` and is a candidate for ``best.pt`` like any other snapshot.
"""

from __future__ import annotations

import csv
import json
import math
import random
import signal
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch.optim.swa_utils import AveragedModel
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from hrc_torchrl.config import make_env_from_cfg
from hrc_torchrl.errors import AssemblyError, ConfigError, check_number
from hrc_torchrl.evaluation.runner import run_to_termination
from hrc_torchrl.files import write_json
from hrc_torchrl.learn.checkpoint import (
    FORMAT,
    CheckpointError,
    atomic_torch_save,
    check_compatible,
    read_checkpoint,
    validate_resume,
)
from hrc_torchrl.learn.dqn import epsilon_at, make_exploration, make_loss, make_qvalue_actor
from hrc_torchrl.problem.assembly import default_conf_dir
from hrc_torchrl.problem.operator_models import OperatorTimeBank, sample_folders
from hrc_torchrl.run_logger import RunLogger

BUFFER_KEYS = ("observation", "action_mask", "action", ("next", "observation"),
               ("next", "action_mask"), ("next", "reward"), ("next", "done"),
               ("next", "terminated"))


MAX_FRAMES_PER_ITEM = 10**8  # caps on sizes that would otherwise allocate without bound


def validate_train_cfg(cfg: DictConfig) -> None:
    """Fail before anything is written or allocated, naming the bad key and value."""
    from hrc_torchrl.learn.dqn import ACTIVATIONS, LOSS_FUNCTIONS, LOSS_IMPLS, PRIORS

    def get(key: str) -> Any:
        return OmegaConf.select(cfg, key)

    def integer(key: str, lo: int, hi: int = MAX_FRAMES_PER_ITEM) -> int:
        v = get(key)
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise ConfigError(f"{key}: expected an integer in [{lo}, {hi}], got {v!r}")
        return v

    def boolean(key: str) -> None:
        if not isinstance(get(key), bool):
            raise ConfigError(f"{key}: expected true or false, got {get(key)!r}")

    def choice(key: str, options) -> None:
        if get(key) not in options:
            raise ConfigError(f"{key}: expected one of {list(options)}, got {get(key)!r}")

    integer("seed", 0, 2**63 - 1)
    check_number("optim.lr", get("optim.lr"), positive=True, maximum=10.0)
    check_number("optim.updates_per_frame", get("optim.updates_per_frame"), nonneg=True,
                 maximum=64.0)
    if get("optim.lr_end") is not None:
        check_number("optim.lr_end", get("optim.lr_end"), nonneg=True, maximum=10.0)
    if get("optim.max_grad_norm") is not None:
        check_number("optim.max_grad_norm", get("optim.max_grad_norm"), positive=True)
    check_number("loss.gamma", get("loss.gamma"), unit=True)
    check_number("loss.tau", get("loss.tau"), positive=True, unit=True)
    boolean("loss.double_dqn")
    choice("loss.loss_function", LOSS_FUNCTIONS)
    choice("loss.impl", LOSS_IMPLS)
    cells = get("network.num_cells")
    if (not OmegaConf.is_list(cells) and not isinstance(cells, list)) or not cells or any(
            not isinstance(c, int) or isinstance(c, bool) or not 1 <= c <= 65536 for c in cells):
        raise ConfigError(f"network.num_cells: expected a non-empty list of positive integers, "
                          f"got {cells!r}")
    choice("network.activation", ACTIVATIONS)
    choice("network.prior", PRIORS)
    boolean("network.dueling")
    if get("network.prior") == "makespan":
        check_number("network.tie_break", get("network.tie_break"), nonneg=True, maximum=1e-3)
        if get("env.obs_mode") != "planning":
            raise ConfigError(f"network.prior=makespan reads the planning features: it needs "
                              f"env.obs_mode=planning, got {get('env.obs_mode')!r}")
    size = integer("buffer.size", 1)
    batch = integer("buffer.batch_size", 1)
    fpb = integer("collector.frames_per_batch", 1)
    integer("collector.init_random_frames", 0)
    num_envs = integer("env.num_envs", 1, 2**24)
    for key in ("train.episodes", "train.eval_episodes", "train.final_eval_episodes"):
        integer(key, 1, 10**7)
    integer("train.eval_every_frames", 0)
    if get("train.weight_average_from") is not None:
        check_number("train.weight_average_from", get("train.weight_average_from"), nonneg=True)
        if not get("train.weight_average_from") < 1:
            raise ConfigError(f"train.weight_average_from: expected a fraction of train.episodes "
                              f"in [0, 1), got {get('train.weight_average_from')!r}")
        if not get("train.eval_every_frames"):
            raise ConfigError("train.weight_average_from averages the weights at each validation: "
                              "it needs train.eval_every_frames > 0, got "
                              f"{get('train.eval_every_frames')!r}")
    integer("train.eps_anneal_iterations", 0)
    integer("train.eval_seed", 0, 2**63 - 1)
    for key in ("train.eps_init", "train.eps_end"):
        check_number(key, get(key), unit=True)
    if get("train.num_threads") is not None:
        integer("train.num_threads", 1, 1024)
    boolean("train.progress_bar")
    choice("logger.backend", ("wandb", "csv", "none"))
    if get("logger.backend") == "wandb":
        choice("logger.mode", ("offline", "online", "disabled"))
    integer("logger.log_every_frames", 1)
    integer("checkpointing.every_frames", 1)
    boolean("checkpointing.save_buffer")
    boolean("checkpointing.keep_best")
    resume = get("resume")
    if resume is not None and not isinstance(resume, str):
        raise ConfigError(f"resume: expected a run directory or checkpoint path, got {resume!r}")
    device = get("env.device")
    if not isinstance(device, str) or not (device == "cpu" or device.startswith("cuda")):
        raise ConfigError(f"env.device: expected 'cpu' or 'cuda[:N]', got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"env.device={device!r} but CUDA is not available")
    if fpb % num_envs:
        raise ConfigError(f"collector.frames_per_batch={fpb} must be a multiple of "
                          f"env.num_envs={num_envs}")
    if batch > size:
        raise ConfigError(f"buffer.batch_size={batch} exceeds buffer.size={size}")
    if get("train.eval_seed") == get("seed"):
        raise ConfigError(f"train.eval_seed={get('train.eval_seed')} equals seed={get('seed')}; "
                          "evaluation folders must be disjoint from training")


def buffer_contents(buffer: TensorDictReplayBuffer):
    """The stored transitions, oldest first (only the filled part, not the whole storage), so
    that ``extend`` on an empty buffer restores the same contents and eviction order."""
    n = len(buffer)
    data = buffer.storage[:n]
    if n == buffer.storage.max_size:
        cursor = int(buffer._writer._cursor) % n
        data = torch.cat([data[cursor:], data[:cursor]]) if cursor else data
    return data.clone()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state(env) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "env": env.rng.get_state(),
            "python": random.getstate(), "numpy": np.random.get_state()}


def set_rng_state(state: dict[str, Any], env) -> None:
    torch.set_rng_state(state["torch"])
    env.rng.set_state(state["env"])
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])


def greedy_eval(actor, eval_env, times: torch.Tensor, threshold: float) -> dict[str, float]:
    """Greedy policy on fixed folders (common random numbers across evaluations)."""
    eval_env.operator_model = OperatorTimeBank(eval_env.assembly, times, device=eval_env.device)
    ep = run_to_termination(eval_env, actor)
    tt = ep["total_time"].double()
    steps = ep["num_steps"].sum().clamp(min=1).double()
    return {
        "eval_total_time_mean": float(tt.mean()),
        "eval_total_time_p95": float(torch.quantile(tt, 0.95)),
        "eval_return_mean": float(ep["episode_return"].double().mean()),
        "eval_final_stress_mean": float(ep["iteration_stress"][:, -1].double().mean()),
        # pooled over all decision steps, as in hrc_torchrl.evaluation.report
        "eval_steps_above_share": float(ep["steps_above_threshold"].sum() / steps),
        "eval_rests_mean": float(ep["num_rests"].double().mean()),
    }


class _StopRequested(Exception):
    pass


def train(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Train Double DQN as configured; return the final summary. See the module docstring."""
    validate_train_cfg(cfg)
    ckpt = None
    run_dir = Path(run_dir)
    if cfg.resume:
        ckpt = read_checkpoint(cfg.resume, prefer=("last.pt",))
        validate_resume(ckpt, cfg)
        # continue in the original run directory so metrics and checkpoints stay in one place
        ckpt_path = Path(ckpt["path"])
        run_dir = ckpt_path.parent.parent if ckpt_path.parent.name == "checkpoints" \
            else ckpt_path.parent
    if cfg.train.num_threads:
        torch.set_num_threads(int(cfg.train.num_threads))
    seed = int(cfg.seed)
    seed_everything(seed)
    device = torch.device(cfg.env.device)
    env = make_env_from_cfg(cfg, num_envs=cfg.env.num_envs, seed=seed)  # validates the problem
    if ckpt is not None:
        check_compatible(ckpt, env.obs_dim, env.A)
    # nothing is written before the whole configuration has been validated
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    for stale in ckpt_dir.glob(".*.pt.*.tmp"):  # left by a kill during a checkpoint write
        stale.unlink(missing_ok=True)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    if ckpt is None:
        (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    spec = env.action_spec_unbatched
    actor = make_qvalue_actor(env.obs_dim, spec, cfg.network, device, env=env)
    avg_from = OmegaConf.select(cfg, "train.weight_average_from")
    # the running mean of the online weights, never trained (torch's SWA container: a deep copy
    # of the actor, so building it draws no random numbers and does not change the training run)
    avg_model = None if avg_from is None else AveragedModel(actor)
    policy, egreedy = make_exploration(actor, spec, cfg.train.eps_init, device)
    loss_module, target_updater = make_loss(actor, cfg.loss)
    params = list(loss_module.parameters())
    # fused: one kernel for the whole parameter list (CPU and CUDA); the same Adam update as the
    # for-loop implementation up to float rounding
    optim = torch.optim.Adam(params, lr=float(cfg.optim.lr), fused=True)
    batch_size = int(cfg.buffer.batch_size)
    # no batch_size here: every draw names its own (n_updates batches at once, see below)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(int(cfg.buffer.size), device=device))
    eval_env = make_env_from_cfg(cfg, num_envs=cfg.train.eval_episodes, seed=seed)
    eval_times = sample_folders(eval_env.operator_model, int(cfg.train.eval_episodes),
                                eval_env.iterations, int(cfg.train.eval_seed))
    threshold = env.stress_cfg.threshold

    counters = {"frames": 0, "episodes": 0, "updates": 0, "batches": 0, "wall_s": 0.0,
                "update_credit": 0.0, "last_eval_frames": 0, "last_ckpt_frames": 0,
                "last_log_frames": 0, "best_return": -math.inf, "best_frames": None,
                "best_is_average": False}
    if ckpt is not None:
        actor.load_state_dict(ckpt["actor"])
        if avg_model is not None and ckpt.get("weight_average") is not None:
            avg_model.load_state_dict(ckpt["weight_average"])
        loss_module.load_state_dict(ckpt["loss"])
        optim.load_state_dict(ckpt["optim"])
        counters.update(ckpt["counters"])
        set_rng_state(ckpt["rng"], env)
        if ckpt.get("buffer") is not None:
            buffer.extend(ckpt["buffer"])
        RunLogger.truncate_after(run_dir / "metrics.csv", counters["frames"])
        RunLogger.truncate_after(run_dir / "timings.csv", counters["frames"])
        print(f"[hrc_torchrl] resumed from {ckpt['path']} at frame {counters['frames']}, "
              f"episode {counters['episodes']}; writing to {run_dir}")

    anneal_frames = int(cfg.train.eps_anneal_iterations) * env.T
    target_episodes = int(cfg.train.episodes)
    logger = RunLogger(run_dir, cfg.logger, resolved, str(cfg.run_name), resume=ckpt is not None)
    timings_path = run_dir / "timings.csv"
    timings_new = not (ckpt is not None and timings_path.exists())
    timings_f = open(timings_path, "w" if timings_new else "a", newline="")
    timings = csv.writer(timings_f)
    if timings_new:
        timings.writerow(["frames", "collect_sps", "update_sps", "wall_s"])

    def save(name: str, with_buffer: bool, policy_net=None) -> Path:
        """A checkpoint whose ``actor`` is ``policy_net`` (default: the online network)."""
        state = {
            "format": FORMAT, "obs_dim": env.obs_dim, "num_actions": env.A,
            "obs_mode": env.obs_mode, "num_tasks": env.T, "config": resolved,
            "actor": (policy_net or actor).state_dict(), "loss": loss_module.state_dict(),
            "weight_average": avg_model.state_dict() if averaged_snapshots() else None,
            "optim": optim.state_dict(), "counters": dict(counters), "rng": rng_state(env),
            "buffer": buffer_contents(buffer) if with_buffer and len(buffer) else None,
        }
        path = ckpt_dir / name
        atomic_torch_save(state, path)
        return path

    collector = Collector(env, policy, frames_per_batch=int(cfg.collector.frames_per_batch),
                          total_frames=-1, device=device,
                          auto_register_policy_transforms=False)
    bar = None
    if cfg.train.progress_bar:
        from tqdm.auto import tqdm
        bar = tqdm(total=target_episodes, initial=min(counters["episodes"], target_episodes),
                   unit="ep", dynamic_ncols=True)

    stop = {"flag": False}
    old_handler = signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    recent_tt: list[float] = []
    recent_ret: list[float] = []
    recent_above: list[float] = []
    loss_val = q_mean = grad_norm = math.nan
    t_start = time.perf_counter() - counters["wall_s"]
    upf = float(cfg.optim.updates_per_frame)
    max_norm = cfg.optim.max_grad_norm
    lr0, lr_end = float(cfg.optim.lr), OmegaConf.select(cfg, "optim.lr_end")

    def validate() -> dict[str, float]:
        """Greedy evaluation on the validation folders; best.pt if it is the best so far. Model
        selection uses these folders (train.eval_seed), never hrc_torchrl.evaluate's test folders."""
        result = greedy_eval(actor, eval_env, eval_times, threshold)
        counters["last_eval_frames"] = counters["frames"]
        keep_if_best(result, None)
        if avg_model is not None and counters["frames"] > 0 and \
                counters["episodes"] >= float(avg_from) * target_episodes:
            avg_model.update_parameters(actor)  # avg <- avg + (w - avg) / (n + 1)
            avg_result = greedy_eval(avg_model.module, eval_env, eval_times, threshold)
            keep_if_best(avg_result, avg_model.module)
            result.update({f"eval_avg_{k[len('eval_'):]}": v for k, v in avg_result.items()})
        return result

    def keep_if_best(result: dict[str, float], policy_net) -> None:
        if cfg.checkpointing.keep_best and result["eval_return_mean"] > counters["best_return"]:
            counters["best_return"] = result["eval_return_mean"]
            counters["best_frames"] = counters["frames"]
            counters["best_is_average"] = policy_net is not None
            save("best.pt", with_buffer=False, policy_net=policy_net)

    def averaged_snapshots() -> int:
        return 0 if avg_model is None else int(avg_model.n_averaged)

    if ckpt is None and cfg.train.eval_every_frames:
        # the initial policy is a candidate too (with network.prior it is the dispatch rule)
        logger.log({"frames": 0, "episodes": 0, "updates": 0,
                    "epsilon": float(cfg.train.eps_init), **validate()})
    try:
        egreedy.eps.fill_(epsilon_at(counters["frames"], cfg.train.eps_init, cfg.train.eps_end,
                                     anneal_frames))
        t0 = time.perf_counter()
        # a resumed run that had already reached its target goes straight to the final save
        batches = collector if counters["episodes"] < target_episodes else ()
        for batch in batches:
            # ---- collect & store
            t_collect = time.perf_counter() - t0
            n = batch.numel()
            counters["frames"] += n
            counters["batches"] += 1
            done = batch["next", "done"].squeeze(-1)
            counters["episodes"] += int(done.sum())
            if bool(done.any()):
                ep = batch["next", "episode"][done]
                recent_tt = (recent_tt + ep["total_time"].tolist())[-200:]
                recent_ret = (recent_ret + ep["episode_return"].tolist())[-200:]
                share = float(ep["steps_above_threshold"].sum() / ep["num_steps"].sum().clamp(min=1))
                recent_above = (recent_above + [share])[-200:]
            buffer.extend(batch.select(*BUFFER_KEYS).reshape(-1))

            # ---- gradient updates
            t1 = time.perf_counter()
            if lr_end is not None:  # linear in training progress (episodes), resume-exact
                frac = min(1.0, counters["episodes"] / target_episodes)
                for group in optim.param_groups:
                    group["lr"] = lr0 + frac * (float(lr_end) - lr0)
            n_updates = 0
            if counters["frames"] >= cfg.collector.init_random_frames and \
                    len(buffer) >= batch_size:
                counters["update_credit"] += upf * n
                n_updates = int(counters["update_credit"])
                counters["update_credit"] -= n_updates
            # uniform sampling with replacement and no buffer change in between: one draw of
            # n_updates batches is the same distribution as n_updates draws, at 1/n the overhead
            samples = buffer.sample(n_updates * batch_size).split(batch_size) if n_updates else ()
            for sample in samples:
                loss_td = loss_module(sample)
                loss = loss_td["loss"]
                if not torch.isfinite(loss):
                    path = save("last.pt", with_buffer=False)
                    raise FloatingPointError(
                        f"non-finite loss ({float(loss.detach())}) at frame {counters['frames']} (update "
                        f"{counters['updates']}); last finite state saved to {path}")
                optim.zero_grad(set_to_none=True)
                loss.backward()
                if max_norm is not None:
                    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, float(max_norm),
                                                                     foreach=True))
                optim.step()
                target_updater.step()
                counters["updates"] += 1
            if n_updates:
                loss_val = float(loss.detach())
                with torch.no_grad():
                    q = actor(sample.select("observation", "action_mask"))
                    q_mean = float(q["chosen_action_value"].mean())
            t_update = time.perf_counter() - t1
            eps = epsilon_at(counters["frames"], cfg.train.eps_init, cfg.train.eps_end,
                             anneal_frames)
            egreedy.eps.fill_(eps)
            collector.update_policy_weights_()
            counters["wall_s"] = time.perf_counter() - t_start
            finished = counters["episodes"] >= target_episodes

            # ---- evaluate, log, checkpoint
            evaluated = False
            if cfg.train.eval_every_frames and (
                    counters["frames"] - counters["last_eval_frames"] >= cfg.train.eval_every_frames
                    or finished):
                last_eval = validate()
                evaluated = True
            log_due = counters["frames"] - counters["last_log_frames"] >= \
                cfg.logger.log_every_frames
            if log_due or finished or evaluated:
                row = {"frames": counters["frames"], "episodes": counters["episodes"],
                       "updates": counters["updates"], "epsilon": eps, "loss": loss_val,
                       "q_mean": q_mean, "grad_norm": grad_norm,
                       "train_total_time_mean": _mean(recent_tt),
                       "train_return_mean": _mean(recent_ret),
                       "train_stress_above_share": _mean(recent_above)}
                if evaluated:
                    row.update(last_eval)
                speed = {"collect_sps": n / max(t_collect, 1e-9),
                         "update_sps": n_updates / max(t_update, 1e-9) if n_updates else None,
                         "wall_s": counters["wall_s"]}
                logger.log({**row, **speed})
                timings.writerow([counters["frames"], f"{speed['collect_sps']:.1f}",
                                  f"{speed['update_sps']:.1f}" if speed["update_sps"] else "",
                                  f"{counters['wall_s']:.2f}"])
                timings_f.flush()
                counters["last_log_frames"] = counters["frames"]
            if bar is not None:
                bar.update(min(counters["episodes"], target_episodes) - bar.n)
                bar.set_postfix(frames=counters["frames"], eps=f"{eps:.3f}",
                                loss=f"{loss_val:.3g}", time=f"{_mean(recent_tt):.3f}",
                                sps=f"{n / max(t_collect + t_update, 1e-9):.0f}")
            if counters["frames"] - counters["last_ckpt_frames"] >= cfg.checkpointing.every_frames:
                counters["last_ckpt_frames"] = counters["frames"]
                save("last.pt", with_buffer=bool(cfg.checkpointing.save_buffer))
            if finished:
                break
            if stop["flag"]:
                raise _StopRequested
            t0 = time.perf_counter()
    except (_StopRequested, KeyboardInterrupt):
        path = save("last.pt", with_buffer=bool(cfg.checkpointing.save_buffer))
        print(f"[hrc_torchrl] stopped at frame {counters['frames']}; resume with resume={path}")
        raise SystemExit(130) from None
    finally:
        signal.signal(signal.SIGTERM, old_handler)
        collector.shutdown()
        if bar is not None:
            bar.close()
        timings_f.close()

    save("last.pt", with_buffer=bool(cfg.checkpointing.save_buffer))
    final_path = save("final.pt", with_buffer=False)
    if averaged_snapshots():
        save("averaged.pt", with_buffer=False, policy_net=avg_model.module)
    summary = final_summary(actor, cfg, counters, final_path, averaged_snapshots())
    write_json(run_dir / "eval_summary.json", summary)
    logger.log_summary({k: v for k, v in summary.items() if isinstance(v, (int, float))})
    logger.close()
    return summary


def final_summary(actor, cfg: DictConfig, counters: dict, final_path: Path,
                  averaged_snapshots: int = 0) -> dict[str, Any]:
    """Greedy final policy on ``train.final_eval_episodes`` evaluation folders."""
    n = int(cfg.train.final_eval_episodes)
    env = make_env_from_cfg(cfg, num_envs=n, seed=int(cfg.seed))
    times = sample_folders(env.operator_model, n, env.iterations, int(cfg.train.eval_seed))
    stats = greedy_eval(actor, env, times, env.stress_cfg.threshold)
    return {"scenario": cfg.scenario.name, "seed": int(cfg.seed), "episodes_evaluated": n,
            "eval_seed": int(cfg.train.eval_seed), "checkpoint": str(final_path),
            "frames": counters["frames"], "train_episodes": counters["episodes"],
            "updates": counters["updates"], "wall_s": round(counters["wall_s"], 2),
            "best_checkpoint_frames": counters["best_frames"],
            "best_is_weight_average": counters["best_is_average"],
            "weight_average_snapshots": averaged_snapshots,
            "best_validation_return": counters["best_return"]
            if math.isfinite(counters["best_return"]) else None, **stats}


def _mean(xs: list[float]) -> float:
    return float(np.mean(xs)) if xs else math.nan


@hydra.main(config_path=str(default_conf_dir()), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    try:
        summary = train(cfg, HydraConfig.get().runtime.output_dir)
    except (ConfigError, AssemblyError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(summary, indent=2))
    return summary["eval_total_time_mean"]  # the objective of Hydra sweepers (Optuna)


if __name__ == "__main__":
    main()
