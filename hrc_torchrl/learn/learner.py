"""The Double DQN learner: the masked Q-value actor, its ε-greedy exploration policy, the loss
with its soft target updater, and the optimizer (all TorchRL / torch components, built by
:mod:`hrc_torchrl.learn.dqn`), with one method per thing the loop does to them."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import torch
from torch.optim.swa_utils import AveragedModel

from hrc_torchrl.learn.dqn import make_exploration, make_loss, make_qvalue_actor
from hrc_torchrl.learn.settings import TrainSettings
from hrc_torchrl.learn.state import TrainState


class Learner:
    """``actor`` (greedy, masked), ``policy`` (actor + masked ε-greedy, what the collector
    runs), ``loss_module`` (online + target network), ``target_updater``, ``optim`` (fused
    Adam) and, with ``train.weight_average_from``, ``weight_average`` (torch's
    ``AveragedModel``: a deep copy of the actor, so building it draws no random numbers).

    ``last`` holds the latest ``loss``, ``q_mean`` (mean chosen-action value on the last
    sampled batch) and ``grad_norm`` (before clipping); NaN until the first update.
    """

    def __init__(self, s: TrainSettings, env):
        spec = env.action_spec_unbatched
        self.actor = make_qvalue_actor(env.obs_dim, spec, s.network, s.device, env=env)
        self.weight_average = None if s.weight_average_from is None else \
            AveragedModel(self.actor)
        self.policy, self._egreedy = make_exploration(self.actor, spec, s.eps_init, s.device)
        self.loss_module, self.target_updater = make_loss(self.actor, s.loss)
        self.params = list(self.loss_module.parameters())
        # fused: one kernel for the whole parameter list (CPU and CUDA); the same Adam update as
        # the for-loop implementation up to float rounding
        self.optim = torch.optim.Adam(self.params, lr=s.lr, fused=True)
        self.lr, self.lr_end, self.max_grad_norm = s.lr, s.lr_end, s.max_grad_norm
        self.last = {"loss": math.nan, "q_mean": math.nan, "grad_norm": math.nan}

    def set_epsilon(self, eps: float) -> float:
        self._egreedy.eps.fill_(eps)
        return eps

    def set_progress(self, progress: float) -> None:
        """The learning rate at ``progress`` in [0, 1] of the budget: linear from ``optim.lr``
        to ``optim.lr_end`` (constant when ``lr_end`` is None)."""
        if self.lr_end is not None:
            for group in self.optim.param_groups:
                group["lr"] = self.lr + progress * (self.lr_end - self.lr)

    def update(self, samples, state: TrainState, on_nonfinite: Callable[[], Path]) -> None:
        """One gradient step per sampled batch: loss, backward, clip, Adam step, soft target
        update; ``state.updates`` counts them. On a non-finite loss nothing is stepped:
        ``on_nonfinite()`` saves the last finite state (returns its path) and
        ``FloatingPointError`` says where."""
        sample = loss = None
        for sample in samples:
            loss = self.loss_module(sample)["loss"]
            if not torch.isfinite(loss):
                path = on_nonfinite()
                raise FloatingPointError(
                    f"non-finite loss ({float(loss.detach())}) at frame {state.frames} (update "
                    f"{state.updates}); last finite state saved to {path}")
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
            if self.max_grad_norm is not None:
                self.last["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(
                    self.params, self.max_grad_norm, foreach=True))
            self.optim.step()
            self.target_updater.step()
            state.updates += 1
        if sample is not None:
            self.last["loss"] = float(loss.detach())
            with torch.no_grad():
                q = self.actor(sample.select("observation", "action_mask"))
                self.last["q_mean"] = float(q["chosen_action_value"].mean())
