"""Double DQN components (docs/model.md §6), built from TorchRL modules.

- :func:`make_qvalue_actor`: MLP ``observation [*, D] -> action_value [*, A]`` wrapped in a
  ``QValueActor`` built with ``action_mask_key="action_mask"``: the greedy argmax (and therefore
  DQNLoss's online argmax of the next state in Double DQN) only ranges over valid actions.
  ``network.prior=makespan`` (beyond the paper) makes the network a :class:`ResidualQNet`:
  Q = the certainty-equivalent estimate of the ``dispatch`` rule + a learned MLP residual.
  ``network.dueling=true``: a :class:`DuelingQNet` (value and advantage heads) instead.
- :func:`make_ensemble_actor`: the greedy actor of several trained Q-networks (a seed
  ensemble, :class:`MeanQNet`: the mean of their Q-values), masked the same way; evaluation only.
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

from hrc_torchrl.errors import ConfigError
from hrc_torchrl.sim.makespan_estimate import rests_ahead, tie_break_rank

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
PRIORS = ("none", "makespan")
# observation layouts that carry the rule's per-task regret (``candidate_regret``), which the
# residual prior reads: ``planning`` (population means), ``adaptive`` (this operator's pace) and
# ``hedged`` (its pace and the uncertainty of it)
PRIOR_OBS_MODES = ("planning", "adaptive", "hedged")
#: the rule the untrained residual's greedy policy is, per layout (with rests, the same with the
#: anticipating rest rule: :data:`PRIOR_REST_RULE`)
PRIOR_RULES = {"planning": "dispatch", "adaptive": "dispatch_adaptive", "hedged": "dispatch_hedged"}
PRIOR_REST_RULE = "the anticipating rest rule of dispatch_rest_ahead"
LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
LOSS_IMPLS = ("fused", "torchrl")
BOOTSTRAPS = ("greedy", "rule")  # the next action of the TD target (loss.bootstrap)


class DuelingQNet(nn.Module):
    """Dueling Q-network (Wang et al., 2016): ``Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a')``.

    ``trunk`` maps ``obs [*, D]`` to features ``[*, H]`` (hidden layers, last one activated);
    ``value`` (``H -> 1``) and ``advantage`` (``H -> A``) are linear heads. The state value,
    which varies much more between states than the action values differ within one, gets its
    own output, so the advantages (what the argmax reads) need not carry it. The mean runs over
    all ``A`` actions, valid or not: it is a per-state constant, so the masked argmax and the
    TD target are the same as with the mean over valid actions only.
    """

    def __init__(self, trunk: nn.Module, width: int, num_actions: int, device=None):
        super().__init__()
        self.trunk = trunk
        self.value = nn.Linear(width, 1, device=device)
        self.advantage = nn.Linear(width, num_actions, device=device)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.trunk(obs)
        adv = self.advantage(h)
        return self.value(h) + adv - adv.mean(-1, keepdim=True)


class ResidualQNet(nn.Module):
    """``Q(s, ·) = prior(s, ·) + mlp(s)`` ``[*, A]``: a Q-network on top of the ``dispatch`` rule.

    ``prior`` is the ``dispatch`` rule as an advantage estimate, read from the
    ``obs_mode="planning"`` observation ``obs [*, D]`` (minutes)::

        prior(s, a) = -candidate_regret(s, a) + tie_break(agent(s), a)

    ``candidate_regret`` ``[*, T]`` (0 for the rest action 0) is the certainty-equivalent
    minutes an assignment adds to the estimated makespan; ``tie_break [2, A]`` (a fixed buffer,
    per deciding agent: ``eps * (2 * exclusive + own duration / longest)``) is the rule's
    tie-break, exclusive tasks first, then the longest. The argmax over valid actions is the
    ``dispatch`` choice (a test checks the actions match at every decision; without the
    tie-break, ties would go to the lowest task index instead, and the actions differ). With
    ``reward.shaping=makespan`` the shaped Q is about this advantage plus what the estimate
    misses (the operator's variance, the value of deferring a commitment, ...), which the MLP
    learns; with an unshaped reward the MLP also learns the state value (-minutes left; it is
    not put in the prior, where float32 would round the tie-break away). :func:`make_qvalue_actor`
    zeroes the MLP's output layer, so the untrained greedy policy is ``dispatch``. The prior has
    no trainable parameters: the target network shares it exactly.

    With rests (``rest``: the columns of ``stress``, ``at_boundary`` and ``stress_gain``, the
    threshold Λ* and a margin, the tie-break's scale), the prior also holds the anticipating
    rest rule (:func:`~hrc_torchrl.sim.makespan_estimate.rests_ahead`): at a folder boundary the
    rest action's prior is the largest task prior plus the margin where the rule rests, and the
    smallest minus it where it does not, so that the untrained greedy policy rests exactly
    where ``dispatch_rest_ahead`` (on the layout's expected times) does. Elsewhere action 0's
    prior stays 0.
    """

    def __init__(self, mlp: nn.Module, regret: slice, agent: slice, tie_break: torch.Tensor,
                 rest: tuple[int, int, int, float, float] | None = None):
        super().__init__()
        self.mlp = mlp
        self.regret_lo, self.regret_hi = int(regret.start), int(regret.stop)
        self.agent_lo, self.agent_hi = int(agent.start), int(agent.stop)
        self.register_buffer("tie_break", tie_break.float(), persistent=False)  # [2, A]
        self.rest = rest  # (stress col, at_boundary col, stress_gain col, threshold, margin)

    def prior(self, obs: torch.Tensor) -> torch.Tensor:
        """The rule's advantage ``[*, A]`` (minutes) from ``obs [*, D]``."""
        regret = torch.nn.functional.pad(obs[..., self.regret_lo:self.regret_hi], (1, 0))
        q = obs[..., self.agent_lo:self.agent_hi] @ self.tie_break - regret
        if self.rest is None:
            return q
        stress, boundary, gain, threshold, margin = self.rest
        rests = rests_ahead(obs[..., stress], obs[..., gain], threshold)
        tasks = q[..., 1:]
        rest_q = torch.where(rests, tasks.max(-1).values + margin, tasks.min(-1).values - margin)
        q0 = torch.where(obs[..., boundary] > 0.5, rest_q, q[..., 0])
        return torch.cat([q0.unsqueeze(-1), tasks], dim=-1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(obs) + self.prior(obs)


def _residual_on_dispatch(mlp: nn.Module, env, tie_eps: float) -> ResidualQNet:
    """``mlp`` (its output layer zeroed) as the residual on ``env``'s dispatch prior."""
    obs_mode = getattr(env, "obs_mode", None)
    if obs_mode not in PRIOR_OBS_MODES:
        raise ConfigError(f"network.prior=makespan reads the planning features: it needs "
                          f"env.obs_mode in {list(PRIOR_OBS_MODES)}, got {obs_mode!r}")
    est = env.estimate
    own = torch.stack([est.cob, est.mu]).float()  # [2, T] each agent's (expected) durations
    exclusive = (env.feasible.sum(0) == 1).float()  # [T]
    tie = tie_eps * tie_break_rank(own, exclusive)  # the rule's own tie-break
    tie = torch.nn.functional.pad(tie, (1, 0))  # [2, A]; the rest action: 0
    with torch.no_grad():  # the output layer(s) at zero: the residual starts at 0
        for last in ((mlp.value, mlp.advantage) if isinstance(mlp, DuelingQNet) else (mlp[-1],)):
            last.weight.zero_()
            last.bias.zero_()
    layout = env.obs_layout
    rest = None
    if "stress_gain" in layout:  # the stress setup's rests: the anticipating rest rule too
        rest = (layout["stress"].start, layout["at_boundary"].start, layout["stress_gain"].start,
                float(env.stress_cfg.threshold), tie_eps)
    return ResidualQNet(mlp, layout["candidate_regret"], layout["agent"], tie, rest)


class MeanQNet(nn.Module):
    """Ensemble of trained Q-networks: ``obs [*, D] -> mean_k Q_k(obs) [*, A]``.

    Averaging K independently trained estimates of the same Q reduces the part of their errors
    that differs from seed to seed (the greedy action is the argmax of the mean). Members must
    read the same observation layout and rank on one scale; :func:`~hrc_torchrl.learn.
    checkpoint.load_ensemble_policy` checks that before building one.
    """

    def __init__(self, nets: list[nn.Module]):
        super().__init__()
        if not nets:
            raise ValueError("MeanQNet needs at least one network")
        self.nets = nn.ModuleList(nets)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.stack([net(obs) for net in self.nets]).mean(0)


def make_ensemble_actor(actors: list[QValueActor], action_spec_unbatched) -> QValueActor:
    """Masked greedy actor over the mean Q of trained ``actors`` (built by
    :func:`make_qvalue_actor`); same keys as theirs (``action_value`` is the mean)."""
    return _masked_actor(MeanQNet([actor.module[0].module for actor in actors]),
                         action_spec_unbatched)


def _masked_actor(net: nn.Module, action_spec_unbatched) -> QValueActor:
    """``net`` (``observation -> action_value``) as the greedy actor whose argmax ranges over
    the valid actions only (``action_mask``)."""
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["action_value"])
    return QValueActor(module, in_keys=["observation"], spec=action_spec_unbatched,
                       action_mask_key="action_mask")


def make_qvalue_actor(obs_dim: int, action_spec_unbatched, network_cfg: Mapping[str, Any],
                      device: torch.device | str = "cpu", *, env=None) -> QValueActor:
    """Masked Q-value actor: reads ``observation`` and ``action_mask``, writes ``action``,
    ``action_value`` ``[*, A]`` and ``chosen_action_value``.

    ``network.prior=makespan`` needs ``env`` (an ``obs_mode="planning"`` env: its observation
    layout and its makespan estimate); see :class:`ResidualQNet`.
    """
    cells = list(network_cfg.get("num_cells", [32, 32]))
    act = network_cfg.get("activation", "relu")
    prior = network_cfg.get("prior", "none")
    if act not in ACTIVATIONS:
        raise ConfigError(f"network.activation: expected one of {list(ACTIVATIONS)}, got {act!r}")
    if not cells or any(not isinstance(c, int) or c < 1 for c in cells):
        raise ConfigError(f"network.num_cells: expected a list of positive integers, got {cells!r}")
    if prior not in PRIORS:
        raise ConfigError(f"network.prior: expected one of {list(PRIORS)}, got {prior!r}")
    n_actions = action_spec_unbatched.space.n
    if bool(network_cfg.get("dueling", False)):
        trunk = MLP(in_features=obs_dim, out_features=cells[-1], num_cells=cells[:-1],
                    activation_class=ACTIVATIONS[act], activate_last_layer=True, device=device)
        net = DuelingQNet(trunk, cells[-1], n_actions, device=device)
    else:
        net = MLP(in_features=obs_dim, out_features=n_actions, num_cells=cells,
                  activation_class=ACTIVATIONS[act], device=device)
    if prior == "makespan":
        net = _residual_on_dispatch(net, env, float(network_cfg.get("tie_break", 1e-5))).to(device)
    return _masked_actor(net, action_spec_unbatched)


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


class EpsilonSchedule:
    """ε at a frame count: :func:`epsilon_at` with fixed ``eps_init``, ``eps_end`` and
    ``anneal_frames``."""

    def __init__(self, eps_init: float, eps_end: float, anneal_frames: int):
        self.eps_init, self.eps_end, self.anneal_frames = eps_init, eps_end, anneal_frames

    def __call__(self, frames: int) -> float:
        return epsilon_at(frames, self.eps_init, self.eps_end, self.anneal_frames)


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
    updater). The network is the actor's module (MLP, :class:`DuelingQNet` or
    :class:`ResidualQNet`). Writes
    ``td_error`` = (Q - target)^2 ``[B, 1]`` like DQNLoss, for prioritized replay.

    ``bootstrap="rule"`` (a :class:`ResidualQNet` only) takes ``a*`` = the rule's choice at
    ``s'``, the prior's masked argmax, instead of the online argmax: the network then learns the
    rule's own Q (``Q^rule(s, a)``: take ``a``, then follow the rule), with no max over noisy
    estimates in the target, and its greedy policy is one step of policy improvement on the rule
    (the rollout policy, learnt instead of simulated). Stock ``DQNLoss`` has no such target.
    """

    def __init__(self, actor: QValueActor, *, gamma: float, loss_function: str = "l2",
                 bootstrap: str = "greedy"):
        super().__init__(actor, loss_function=loss_function, delay_value=True, double_dqn=True)
        self.make_value_estimator(gamma=gamma)
        self.gamma = float(gamma)
        net = actor.module[0].module
        if bootstrap not in BOOTSTRAPS:
            raise ConfigError(f"loss.bootstrap: expected one of {list(BOOTSTRAPS)}, got "
                              f"{bootstrap!r}")
        if bootstrap == "rule" and not isinstance(net, ResidualQNet):
            raise ConfigError("loss.bootstrap=rule bootstraps on the rule's next action: it "
                              "needs network.prior=makespan")
        self.bootstrap = bootstrap
        # the network's parameter names -> their nested keys in (target_)value_network_params
        by_ptr = {v.data_ptr(): k for k, v in
                  self.value_network_params.items(include_nested=True, leaves_only=True)}
        self._target_keys = {name: by_ptr[p.data_ptr()] for name, p in net.named_parameters()}
        self.__dict__["_net"] = net  # not a submodule: its parameters are already registered

    def forward(self, tensordict):
        obs = tensordict.get("observation")
        nxt = tensordict.get(("next", "observation"))
        B = obs.shape[0]
        q_all = self._net(torch.cat([obs, nxt]))  # [2B, A], online parameters
        action = tensordict.get("action").reshape(B, 1)  # index (Categorical action spec)
        q_sa = q_all[:B].gather(-1, action).squeeze(-1)
        with torch.no_grad():
            mask = tensordict.get(("next", "action_mask"))
            q_next = self._net.prior(nxt) if self.bootstrap == "rule" else q_all[B:].detach()
            q_next = torch.where(mask, q_next, torch.finfo(q_next.dtype).min)
            best = q_next.argmax(-1, keepdim=True)
            tp = self.target_value_network_params
            target_params = {name: tp.get(key) for name, key in self._target_keys.items()}
            q_target = torch.func.functional_call(self._net, target_params, (nxt,))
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


def check_bootstrap(bootstrap: str, *, impl: str, double_dqn: bool) -> str:
    """``loss.bootstrap`` against the loss it needs: ``rule`` is a target of the fused Double DQN
    loss only (its network check, ``network.prior=makespan``, is :class:`FusedDoubleDQNLoss`'s
    and, at start-up, :class:`~hrc_torchrl.learn.settings.TrainSettings`'). Returns it."""
    if bootstrap != "greedy" and not (impl == "fused" and double_dqn):
        raise ConfigError(f"loss.bootstrap={bootstrap!r} is a target of the fused Double DQN "
                          f"loss: it needs loss.impl=fused and loss.double_dqn=true, got "
                          f"loss.impl={impl!r}, loss.double_dqn={double_dqn!r}")
    return bootstrap


def make_loss(actor: QValueActor, loss_cfg: Mapping[str, Any]) -> tuple[DQNLoss, SoftUpdate]:
    """The loss module and its soft target updater (``loss`` config block). ``impl=fused`` applies
    to Double DQN; with ``double_dqn=false`` TorchRL's ``DQNLoss`` / ``SoftUpdate`` are used.
    ``bootstrap=rule`` (see :class:`FusedDoubleDQNLoss`) needs the fused Double DQN loss."""
    fn = loss_cfg.get("loss_function", "l2")
    if fn not in LOSS_FUNCTIONS:
        raise ConfigError(f"loss.loss_function: expected one of {list(LOSS_FUNCTIONS)}, got {fn!r}")
    impl = loss_cfg.get("impl", "fused")
    if impl not in LOSS_IMPLS:
        raise ConfigError(f"loss.impl: expected one of {list(LOSS_IMPLS)}, got {impl!r}")
    gamma, tau = float(loss_cfg.get("gamma", 1.0)), float(loss_cfg.get("tau", 1e-3))
    double = bool(loss_cfg.get("double_dqn", True))
    bootstrap = check_bootstrap(loss_cfg.get("bootstrap", "greedy"), impl=impl, double_dqn=double)
    if impl == "fused" and double:
        loss = FusedDoubleDQNLoss(actor, gamma=gamma, loss_function=fn, bootstrap=bootstrap)
        return loss, ForeachSoftUpdate(loss, tau=tau)
    loss = DQNLoss(actor, loss_function=fn, delay_value=True, double_dqn=double)
    loss.make_value_estimator(gamma=gamma)
    return loss, SoftUpdate(loss, tau=tau)
