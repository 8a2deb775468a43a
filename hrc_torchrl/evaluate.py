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

The config is read once, here: :meth:`~hrc_torchrl.evaluation.settings.EvalSettings.from_cfg`
(the run settings, validated),
:func:`~hrc_torchrl.config.problem_from_cfg` (the problem) and the scheduler registry
(:mod:`hrc_torchrl.schedulers.registry`); :func:`~hrc_torchrl.evaluation.pipeline.run_evaluation` and everything below it take
those typed objects. :func:`evaluate` is the same pipeline callable without Hydra.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path

import hydra
from omegaconf import DictConfig

from hrc_torchrl.config import discard_stub_run_dir, refuse_unknown_appended_keys
from hrc_torchrl.errors import AssemblyError, ConfigError
from hrc_torchrl.evaluation.pipeline import run_evaluation
from hrc_torchrl.evaluation.policies import LoadedPolicy, check_checkpoints, load_checkpoint_policy
from hrc_torchrl.evaluation.settings import EvalSettings, eval_problem, obs_mode_overridden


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


@hydra.main(config_path="../conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """The CLI: refuse bad input (unknown appended keys, bad values, a checkpoint that does not
    fit) before anything is written, then run :func:`run_evaluation`."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    if "RL_LOGGING_LEVEL" not in os.environ:
        # torchrl logs e.g. each storage's allocation at INFO, on stdout, with ANSI colour codes
        logging.getLogger("torchrl").setLevel(logging.WARNING)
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
