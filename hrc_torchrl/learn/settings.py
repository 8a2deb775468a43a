"""The training run's settings, typed and validated once from the composed Hydra config.

:meth:`TrainSettings.from_cfg` is the one place the training entry point reads and checks the
``seed``, ``collector``, ``buffer``, ``network``, ``loss``, ``optim``, ``train``, ``logger``,
``checkpointing`` and ``resume`` keys (the problem keys, ``assembly``, ``scenario``, ``reward``
and ``env``, are checked by :func:`hrc_torchrl.config.problem_from_cfg`). A bad value raises
:class:`~hrc_torchrl.errors.ConfigError` naming the key, the value and what was expected, before
anything is written or allocated. Below the entry point, code reads these fields, never the
config.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from hrc_torchrl.errors import (
    ConfigError,
    check_bool,
    check_choice,
    check_int,
    check_number,
    short_repr,
)

# caps on sizes that would otherwise allocate without bound (a typo such as buffer.size=1e12)
MAX_FRAMES_PER_ITEM = 10**8
MAX_EPISODES = 10**7
LOGGER_BACKENDS = ("wandb", "csv", "none")
WANDB_MODES = ("offline", "online", "disabled")
BEST_GATES = ("auto", "mean", "paired")  # checkpointing.best_gate


@dataclass(frozen=True)
class TrainSettings:
    """What the training loop reads. Frames are env steps (one decision of one env); episodes
    are whole episodes (``scenario.iterations`` folders each); ``folders`` are iterations."""

    seed: int
    device: torch.device
    num_envs: int                       # env.num_envs parallel training episodes
    # collector: ε-greedy exploration
    frames_per_batch: int               # a multiple of num_envs
    init_random_frames: int             # frames before the first gradient update
    eps_init: float
    eps_end: float
    eps_anneal_iterations: int          # folders over which ε goes from eps_init to eps_end ...
    eps_anneal_fraction: float          # ... at most this fraction of the budget (in folders)
    # buffer
    buffer_size: int
    batch_size: int                     # <= buffer_size
    # network / loss: plain mappings for learn.dqn's builders (validated here)
    network: dict[str, Any]
    loss: dict[str, Any]
    # optim
    lr: float
    lr_end: float | None                # None: constant lr; else linear in episodes to lr_end
    max_grad_norm: float | None         # None: no clipping
    updates_per_frame: float
    # train
    episodes: int                       # the training budget
    eval_every_frames: int              # 0: no validation during training
    eval_episodes: int                  # validation folders
    eval_seed: int                      # != seed: validation folders disjoint from training
    final_eval_episodes: int
    weight_average_from: float | None   # fraction of episodes in [0, 1); None: off
    num_threads: int | None
    progress_bar: bool | str            # True, False or "auto" (only on an interactive terminal)
    # logger / checkpointing
    logger: dict[str, Any]
    log_every_frames: int
    ckpt_every_frames: int
    save_buffer: bool
    keep_best: bool
    best_gate: str                      # "mean" or "paired" (auto resolved)
    resume: str | None
    run_name: str

    @classmethod
    def from_cfg(cls, cfg: DictConfig) -> TrainSettings:
        """Validate and read every training key of ``cfg``; see the module docstring."""
        from hrc_torchrl.learn.dqn import (
            ACTIVATIONS,
            BOOTSTRAPS,
            LOSS_FUNCTIONS,
            LOSS_IMPLS,
            PRIOR_OBS_MODES,
            PRIORS,
            check_bootstrap,
        )

        def get(key: str) -> Any:
            return OmegaConf.select(cfg, key)

        def integer(key: str, lo: int, hi: int = MAX_FRAMES_PER_ITEM) -> int:
            return check_int(key, get(key), minimum=lo, maximum=hi)

        def optional(key: str, check):
            return None if get(key) is None else check(key, get(key))

        seed = integer("seed", 0, 2**63 - 1)
        lr = check_number("optim.lr", get("optim.lr"), positive=True, maximum=10.0)
        updates_per_frame = check_number("optim.updates_per_frame", get("optim.updates_per_frame"),
                                         nonneg=True, maximum=64.0)
        lr_end = optional("optim.lr_end",
                          lambda k, v: check_number(k, v, nonneg=True, maximum=10.0))
        max_grad_norm = optional("optim.max_grad_norm",
                                 lambda k, v: check_number(k, v, positive=True))
        gamma = check_number("loss.gamma", get("loss.gamma"), unit=True)
        tau = check_number("loss.tau", get("loss.tau"), positive=True, unit=True)
        double_dqn = check_bool("loss.double_dqn", get("loss.double_dqn"))
        loss_function = check_choice("loss.loss_function", get("loss.loss_function"),
                                     LOSS_FUNCTIONS)
        impl = check_choice("loss.impl", get("loss.impl"), LOSS_IMPLS)
        bootstrap = check_choice("loss.bootstrap", OmegaConf.select(cfg, "loss.bootstrap",
                                                                    default="greedy"), BOOTSTRAPS)
        cells = get("network.num_cells")
        if (not OmegaConf.is_list(cells) and not isinstance(cells, list)) or not cells or any(
                not isinstance(c, int) or isinstance(c, bool) or not 1 <= c <= 65536
                for c in cells):
            raise ConfigError(f"network.num_cells: expected a non-empty list of positive "
                              f"integers, got {short_repr(cells)}")
        activation = check_choice("network.activation", get("network.activation"), ACTIVATIONS)
        prior = check_choice("network.prior", get("network.prior"), PRIORS)
        dueling = check_bool("network.dueling", get("network.dueling"))
        if bootstrap == "rule" and prior != "makespan":
            raise ConfigError(f"loss.bootstrap=rule bootstraps on the rule's next action: it "
                              f"needs network.prior=makespan, got network.prior={prior!r}")
        check_bootstrap(bootstrap, impl=impl, double_dqn=double_dqn)
        network: dict[str, Any] = {"num_cells": list(cells), "activation": activation,
                                   "prior": prior, "dueling": dueling}
        if prior == "makespan":
            network["tie_break"] = check_number("network.tie_break", get("network.tie_break"),
                                                nonneg=True, maximum=1e-3)
            if get("env.obs_mode") not in PRIOR_OBS_MODES:
                raise ConfigError(f"network.prior=makespan reads the planning features: it needs "
                                  f"env.obs_mode in {list(PRIOR_OBS_MODES)}, got "
                                  f"{get('env.obs_mode')!r}")
        size = integer("buffer.size", 1)
        batch = integer("buffer.batch_size", 1)
        fpb = integer("collector.frames_per_batch", 1)
        init_random = integer("collector.init_random_frames", 0)
        num_envs = integer("env.num_envs", 1, 2**24)
        episodes, eval_episodes, final_eval_episodes = (
            integer(k, 1, MAX_EPISODES)
            for k in ("train.episodes", "train.eval_episodes", "train.final_eval_episodes"))
        eval_every = integer("train.eval_every_frames", 0)
        avg_from = optional("train.weight_average_from",
                            lambda k, v: check_number(k, v, nonneg=True))
        if avg_from is not None:
            if not avg_from < 1:
                raise ConfigError(f"train.weight_average_from: expected a fraction of "
                                  f"train.episodes in [0, 1), got {get('train.weight_average_from')!r}")
            if not eval_every:
                raise ConfigError("train.weight_average_from averages the weights at each "
                                  "validation: it needs train.eval_every_frames > 0, got "
                                  f"{eval_every!r}")
        anneal = integer("collector.eps_anneal_iterations", 0)
        anneal_fraction = check_number("collector.eps_anneal_fraction",
                                       get("collector.eps_anneal_fraction"), positive=True,
                                       unit=True)
        eval_seed = integer("train.eval_seed", 0, 2**63 - 1)
        eps_init, eps_end = (check_number(k, get(k), unit=True)
                             for k in ("collector.eps_init", "collector.eps_end"))
        num_threads = optional("train.num_threads",
                               lambda k, v: check_int(k, v, minimum=1, maximum=1024))
        progress_bar = get("train.progress_bar")
        if progress_bar != "auto":
            progress_bar = check_bool("train.progress_bar (true, false or auto)", progress_bar)
        backend = check_choice("logger.backend", get("logger.backend"), LOGGER_BACKENDS)
        if backend == "wandb":
            check_choice("logger.mode", get("logger.mode"), WANDB_MODES)
        log_every = integer("logger.log_every_frames", 1)
        ckpt_every = integer("checkpointing.every_frames", 1)
        save_buffer = check_bool("checkpointing.save_buffer", get("checkpointing.save_buffer"))
        keep_best = check_bool("checkpointing.keep_best", get("checkpointing.keep_best"))
        gate = OmegaConf.select(cfg, "checkpointing.best_gate", default="auto")  # older configs
        best_gate = check_choice("checkpointing.best_gate", gate, BEST_GATES)
        if best_gate == "auto":
            best_gate = "paired" if prior == "makespan" else "mean"
        resume = get("resume")
        if resume is not None and not isinstance(resume, str):
            raise ConfigError(f"resume: expected a run directory or checkpoint path, got "
                              f"{short_repr(resume)}")
        device = get("env.device")
        if not isinstance(device, str) or not (device == "cpu" or device.startswith("cuda")):
            raise ConfigError(f"env.device: expected 'cpu' or 'cuda[:N]', got "
                              f"{short_repr(device)}")
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"env.device={device!r} but CUDA is not available")
        if fpb % num_envs:
            raise ConfigError(f"collector.frames_per_batch={fpb} must be a multiple of "
                              f"env.num_envs={num_envs}")
        if batch > size:
            raise ConfigError(f"buffer.batch_size={batch} exceeds buffer.size={size}")
        if eval_seed == seed:
            raise ConfigError(f"train.eval_seed={eval_seed} equals seed={seed}; "
                              "evaluation folders must be disjoint from training")
        logger = OmegaConf.to_container(cfg.logger, resolve=True)
        return cls(
            seed=seed, device=torch.device(device), num_envs=num_envs,
            frames_per_batch=fpb, init_random_frames=init_random, eps_init=eps_init,
            eps_end=eps_end, eps_anneal_iterations=anneal,
            eps_anneal_fraction=anneal_fraction, buffer_size=size, batch_size=batch,
            network=network,
            loss={"gamma": gamma, "tau": tau, "double_dqn": double_dqn,
                  "loss_function": loss_function, "impl": impl, "bootstrap": bootstrap},
            lr=lr, lr_end=lr_end, max_grad_norm=max_grad_norm,
            updates_per_frame=updates_per_frame, episodes=episodes,
            eval_every_frames=eval_every, eval_episodes=eval_episodes, eval_seed=eval_seed,
            final_eval_episodes=final_eval_episodes, weight_average_from=avg_from,
            num_threads=num_threads, progress_bar=progress_bar, logger=logger,
            log_every_frames=log_every, ckpt_every_frames=ckpt_every, save_buffer=save_buffer,
            keep_best=keep_best, best_gate=best_gate, resume=resume or None,
            run_name=str(get("run_name")))

    def eps_anneal_folders(self, iterations: int) -> int:
        """Folders over which ε anneals: ``collector.eps_anneal_iterations``, capped at
        ``collector.eps_anneal_fraction`` of the budget (``train.episodes`` x ``iterations``
        folders per episode), so that a shortened run still ends at ``eps_end``."""
        budget = int(self.eps_anneal_fraction * self.episodes * iterations)
        return min(self.eps_anneal_iterations, budget)
