"""Double DQN components (SPEC §6), built from TorchRL modules.

- :func:`make_qvalue_actor`: MLP ``observation [*, D] -> action_value [*, A]`` wrapped in a
  ``QValueActor`` built with ``action_mask_key="action_mask"``: the greedy argmax (and therefore
  DQNLoss's online argmax of the next state in Double DQN) only ranges over valid actions.
- :func:`make_exploration`: ``EGreedyModule`` on the same mask; its ε is *set* from the training
  progress by :func:`epsilon_at` (linear in frames) rather than stepped frame by frame.
- :func:`make_loss`: ``DQNLoss(double_dqn=True, delay_value=True)`` with γ from config, and a
  ``SoftUpdate`` target updater with τ. ``loss.impl=fused`` (default) builds
  :class:`FusedDoubleDQNLoss` and :class:`ForeachSoftUpdate`: the same parameters, targets and
  state dicts as TorchRL's classes (a test checks loss and gradients against ``DQNLoss``), with
  the per-update TensorDict overhead removed (two MLP calls instead of three parameter swaps,
  ``step_mdp`` and the value estimator; one ``_foreach_lerp_`` for the target update).
  ``loss.impl=torchrl`` uses ``DQNLoss`` / ``SoftUpdate`` unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate
from torchrl.objectives.utils import distance_loss

from hrc_torchrl.assembly import ConfigError

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
LOSS_IMPLS = ("fused", "torchrl")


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


class FusedDoubleDQNLoss(DQNLoss):
    """``DQNLoss(double_dqn=True, delay_value=True)`` for a :func:`make_qvalue_actor` actor, with a
    lean ``forward`` (the TD(0) target of TorchRL's default value estimator).

    For a batch ``[B]`` of ``observation [B, D]``, ``action [B]`` (index), ``next.observation``,
    ``next.action_mask [B, A]``, ``next.reward [B, 1]``, ``next.terminated [B, 1]``::

        a*     = argmax over valid a' of Q_online(s', a')      (mask: next.action_mask)
        target = r + γ (1 - terminated) Q_target(s', a*)       (no gradient)
        loss   = mean distance(Q_online(s, a), target)         (``loss_function``)

    The online net is evaluated once on ``cat(s, s')`` (``[2B, D]``); the target net's parameters
    are the loss module's ``target_value_network_params`` (updated in place by the target
    updater). Writes ``td_error`` = (Q - target)^2 ``[B, 1]`` like DQNLoss, for prioritized replay.
    """

    def __init__(self, actor: QValueActor, *, gamma: float, loss_function: str = "l2"):
        super().__init__(actor, loss_function=loss_function, delay_value=True, double_dqn=True)
        self.make_value_estimator(gamma=gamma)
        self.gamma = float(gamma)
        mlp = actor.module[0].module
        # the MLP's parameter names -> their nested keys in (target_)value_network_params
        by_ptr = {v.data_ptr(): k for k, v in
                  self.value_network_params.items(include_nested=True, leaves_only=True)}
        self._target_keys = {name: by_ptr[p.data_ptr()] for name, p in mlp.named_parameters()}
        self.__dict__["_mlp"] = mlp  # not a submodule: its parameters are already registered

    def forward(self, tensordict):
        obs = tensordict.get("observation")
        nxt = tensordict.get(("next", "observation"))
        B = obs.shape[0]
        q_all = self._mlp(torch.cat([obs, nxt]))  # [2B, A], online parameters
        action = tensordict.get("action").reshape(B, 1)  # index (Categorical action spec)
        q_sa = q_all[:B].gather(-1, action).squeeze(-1)
        with torch.no_grad():
            mask = tensordict.get(("next", "action_mask"))
            q_next = q_all[B:].detach()
            q_next = torch.where(mask, q_next, torch.finfo(q_next.dtype).min)
            best = q_next.argmax(-1, keepdim=True)
            tp = self.target_value_network_params
            target_params = {name: tp.get(key) for name, key in self._target_keys.items()}
            q_target = torch.func.functional_call(self._mlp, target_params, (nxt,))
            next_v = q_target.gather(-1, best).squeeze(-1)
            reward = tensordict.get(("next", "reward")).reshape(B)
            live = ~tensordict.get(("next", "terminated")).reshape(B)
            target = reward + self.gamma * live.to(next_v.dtype) * next_v
            tensordict.set(self.tensor_keys.priority, (q_sa.detach() - target).pow(2).unsqueeze(-1))
        loss = distance_loss(q_sa, target, self.loss_function).mean()
        return TensorDict(loss=loss)


class ForeachSoftUpdate(SoftUpdate):
    """``SoftUpdate`` (target <- (1 - τ) target + τ source) as one ``torch._foreach_lerp_`` over
    the parameter lists instead of a per-parameter TensorDict loop; same state dict."""

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError("ForeachSoftUpdate must be initialized (init_()) before step()")
        pairs = self.__dict__.get("_foreach_pairs")
        if pairs is None:
            src, tgt = [], []
            for key, p in self._sources.items(include_nested=True, leaves_only=True):
                key = key if isinstance(key, tuple) else (key,)
                src.append(p.data)
                tgt.append(self._targets.get(("target_" + key[0], *key[1:])).data)
            pairs = self.__dict__["_foreach_pairs"] = (src, tgt)
        torch._foreach_lerp_(pairs[1], pairs[0], 1.0 - self.eps)


def make_loss(actor: QValueActor, loss_cfg: Mapping[str, Any]) -> tuple[DQNLoss, SoftUpdate]:
    """The loss module and its soft target updater (``loss`` config block). ``impl=fused`` applies
    to Double DQN; with ``double_dqn=false`` TorchRL's ``DQNLoss`` / ``SoftUpdate`` are used."""
    fn = loss_cfg.get("loss_function", "l2")
    if fn not in LOSS_FUNCTIONS:
        raise ConfigError(f"loss.loss_function: expected one of {list(LOSS_FUNCTIONS)}, got {fn!r}")
    impl = loss_cfg.get("impl", "fused")
    if impl not in LOSS_IMPLS:
        raise ConfigError(f"loss.impl: expected one of {list(LOSS_IMPLS)}, got {impl!r}")
    gamma, tau = float(loss_cfg.get("gamma", 1.0)), float(loss_cfg.get("tau", 1e-3))
    double = bool(loss_cfg.get("double_dqn", True))
    if impl == "fused" and double:
        loss = FusedDoubleDQNLoss(actor, gamma=gamma, loss_function=fn)
        return loss, ForeachSoftUpdate(loss, tau=tau)
    loss = DQNLoss(actor, loss_function=fn, delay_value=True, double_dqn=double)
    loss.make_value_estimator(gamma=gamma)
    return loss, SoftUpdate(loss, tau=tau)
