"""Double DQN components (SPEC §6), built from TorchRL modules.

- :func:`make_qvalue_actor`: MLP ``observation [*, D] -> action_value [*, A]`` wrapped in a
  ``QValueActor`` built with ``action_mask_key="action_mask"``: the greedy argmax (and therefore
  DQNLoss's online argmax of the next state in Double DQN) only ranges over valid actions.
- :func:`make_exploration`: ``EGreedyModule`` on the same mask; its ε is *set* from the training
  progress by :func:`epsilon_at` (linear in frames) rather than stepped frame by frame.
- :func:`make_loss`: ``DQNLoss(double_dqn=True, delay_value=True)`` with γ from config, and a
  ``SoftUpdate`` target updater with τ.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from hrc_torchrl.assembly import ConfigError

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")


def make_qvalue_actor(obs_dim: int, action_spec_unbatched, network_cfg: Mapping[str, Any],
                      device: torch.device | str = "cpu") -> QValueActor:
    """Masked Q-value actor: reads ``observation`` and ``action_mask``, writes ``action``,
    ``action_value`` ``[*, A]`` and ``chosen_action_value``."""
    cells = list(network_cfg.get("num_cells", [32, 32]))
    act = network_cfg.get("activation", "relu")
    if act not in ACTIVATIONS:
        raise ConfigError(f"network.activation: expected one of {list(ACTIVATIONS)}, got {act!r}")
    if not cells or any(not isinstance(c, int) or c < 1 for c in cells):
        raise ConfigError(f"network.num_cells: expected a list of positive integers, got {cells!r}")
    mlp = MLP(in_features=obs_dim, out_features=action_spec_unbatched.space.n, num_cells=cells,
              activation_class=ACTIVATIONS[act], device=device)
    module = TensorDictModule(mlp, in_keys=["observation"], out_keys=["action_value"])
    return QValueActor(module, in_keys=["observation"], spec=action_spec_unbatched,
                       action_mask_key="action_mask")


def make_exploration(actor: QValueActor, action_spec_unbatched, eps_init: float,
                     device: torch.device | str = "cpu"
                     ) -> tuple[TensorDictSequential, EGreedyModule]:
    """``actor`` followed by masked ε-greedy; returns (policy, egreedy) so ε can be set."""
    egreedy = EGreedyModule(action_spec_unbatched, eps_init=eps_init, eps_end=eps_init,
                            annealing_num_steps=1, action_key="action",
                            action_mask_key="action_mask", device=device)
    return TensorDictSequential(actor, egreedy), egreedy


def epsilon_at(frames: int, eps_init: float, eps_end: float, anneal_frames: int) -> float:
    """Linear ε schedule: ``eps_init`` at frame 0 to ``eps_end`` at ``anneal_frames``, then flat."""
    if anneal_frames <= 0:
        return eps_end
    frac = min(1.0, frames / anneal_frames)
    return eps_init + frac * (eps_end - eps_init)


def make_loss(actor: QValueActor, loss_cfg: Mapping[str, Any]) -> tuple[DQNLoss, SoftUpdate]:
    fn = loss_cfg.get("loss_function", "l2")
    if fn not in LOSS_FUNCTIONS:
        raise ConfigError(f"loss.loss_function: expected one of {list(LOSS_FUNCTIONS)}, got {fn!r}")
    loss = DQNLoss(actor, loss_function=fn, delay_value=True,
                   double_dqn=bool(loss_cfg.get("double_dqn", True)))
    loss.make_value_estimator(gamma=float(loss_cfg.get("gamma", 1.0)))
    updater = SoftUpdate(loss, tau=float(loss_cfg.get("tau", 1e-3)))
    return loss, updater
