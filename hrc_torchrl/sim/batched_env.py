"""The simulator: :class:`HRCSchedulingEnv`, a batched, event-driven TorchRL ``EnvBase``.

It owns the dynamics of docs/model.md §3–§5 and nothing else: the assembly is data
(:mod:`hrc_torchrl.problem.assembly`), the operator's durations come from a sampler it is given
(:mod:`hrc_torchrl.problem.operator_models`), the reward and stress settings are validated config objects
(:mod:`hrc_torchrl.problem.settings`). All ``num_envs`` episodes step at once in torch; the only Python
loop on the hot path is over simulation *events* (at most a few per step), never over episodes.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from hrc_torchrl.errors import ConfigError
from hrc_torchrl.problem.assembly import AGENT_NAMES, COBOT, OPERATOR
from hrc_torchrl.problem.pace import PaceEstimate
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.problem.settings import ADAPTIVE_OBS_MODES
from hrc_torchrl.sim import rules
from hrc_torchrl.sim.makespan_estimate import MakespanPotential, PerEnvMakespanPotential

_INF = math.inf


def _as_f32(b: torch.Tensor) -> torch.Tensor:
    """0/1 float32 of a bool tensor. Through uint8: bool -> float32 is not vectorised on CPU,
    uint8 -> float32 is (about 5x faster at [4096, 20] on the 2-core CI machine)."""
    return b.view(torch.uint8).to(torch.float32)


def uniform_valid(mask: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The ``floor(u * count)``-th valid action of each row: uniform over the valid entries of a
    bool mask ``[*B, A]`` for ``u ~ U[0, 1)`` ``[*B]``. Every row needs one valid entry. One draw
    per row and a running count (about 3x cheaper on CPU than an argmax over ``[N, A]`` noise)."""
    dtype = torch.int16 if mask.shape[-1] < 2**15 else torch.int32
    count = mask.view(torch.uint8).cumsum(-1, dtype=dtype)  # [*B, A] valid entries so far
    total = count[..., -1]
    k = torch.minimum((u * total).to(dtype), total - 1)  # float rounding can reach u * total
    return (count <= k.unsqueeze(-1)).view(torch.uint8).sum(-1, dtype=torch.int64)


class HRCSchedulingEnv(EnvBase):
    """Two agents (cobot, operator) assemble ``iterations`` folders; the policy assigns tasks.

    Built from a :class:`~hrc_torchrl.problem.problem.Problem` (assembly, operator time model,
    ``iterations``, stress, reward, ``obs_mode``; :func:`hrc_torchrl.config.problem_from_cfg`
    builds it from the configs) and the batch: ``num_envs``, ``seed``, ``device``,
    ``log_schedule`` (keep a per-env schedule, :meth:`schedule`).
    Let ``T`` = number of tasks, ``Tc``/``To`` = tasks the cobot/operator may do, ``I`` =
    iterations per episode, ``N`` = ``num_envs``. All times are in **minutes**.

    Decision process: the clock jumps from event to event. A decision is needed whenever an agent
    is idle (and not waiting) and a task it may do is available (not done, not in progress,
    predecessors done); if both are idle, the cobot is decided for first. An iteration ends when
    its last task completes (barrier); in the stress setup the policy may then rest (action 0)
    before the next iteration. With ``problem.waiting`` the policy may also let the agent wait
    (action 0 inside an iteration, see Action).

    Observation (``"observation"``, float32, ``[N, D]``), ``obs_mode="paper"`` (docs/model.md Table I),
    concatenated in this order (slices in :attr:`obs_layout`):

    ============== ======== ============================================================
    field          width    meaning
    ============== ======== ============================================================
    cobot_done     Tc       1 if the cobot has completed that task in this iteration
    operator_done  To       1 if the operator has completed that task in this iteration
    cobot_busy     Tc + 1   one-hot of the cobot's task in progress (last = none)
    operator_busy  To + 1   one-hot of the operator's task in progress (last = none)
    cobot_times    Tc       the cobot's (fixed) task times, minutes
    stress         1        Λ ∈ [0, 1]
    agent          2        one-hot of the agent being decided for (cobot, operator)
    ============== ======== ============================================================

    ``obs_mode="extended"`` appends: elapsed minutes of each agent's task in progress (2), minutes
    since the iteration started (1; at a boundary: minutes rested since the previous folder ended),
    iteration index / I (1), 1 at an iteration boundary (1). With the wait action this is what a
    policy needs to know why waiting pays: the other agent's expected remaining minutes are its
    task's expected duration (a constant per task) minus its elapsed minutes, a linear function
    of the busy one-hot and the elapsed field, so no field is added (docs/waiting.md).
    ``obs_mode="planning"`` (beyond the paper) appends to ``extended``: ``candidate_regret`` (T):
    for each valid task j, the certainty-equivalent minutes left after assigning j to the agent
    being decided for, minus those left now (0 where j is not valid), and ``minutes_left`` (1):
    the estimate now (:class:`~hrc_torchrl.sim.makespan_estimate.MakespanPotential`). They are computed from
    state a controller has plus the operator's *expected* durations, never the sampled ones.
    ``obs_mode="adaptive"`` (docs/populations.md §4) computes those planning fields on *this*
    operator's expected durations, from an online estimate of its pace
    (:class:`~hrc_torchrl.problem.pace.PaceEstimate`, prior ``problem.pace_prior``, updated at
    every operator completion with the clock minus the task's start, carried across the folders
    of an episode), and appends ``pace`` (2: posterior mean and sd of the log pace of the
    current folder; 0 = the population's average operator) and ``pace_count`` (1: completions
    observed / To); the folder index is ``iteration_index``. ``obs_mode="hedged"``: the same
    layout, its planning fields on the *hedged* estimate (the expected makespan under the pace
    estimate's predictive uncertainty,
    :class:`~hrc_torchrl.sim.makespan_estimate.PerEnvMakespanPotential`).
    With rests (the stress setup's rest model) these three layouts end with ``stress_gain`` (1):
    the next folder's expected stress gain, λ × the operator's load in the best split of a fresh
    folder on the layout's expected times (+ the cobot's work with ``source="both"``), what the
    anticipating rest rule adds to Λ
    (:meth:`~hrc_torchrl.sim.makespan_estimate.MakespanPotential.stress_gain`).
    The operator's sampled durations are not part of the observation. Note that with stress
    enabled Λ jumps by λΔ when an operator task is assigned (docs/model.md §4, eq. 1), so Δ can be read
    off the stress field, and ``reward=task_duration`` reveals Δ in the reward.

    Other outputs: ``"action_mask"`` bool ``[N, T+1]`` (valid actions; at a terminal state only
    action 0 is set: a placeholder no-op that leaves the env frozen with reward 0, so a batch whose
    episodes end at different steps can be stepped to the end; any other action there raises), ``"agent"`` int64 ``[N]``,
    and ``"episode"`` with running episode statistics (final at termination): ``total_time``
    ``[N]`` (minutes, rests included), ``iteration_times`` ``[N, I]`` (first assignment to last
    completion of each iteration), ``iteration_stress`` ``[N, I]`` (Λ when each iteration ended),
    ``num_rests``, ``num_steps``, ``steps_above_threshold`` ``[N]`` (decision steps, task or rest,
    after which Λ ≥ Λ*), ``episode_return`` ``[N]`` (sum of rewards so far).

    Action: ``Categorical(T+1)`` int64 ``[N]``; ``k >= 1`` = task index ``k-1`` for the agent
    being decided for; 0 = *idle*, whose meaning depends on the state:

    - at an iteration boundary, **rest** (valid only with the stress setup's rest model, at most
      ``max_consecutive_rests`` in a row): the clock advances ``rest_minutes``, Λ recovers;
    - inside an iteration, **wait** (valid only with ``problem.waiting``, docs/waiting.md): the
      agent being decided for stays idle until the next completion of a task. It is valid only
      when that completion is bound to come: the other agent is busy, or it is idle with a task
      it may start now (it is then decided for at the same instant, and cannot wait itself since
      nobody is busy, so it starts one). Hence waiting never deadlocks. A wait is not a decision
      step (``num_steps``) and is not logged; its reward is that of the minutes it lets pass.
      Without ``problem.waiting`` (the paper's MDP) action 0 is masked inside an iteration.

    A forbidden action raises ``ValueError`` and leaves the state unchanged.

    Reward ``[N, 1]`` (γ = 1): see :class:`~hrc_torchrl.problem.settings.RewardConfig` (the rules:
    :mod:`hrc_torchrl.sim.rules`, shared with the Gymnasium env). With ``elapsed``
    the undiscounted return is exactly ``-total_time``. With ``reward.shaping="makespan"`` every
    reward also gets Φ(s') - Φ(s), Φ = -minutes_left, so the return is
    ``-total_time + minutes_left(s_0)``. The estimate (shaping, planning observation) is built on
    ``problem.expected_means`` (the operator's expected durations ``[T]``; None: the operator
    model's nominal means; ``problem_from_cfg`` sets the scenario model's true expectation).

    Termination: ``terminated = done = True`` when the last task of the last iteration completes;
    ``truncated`` is always False.

    State: :attr:`state`, one locked ``TensorDict`` ``[N]`` holding every per-env quantity of the
    simulation (entries are updated in place, never replaced, so an index of it is a state and
    ``env.state.update_(other.state[index])`` makes env ``i`` a copy of env ``index[i]`` of
    ``other``, as the look-ahead scheduler does). What a controller may know:

    ================== ============ ===== ===================================================
    entry              shape        dtype meaning
    ================== ============ ===== ===================================================
    clock              [N]          f32   minutes since the episode started (rests included)
    iter_index         [N]          i64   current iteration (at a boundary: the next one)
    iter_start         [N]          f32   clock at the iteration's first assignment, minutes
    done_by            [N, 2, T]    bool  task completed by (cobot, operator) this iteration
    done               [N, T]       bool  task completed this iteration (= done_by.any(1))
    in_progress        [N, T]       bool  task being worked on
    busy               [N, 2]       i64   task index each agent works on (-1: idle)
    busy_start         [N, 2]       f32   clock at which that task started, minutes
    waiting            [N, 2]       bool  agent waits for the next completion (action 0)
    agent              [N]          i64   agent being decided for (0 cobot, 1 operator)
    at_boundary        [N]          bool  between two iterations (rest allowed)
    terminated         [N]          bool  the episode has ended
    stress             [N]          f32   Λ ∈ [0, 1]
    consecutive_rests  [N]          i64   rests in a row at this boundary
    num_rests          [N]          i64   rests this episode
    num_steps          [N]          i64   decision steps (task or rest) this episode
    steps_above        [N]          i64   of which Λ ≥ Λ* after the step
    episode_return     [N]          f32   sum of rewards so far
    iteration_times    [N, I]       f32   minutes from first assignment to last completion
    iteration_stress   [N, I]       f32   Λ when each iteration ended
    mask               [N, T+1]     bool  the valid actions (as ``"action_mask"``)
    ================== ============ ===== ===================================================

    With ``obs_mode="adaptive"`` or ``"hedged"``, ``state["pace"]``: the pace estimate's Kalman
    state, ``mean [N, T + 2]`` and ``cov [N, T + 2, T + 2]`` f64, and ``count``, ``folder``
    ``[N]`` i64 (built from completions only).
    With ``problem.fatigue`` > 0 an operator task assigned at stress Λ takes its sampled
    duration × ``exp(fatigue Λ)`` (:func:`~hrc_torchrl.sim.rules.fatigued_duration`).

    ``state["hidden"]``, what a controller does not know: ``op_times`` ``[N, I, T]`` f32 (the
    sampled operator durations, minutes, NaN where the operator cannot work) and ``busy_end``
    ``[N, 2]`` f32 (the end of each task in progress, minutes; inf when idle). With
    ``log_schedule``, ``state["log"]``: ``rows`` ``[N, L, 5]`` f32 (action, agent or -1 for rest,
    start, end, iteration per logged step; NaN beyond ``len``) and ``len`` ``[N]`` i64. The
    attributes of the same names (``env.clock``, ``env.op_times``, ...) are the same tensors
    (read them; the env writes them).
    """

    batch_locked = True

    def __init__(
        self,
        problem: Problem,
        *,
        num_envs: int = 1,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        log_schedule: bool = False,
    ):
        if not isinstance(problem, Problem):
            raise TypeError(f"HRCSchedulingEnv: expected a hrc_torchrl.problem.problem.Problem "
                            f"(see config.problem_from_cfg), got {type(problem).__name__}")
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ConfigError(f"num_envs: expected a positive integer, got {num_envs!r}")
        device = torch.device(device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"device: {str(device)!r} requested but CUDA is not available")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.problem = problem
        self.assembly = problem.assembly
        self.operator_model = problem.operator_model.to(device)
        self.num_envs, self.iterations = num_envs, problem.iterations
        self.stress_cfg, self.reward_cfg = problem.stress, problem.reward
        self.obs_mode, self.log_schedule = problem.obs_mode, log_schedule
        self.wait_enabled = problem.waiting  # action 0 inside an iteration = wait
        self._build_static(problem)
        self._make_specs()
        self._alloc_state()
        self.shaping = self.reward_cfg.shaping == "makespan"
        self.fatigue = float(problem.fatigue or 0.0)  # durations x exp(fatigue * Λ) at assignment
        self.estimate = None  # certainty-equivalent makespan estimate, when something needs it
        self.pace = None  # the online pace estimate (obs_mode="adaptive" / "hedged")
        self.hedged = self.obs_mode == "hedged"  # the estimate under the pace's uncertainty
        if self.obs_mode in ADAPTIVE_OBS_MODES:
            pace_state = {k: self.state["pace", k] for k in PaceEstimate.FIELDS}
            self.pace = PaceEstimate(problem.pace_prior, num_envs, device, state=pace_state)
            self.estimate = PerEnvMakespanPotential(self, self.pace.expected()[0].tolist())
        elif self.shaping or self.obs_mode == "planning":
            means = list(problem.expected_means) if problem.expected_means is not None else \
                self.operator_model.expected_times().tolist()
            try:
                self.estimate = MakespanPotential(self, means)
            except ValueError as exc:
                raise ConfigError(f"reward.shaping={self.reward_cfg.shaping!r} / obs_mode="
                                  f"{self.obs_mode!r} need the makespan estimate: {exc}") from None
        self.rng = torch.Generator(device=device)
        self._set_seed(seed if seed is not None else int(torch.empty((), dtype=torch.int64)
                                                          .random_().item()))

    # ------------------------------------------------------------------ construction
    def _build_static(self, problem: Problem) -> None:
        dev, asm = self.device, problem.assembly
        T = asm.num_tasks
        self.T, self.A = T, T + 1
        cobot_ok = torch.tensor([t.cobot_ok for t in asm.tasks], device=dev)
        op_ok = torch.tensor([t.operator_ok for t in asm.tasks], device=dev)
        self.feasible = torch.stack([cobot_ok, op_ok])  # [2, T]
        self._feasible_t = self.feasible.T.float()  # [T, 2], for "any feasible task" as a matmul
        self.cobot_time = torch.tensor([t.cobot_time or 0.0 for t in asm.tasks],
                                       dtype=torch.float32, device=dev)
        self.cobot_idx = torch.tensor(asm.cobot_tasks, dtype=torch.long, device=dev)
        self.op_idx = torch.tensor(asm.operator_tasks, dtype=torch.long, device=dev)
        self.Tc, self.To = len(asm.cobot_tasks), len(asm.operator_tasks)
        # columns of done_by [N, 2T] that make [cobot_done | operator_done]: [Tc + To]
        self._done_cols = torch.cat([self.cobot_idx, T + self.op_idx])
        # [cobot_times | stress (0, written per step) | agent one-hot] for agent 0 / 1: [2, Tc+3]
        const = self.cobot_time[self.cobot_idx]
        self._agent_rows = torch.stack([torch.cat([const, torch.zeros(1, device=dev),
                                                   torch.eye(2, device=dev)[a]]) for a in (0, 1)])
        # position of a busy task in the one-hot of each agent; index 0 = "none" (busy == -1)
        pos = torch.full((2, T + 1), -1, dtype=torch.long, device=dev)
        pos[0, 0], pos[1, 0] = self.Tc, self.To
        pos[0, self.cobot_idx + 1] = torch.arange(self.Tc, device=dev)
        pos[1, self.op_idx + 1] = torch.arange(self.To, device=dev)
        # one-hot rows of the busy fields, indexed by busy task + 1 (row 0: none): [T+1, Tc+1/To+1]
        self._busy_onehot = [torch.eye(w + 1, dtype=torch.float32, device=dev)[pos[a]]
                             for a, w in ((COBOT, self.Tc), (OPERATOR, self.To))]
        # (table lookups on the hot path use torch.index_select: ~5x faster than x[idx] on CPU)
        self.has_precedence = len(asm.precedence) > 0
        pred = torch.zeros(T, T, dtype=torch.float32, device=dev)  # pred[j, i] = 1: i before j
        for a, b in asm.precedence:
            pred[b, a] = 1.0
        self._pred = pred
        self.obs_layout: dict[str, slice] = problem.obs_layout
        self.obs_dim = max(sl.stop for sl in self.obs_layout.values())

    def _make_specs(self) -> None:
        N, n_iter, dev = self.num_envs, self.iterations, self.device
        self.observation_spec = Composite(
            observation=Unbounded(shape=(N, self.obs_dim), dtype=torch.float32, device=dev),
            action_mask=Binary(n=self.A, shape=(N, self.A), dtype=torch.bool, device=dev),
            agent=Categorical(2, shape=(N,), dtype=torch.int64, device=dev),
            episode=Composite(
                total_time=Unbounded(shape=(N,), dtype=torch.float32, device=dev),
                iteration_times=Unbounded(shape=(N, n_iter), dtype=torch.float32, device=dev),
                iteration_stress=Unbounded(shape=(N, n_iter), dtype=torch.float32, device=dev),
                num_rests=Unbounded(shape=(N,), dtype=torch.int64, device=dev),
                num_steps=Unbounded(shape=(N,), dtype=torch.int64, device=dev),
                steps_above_threshold=Unbounded(shape=(N,), dtype=torch.int64, device=dev),
                episode_return=Unbounded(shape=(N,), dtype=torch.float32, device=dev),
                shape=(N,), device=dev),
            shape=(N,), device=dev,
        )
        self.action_spec = Categorical(self.A, shape=(N,), dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded(shape=(N, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(N, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(N, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(N, 1), dtype=torch.bool, device=dev),
            shape=(N,), device=dev,
        )

    def _alloc_state(self) -> None:
        N, T, n_iter, dev = self.num_envs, self.T, self.iterations, self.device
        f32, i64, b = torch.float32, torch.int64, torch.bool

        def zeros(*shape, dtype=f32):
            return torch.zeros(N, *shape, dtype=dtype, device=dev)

        hidden = {"op_times": zeros(n_iter, T), "busy_end": torch.full((N, 2), _INF, device=dev)}
        state = {
            "clock": zeros(), "iter_index": zeros(dtype=i64), "iter_start": zeros(),
            "done_by": zeros(2, T, dtype=b), "done": zeros(T, dtype=b),
            "in_progress": zeros(T, dtype=b), "busy": torch.full((N, 2), -1, dtype=i64, device=dev),
            "busy_start": zeros(2), "waiting": zeros(2, dtype=b), "agent": zeros(dtype=i64),
            "at_boundary": zeros(dtype=b), "terminated": zeros(dtype=b), "stress": zeros(),
            "consecutive_rests": zeros(dtype=i64), "num_rests": zeros(dtype=i64),
            "num_steps": zeros(dtype=i64), "steps_above": zeros(dtype=i64),
            "episode_return": zeros(), "iteration_times": zeros(n_iter),
            "iteration_stress": zeros(n_iter), "mask": zeros(self.A, dtype=b),
            "hidden": TensorDict(hidden, batch_size=[N], device=dev),
        }
        if self.obs_mode in ADAPTIVE_OBS_MODES:
            state["pace"] = TensorDict(PaceEstimate.new_state(N, T + 2, dev), batch_size=[N],
                                       device=dev)
        if self.log_schedule:
            cap = n_iter * (T + max(self.stress_cfg.max_consecutive_rests, 0)) + 1
            # columns: action (task index + 1, 0 = rest), agent, start, end, iteration
            state["log"] = TensorDict({"rows": torch.full((N, cap, 5), math.nan, device=dev),
                                       "len": zeros(dtype=i64)}, batch_size=[N], device=dev)
        # locked: an entry can be updated in place, never replaced, so the names below stay views
        self.state = TensorDict(state, batch_size=[N], device=dev).lock_()
        for key in state:
            if key not in ("hidden", "log", "pace"):
                setattr(self, key, self.state[key])
        self.op_times, self.busy_end = self.state["hidden", "op_times"], self.state["hidden", "busy_end"]
        if self.log_schedule:
            self._log, self._log_len = self.state["log", "rows"], self.state["log", "len"]
        self._arange = torch.arange(N, device=dev)

    # ------------------------------------------------------------------ TorchRL API
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.rng.manual_seed(int(seed))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            idx = self._arange
        else:
            idx = reset.reshape(self.num_envs).nonzero().squeeze(-1)
        n = idx.numel()
        if n:
            self.op_times[idx] = self.operator_model.sample((n, self.iterations), self.rng)
            for name in ("clock", "iter_start", "stress", "busy_start", "episode_return"):
                getattr(self, name)[idx] = 0.0
            for name in ("iter_index", "consecutive_rests", "num_rests", "num_steps",
                         "steps_above", "agent"):
                getattr(self, name)[idx] = 0
            for name in ("done_by", "done", "in_progress", "waiting", "at_boundary", "terminated"):
                getattr(self, name)[idx] = False
            self.busy[idx] = -1
            self.busy_end[idx] = _INF
            if self.pace is not None:
                rows = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
                rows[idx] = True
                self.pace.reset(rows)
            self.iteration_times[idx] = 0.0
            self.iteration_stress[idx] = 0.0
            if self.log_schedule:
                self._log[idx] = math.nan
                self._log_len[idx] = 0
        self._advance()
        if self.shaping:
            self._phi = -self._left.float()
        return self._output(reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._check_action(tensordict.get("action"))
        ar = self._arange
        agent = self.agent
        clock_before = self.clock.clone()
        is_task = action > 0
        k = (action - 1).clamp(min=0)
        op_dur = self.op_times.reshape(self.num_envs, -1).gather(
            1, (self.iter_index * self.T + k).unsqueeze(-1)).squeeze(-1)
        op_dur = rules.fatigued_duration(op_dur, self.stress, self.fatigue)
        dur = torch.where(agent == COBOT, torch.index_select(self.cobot_time, 0, k), op_dur)
        dur = torch.where(is_task, dur, torch.zeros_like(dur))
        frozen = self.terminated.clone()  # terminated envs take action 0 as a no-op
        is_rest = ~is_task & self.at_boundary
        is_idle = ~is_task & ~self.at_boundary & ~frozen
        # -- assign a task
        starting = is_task & self.at_boundary  # the first assignment starts the next iteration
        torch.where(starting, self.clock, self.iter_start, out=self.iter_start)
        self.at_boundary &= ~is_task
        ti = ar[is_task]
        ta = agent[is_task]
        self.busy[ti, ta] = k[is_task]
        self.busy_start[ti, ta] = self.clock[is_task]
        self.busy_end[ti, ta] = self.clock[is_task] + dur[is_task]
        self.in_progress[ti, k[is_task]] = True
        if self.stress_cfg.enabled:
            stressed = is_task & rules.work_stresses(agent, self.stress_cfg)
            torch.where(stressed, rules.stress_after_work(self.stress, dur, self.stress_cfg),
                        self.stress, out=self.stress)
        self.consecutive_rests.masked_fill_(is_task, 0)
        # -- rest (boundary) or wait (inside an iteration; the mask allows it only with waiting)
        if bool(is_rest.any()):
            self._apply_rest(is_rest)
        if self.wait_enabled:
            self.waiting[ar[is_idle], agent[is_idle]] = True
        counted = is_task | is_rest
        self.num_steps += counted.long()
        if self.stress_cfg.enabled:
            above = counted & rules.above_threshold(self.stress, self.stress_cfg)
            self.steps_above += above.long()
        if self.log_schedule:
            self._write_log(counted, action, agent, dur, is_rest)
        stress_after = self.stress.clone()
        self._advance()
        reward = rules.step_reward(self.reward_cfg, elapsed=self.clock - clock_before,
                                   duration=dur, rest=is_rest,
                                   rest_minutes=self.stress_cfg.rest_minutes,
                                   stress_after=stress_after).unsqueeze(-1)
        if self.shaping:
            phi = -self._left.float()
            reward = reward + (phi - self._phi).unsqueeze(-1)
            self._phi = phi
        reward = torch.where(frozen.unsqueeze(-1), torch.zeros_like(reward), reward)
        self.episode_return += reward.squeeze(-1)
        return self._output(reward=reward)

    # ------------------------------------------------------------------ dynamics
    def _apply_rest(self, is_rest: torch.Tensor) -> None:
        cfg = self.stress_cfg
        torch.where(is_rest, self.clock + cfg.rest_minutes, self.clock, out=self.clock)
        torch.where(is_rest, rules.stress_after_rest(self.stress, cfg), self.stress,
                    out=self.stress)
        self.consecutive_rests += is_rest.long()
        self.num_rests += is_rest.long()

    def _available(self) -> torch.Tensor:
        """Tasks ``[N, T]`` not done, not in progress, predecessors done."""
        done = self.done
        avail = ~done & ~self.in_progress
        if self.has_precedence:
            blocked = (_as_f32(~done) @ self._pred.T) > 0
            avail &= ~blocked
        return avail

    def _advance(self) -> None:
        """Run events (completions, iteration ends) until every live env awaits a decision."""
        ar = self._arange
        while True:
            avail = self._available()
            idle = (self.busy < 0) & ~self.waiting
            can = idle & ((_as_f32(avail) @ self._feasible_t) > 0)  # [N, 2]
            live = ~self.terminated & ~self.at_boundary
            decide = can.any(-1)
            self.agent.copy_(torch.where(can[:, COBOT], COBOT, OPERATOR))
            advancing = live & ~decide
            if not bool(advancing.any()):
                break
            # two agents: an elementwise minimum is much cheaper than a reduction kernel
            t_next = torch.minimum(self.busy_end[:, 0], self.busy_end[:, 1])
            finishing = advancing.unsqueeze(1) & (self.busy >= 0) & (
                self.busy_end == t_next.unsqueeze(1))
            torch.where(advancing, t_next, self.clock, out=self.clock)
            fi, fa = finishing.nonzero(as_tuple=True)
            ft = self.busy[fi, fa]
            if self.pace is not None and bool(finishing[:, OPERATOR].any()):
                self._observe_operator(finishing[:, OPERATOR])
            self.done_by[fi, fa, ft] = True
            self.done[fi, ft] = True
            self.in_progress[fi, ft] = False
            self.busy[fi, fa] = -1
            self.busy_end[fi, fa] = _INF
            self.waiting &= ~advancing.unsqueeze(1)
            iter_done = advancing & (self.done.sum(-1) == self.T)  # faster than .all(-1)
            if bool(iter_done.any()):
                self._end_iteration(iter_done)
                if self.pace is not None:
                    self.pace.end_folder(iter_done)
        avail = self._available()
        avail_mask = avail & torch.index_select(self.feasible, 0, self.agent)
        live = ~self.terminated
        rest_ok = rules.rest_allowed(self.at_boundary, self.consecutive_rests, self.stress_cfg)
        if self.wait_enabled:
            # wait: the next completion is bound to come (the other agent is busy, or idle with a
            # task it may start now: it is decided for next and cannot wait, nobody being busy)
            other = 1 - self.agent
            other_busy = self.busy[ar, other] >= 0
            other_can = ((self.busy[ar, other] < 0) & ~self.waiting[ar, other]
                         & (avail & self.feasible[other]).any(-1))
            rest_ok |= live & ~self.at_boundary & (other_busy | other_can)
        torch.cat([(rest_ok | self.terminated).unsqueeze(-1), avail_mask & live.unsqueeze(-1)],
                  dim=-1, out=self.mask)
        if self.pace is not None:  # this operator's expected times, from what it has done
            self.estimate.follow(self.pace, self.hedged)
        if self.estimate is not None:
            self._left = self.estimate()  # [N] minutes left (float64), for shaping / observation

    def _observe_operator(self, rows: torch.Tensor) -> None:
        """The operator of ``rows [N]`` (bool) completes its task now: its duration (the clock
        minus its start, what a controller sees) updates the pace estimate."""
        task = self.busy[:, OPERATOR]
        self.pace.observe(rows, task, (self.clock - self.busy_start[:, OPERATOR]).double())

    def _end_iteration(self, iter_done: torch.Tensor) -> None:
        ii = iter_done.nonzero().squeeze(-1)
        it = self.iter_index[ii]
        self.iteration_times[ii, it] = self.clock[ii] - self.iter_start[ii]
        self.iteration_stress[ii, it] = self.stress[ii]
        last = iter_done & (self.iter_index == self.iterations - 1)
        self.terminated |= last
        nxt = iter_done & ~last
        if bool(nxt.any()):
            ni = nxt.nonzero().squeeze(-1)
            self.iter_index[ni] += 1
            self.done_by[ni] = False
            self.done[ni] = False
            self.consecutive_rests[ni] = 0
            # the next iteration's clock starts now (reset again at its first assignment when
            # the policy may rest in between)
            torch.where(nxt, self.clock, self.iter_start, out=self.iter_start)
            if self.stress_cfg.rest_enabled:
                self.at_boundary |= nxt

    def _check_action(self, action: torch.Tensor | None) -> torch.Tensor:
        if action is None:
            raise ValueError("HRCSchedulingEnv.step: the tensordict has no 'action' entry")
        if not isinstance(action, torch.Tensor):
            raise TypeError(f"HRCSchedulingEnv.step: action must be a torch.Tensor, got "
                            f"{type(action).__name__}")
        if action.dtype.is_floating_point or action.dtype == torch.bool or action.is_complex():
            raise TypeError(f"HRCSchedulingEnv.step: action must be an integer tensor (task index "
                            f"+ 1, 0 = rest or wait), got dtype {action.dtype}")
        if action.device != self.device:
            raise ValueError(f"HRCSchedulingEnv.step: action is on {action.device}, the env on "
                             f"{self.device}")
        if action.shape not in ((self.num_envs,), (self.num_envs, 1)):
            raise ValueError(f"HRCSchedulingEnv.step: action shape {tuple(action.shape)}, expected "
                             f"({self.num_envs},)")
        action = action.reshape(self.num_envs).long()
        stale = self.terminated & (action != 0)
        if bool(stale.any()):
            bad = stale.nonzero().squeeze(-1).tolist()
            raise ValueError(f"HRCSchedulingEnv.step: env indices {bad[:10]} are terminated and got "
                             f"actions {action[stale][:10].tolist()}; a terminated env only takes "
                             "the placeholder action 0 (a no-op); reset it (or use "
                             "step_and_maybe_reset) to start a new episode")
        in_range = (action >= 0) & (action < self.A)
        ok = in_range & self.mask.gather(1, action.clamp(0, self.A - 1).unsqueeze(-1)).squeeze(-1)
        if not bool(ok.all()):
            bad = (~ok).nonzero().squeeze(-1)[:10]
            agents = [AGENT_NAMES[int(a)] for a in self.agent[bad]]
            raise ValueError(
                f"HRCSchedulingEnv.step: action not allowed by the action mask at env indices "
                f"{bad.tolist()}: action {action[bad].tolist()} for agent {agents} (0 = rest or wait, "
                f"k = task index k-1; valid actions are True in td['action_mask'])")
        return action

    # ------------------------------------------------------------------ outputs
    def _observation(self) -> torch.Tensor:
        N, f32 = self.num_envs, torch.float32
        # the fixed-width head as four table lookups (layout: obs_layout)
        done = _as_f32(torch.index_select(self.done_by.reshape(N, 2 * self.T), 1, self._done_cols))
        busy_c = torch.index_select(self._busy_onehot[COBOT], 0, self.busy[:, COBOT] + 1)
        busy_o = torch.index_select(self._busy_onehot[OPERATOR], 0, self.busy[:, OPERATOR] + 1)
        parts = [done, busy_c, busy_o, torch.index_select(self._agent_rows, 0, self.agent)]
        if self.obs_mode in ("extended", "planning", *ADAPTIVE_OBS_MODES):
            elapsed = torch.where(self.busy >= 0, self.clock.unsqueeze(-1) - self.busy_start,
                                  torch.zeros_like(self.busy_start))
            parts += [elapsed, (self.clock - self.iter_start).unsqueeze(-1),
                      (self.iter_index.to(f32) / self.iterations).unsqueeze(-1),
                      _as_f32(self.at_boundary).unsqueeze(-1)]
        if self.obs_mode in ("planning", *ADAPTIVE_OBS_MODES):
            valid = self.mask[:, 1:]
            regret = self.estimate.candidate_left(self.agent, valid) - self._left.unsqueeze(-1)
            regret = torch.where(valid, regret, torch.zeros_like(regret))
            parts += [regret.to(f32), self._left.to(f32).unsqueeze(-1)]
        if self.pace is not None:
            mean, var = self.pace.theta()
            parts += [torch.stack([mean, var.sqrt(), self.pace.count.double() / self.To], -1)
                      .to(f32)]
        if "stress_gain" in self.obs_layout:
            parts += [self.estimate.stress_gain(self.stress_cfg).to(f32).unsqueeze(-1)]
        obs = torch.cat(parts, dim=-1)
        obs[:, self.obs_layout["stress"].start] = self.stress
        return obs

    def _output(self, reward: torch.Tensor | None) -> TensorDictBase:
        N = self.num_envs
        term = self.terminated.unsqueeze(-1)
        out = {
            "observation": self._observation(),
            "action_mask": self.mask.clone(),
            "agent": self.agent.clone(),
            "episode": TensorDict({
                "total_time": self.clock.clone(),
                "iteration_times": self.iteration_times.clone(),
                "iteration_stress": self.iteration_stress.clone(),
                "num_rests": self.num_rests.clone(),
                "num_steps": self.num_steps.clone(),
                "steps_above_threshold": self.steps_above.clone(),
                "episode_return": self.episode_return.clone(),
            }, batch_size=[N], device=self.device),
            "done": term.clone(),
            "terminated": term.clone(),
            "truncated": torch.zeros_like(term),
        }
        if reward is not None:
            out["reward"] = reward
        return TensorDict(out, batch_size=[N], device=self.device)

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Uniform over the *valid* actions of each env (the current ``action_mask``)."""
        mask = self.mask if tensordict is None else tensordict.get("action_mask", self.mask)
        u = torch.rand(mask.shape[:-1], generator=self.rng, device=self.device)
        action = uniform_valid(mask, u)
        if tensordict is None:
            return TensorDict({"action": action}, batch_size=self.batch_size, device=self.device)
        tensordict.set("action", action)
        return tensordict

    # ------------------------------------------------------------------ schedule log
    def _write_log(self, counted, action, agent, dur, is_rest) -> None:
        li = self._arange[counted]
        slot = self._log_len[counted]
        row = torch.stack([action.float(), torch.where(is_rest, -1, agent).float(), self.clock,
                           self.clock + dur, self.iter_index.float()], dim=-1)
        # a rest's clock has already advanced: its interval is [clock - rest, clock]
        rest_start = self.clock - self.stress_cfg.rest_minutes
        row[:, 2] = torch.where(is_rest, rest_start, row[:, 2])
        row[:, 3] = torch.where(is_rest, self.clock, row[:, 3])
        self._log[li, slot] = row[counted]
        self._log_len += counted.long()

    def schedule(self, env_index: int = 0) -> list[dict]:
        """The logged schedule of one env (requires ``log_schedule=True``): one dict per task or
        rest with ``task`` (task id, or None for rest), ``agent`` ('cobot'/'operator'/'rest'),
        ``start``, ``end`` (minutes since episode start) and ``iteration``."""
        if not self.log_schedule:
            raise RuntimeError("schedule(): build the env with log_schedule=True")
        rows = self._log[env_index, : int(self._log_len[env_index])].tolist()
        out = []
        for a, ag, s, e, it in rows:
            out.append({
                "task": None if a == 0 else self.assembly.tasks[int(a) - 1].id,
                "agent": "rest" if ag < 0 else AGENT_NAMES[int(ag)],
                "start": s, "end": e, "iteration": int(it)})
        return out

    # ------------------------------------------------------------------ live controllers
    def observe(self) -> TensorDictBase:
        """The output of :meth:`reset` / :meth:`step` (without ``reward``) for the current
        :attr:`state`, after running its pending events: for a controller that writes
        :attr:`state` itself (:mod:`hrc_torchrl.live.session`). It sets ``agent`` and ``mask``
        as a step would; call it only where an idle agent can decide (or at an iteration
        boundary, or terminated): otherwise the clock jumps to the next ``busy_end``."""
        self._advance()
        return self._output(reward=None)
