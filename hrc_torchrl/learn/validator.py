"""Greedy validation during training, the weight average, and the final evaluation.

Validation runs the greedy policy (no exploration) on a fixed bank of folders drawn once with
``train.eval_seed`` (:func:`~hrc_torchrl.problem.operator_models.sample_folders`), so every
validation of a run sees the same operator times (common random numbers) and model selection
(``best.pt``) never sees ``hrc_torchrl.evaluate``'s test folders. Episodes run through the
evaluation runner (:func:`~hrc_torchrl.sim.episodes.run_to_termination`).

Weight averaging (``train.weight_average_from``, stochastic weight averaging, Izmailov et al.
2018): from that fraction of ``train.episodes`` on, the online network's weights at every
validation are folded into a uniform running mean (torch's ``AveragedModel``: a deep copy of the
actor, never trained). The mean is validated on the same folders right after the online network,
logged as ``eval_avg_*`` and is a candidate for ``best.pt`` like any other snapshot.
"""

from __future__ import annotations

import torch
from torch.optim.swa_utils import AveragedModel

from hrc_torchrl.learn.checkpointer import Checkpointer
from hrc_torchrl.learn.state import TrainState
from hrc_torchrl.problem.operator_models import OperatorTimeBank, sample_folders
from hrc_torchrl.sim.episodes import run_to_termination

AVERAGE_PREFIX = "eval_avg_"


def greedy_episodes(actor, eval_env, times: torch.Tensor):
    """The greedy ``actor`` on the folders ``times`` ``[N, iterations, T]`` (minutes), one
    episode each on ``eval_env`` (``N`` parallel envs): the episodes' statistics ``[N]``
    (:func:`~hrc_torchrl.sim.episodes.run_to_termination`)."""
    eval_env.operator_model = OperatorTimeBank(eval_env.assembly, times, device=eval_env.device)
    return run_to_termination(eval_env, actor)


def greedy_eval(actor, eval_env, times: torch.Tensor) -> dict[str, float]:
    """:func:`greedy_episodes` summarised: means over the N episodes, p95 of the total time
    (minutes), the share of decision steps above the stress threshold."""
    return episode_metrics(greedy_episodes(actor, eval_env, times))


def episode_metrics(ep) -> dict[str, float]:
    """The ``eval_*`` metrics of the episodes' statistics ``ep [N]``."""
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


def folder_bank(env, episodes: int, seed: int) -> torch.Tensor:
    """``[episodes, iterations, T]`` operator times of ``env``'s scenario, drawn with ``seed``."""
    return sample_folders(env.operator_model, episodes, env.iterations, seed)


class Validator:
    """Validates the online ``actor`` (and the weight average, once it is due) on ``eval_env``'s
    folder bank; keeps ``best.pt`` through ``checkpointer`` when ``keep_best``.

    ``average_from_episodes``: the episode count from which the weight average folds in the
    online weights (None: no averaging). ``paired_gate``: ``best.pt`` keeps the first
    validation's network unless a later one beats it with a paired 95 % interval above 0 on
    the same folders (``checkpointing.best_gate=paired``;
    :meth:`~hrc_torchrl.learn.checkpointer.Checkpointer.keep_if_best`).
    """

    def __init__(self, actor, eval_env, times: torch.Tensor, checkpointer: Checkpointer, *,
                 keep_best: bool, weight_average: AveragedModel | None = None,
                 average_from_episodes: float | None = None, paired_gate: bool = False):
        self.actor, self.env, self.times = actor, eval_env, times
        self.checkpointer, self.keep_best = checkpointer, keep_best
        self.weight_average, self.average_from = weight_average, average_from_episodes
        self.paired_gate = bool(paired_gate)

    def __call__(self, state: TrainState) -> dict[str, float]:
        """One validation at ``state.frames``: the ``eval_*`` metrics (and ``eval_avg_*`` when
        the weight average was updated and validated)."""
        ep = greedy_episodes(self.actor, self.env, self.times)
        result = episode_metrics(ep)
        state.last_eval_frames = state.frames
        if self.keep_best:
            self.checkpointer.keep_if_best(result, state, returns=self._returns(ep))
        if self.weight_average is not None and state.frames > 0 and \
                state.episodes >= self.average_from:
            self.weight_average.update_parameters(self.actor)  # avg <- avg + (w - avg) / (n + 1)
            avg_ep = greedy_episodes(self.weight_average.module, self.env, self.times)
            averaged = episode_metrics(avg_ep)
            if self.keep_best:
                self.checkpointer.keep_if_best(averaged, state, self.weight_average.module,
                                               returns=self._returns(avg_ep))
            result.update({AVERAGE_PREFIX + k[len("eval_"):]: v for k, v in averaged.items()})
        return result

    def _returns(self, ep) -> torch.Tensor | None:
        """The per-folder returns ``[N]`` for the paired gate (None without it)."""
        return ep["episode_return"] if self.paired_gate else None
