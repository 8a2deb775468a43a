"""The Gymnasium face of the simulator: :class:`FolderAssemblyEnv`, one episode at a time.

It owns a plain Python/NumPy implementation of the dynamics of
:class:`~hrc_torchrl.sim.HRCSchedulingEnv` (docs/model.md §3–§5) for Gymnasium users (sb3 / sb3-contrib
``MaskablePPO``, ``SyncVectorEnv``, any ``gymnasium.make`` consumer), and its registration under
``"hrc_torchrl/FolderAssembly-v0"``. It does not parse configs: it takes the same
:class:`~hrc_torchrl.problem.problem.Problem` as the batched env (built by
:func:`hrc_torchrl.config.problem_from_cfg`; :func:`hrc_torchrl.config.make_folder_env`, the
registered entry point, builds it from a scenario name), and the stress, rest and reward rules are the batched env's
(:mod:`hrc_torchrl.sim.rules`).

The step path uses no torch: state lives in Python scalars and small preallocated NumPy arrays,
updated in place, event by event. Clocks, stress and rewards are ``numpy.float32`` scalars so that
every rounding is the batched env's float32 rounding: with the same operator times and the same
actions, both envs give bit-identical observations, masks and rewards (ties between events
included). Operator times are sampled at reset with the problem's
:class:`~hrc_torchrl.problem.operator_models.OperatorTimeModel` and a ``torch.Generator``, exactly as the
batched env samples them for ``num_envs=1``.
"""

from __future__ import annotations

import math
import operator
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from hrc_torchrl.errors import MAX_MINUTES, ConfigError, short_repr
from hrc_torchrl.problem.assembly import COBOT, OPERATOR
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.sim import rules

ENV_ID = "hrc_torchrl/FolderAssembly-v0"
INVALID_ACTION_MODES = ("terminate", "raise", "resample")

_F32 = np.float32
_ZERO, _ONE, _INF = _F32(0.0), _F32(1.0), _F32(math.inf)
# the largest finite float32: the bound of the observation's elapsed-time fields (sampled
# durations have unbounded tails; the simulator keeps every time finite)
_F32_MAX = float(np.finfo(np.float32).max)


def _check_problem(p: Problem) -> Problem:
    if not isinstance(p, Problem):
        raise TypeError(f"FolderAssemblyEnv: expected a hrc_torchrl.problem.problem.Problem (see "
                        f"config.problem_from_cfg, or config.make_folder_env), got {type(p).__name__}")
    if p.operator_model.device.type != "cpu":
        raise ConfigError(f"FolderAssemblyEnv: the operator model is on {p.operator_model.device}; "
                          "build the problem on cpu (operator times are drawn with a CPU "
                          "torch.Generator)")
    if p.obs_mode not in ("paper", "extended"):
        raise ConfigError(f"FolderAssemblyEnv: obs_mode {p.obs_mode!r} is not supported; "
                          "expected 'paper' or 'extended' (the planning features live in "
                          "the batched env only)")
    if p.reward.shaping != "none":
        raise ConfigError(f"FolderAssemblyEnv: reward.shaping={p.reward.shaping!r} is "
                          "not supported; expected 'none' (shaping lives in the batched env)")
    return p


class FolderAssemblyEnv(gym.Env):
    """Two agents (cobot, operator) assemble ``I`` folders; each step assigns one task.

    The same process as :class:`~hrc_torchrl.sim.HRCSchedulingEnv` with ``num_envs=1`` (docs/model.md
    §3–§5), as a single-episode ``gymnasium.Env``, built from the same
    :class:`~hrc_torchrl.problem.problem.Problem` (``FolderAssemblyEnv(problem)``; from a scenario
    name: :func:`hrc_torchrl.config.make_folder_env` or ``gymnasium.make``). Let ``T`` = number of tasks (20 for the
    default folder), ``Tc``/``To`` = tasks the cobot/operator may do (13/13), ``I`` = folders per
    episode (1; 15 in the ``stress`` scenario). All times are in **minutes**.

    Decision process: the clock jumps from event to event (task completions). A step is needed
    whenever an agent is idle (and not waiting) and a task it may do is available (not done, not
    in progress, predecessors done); if both are idle the cobot is decided for first. An iteration
    (folder) ends when its last task completes (both agents wait for it); in the stress setup the
    policy may then rest (action 0) before assigning the first task of the next folder.

    Observation: ``np.ndarray`` float32 ``(D,)``; ``D = 3*Tc + 2*To + 5`` (70 for the folder) with
    ``obs_mode="paper"`` (docs/model.md Table I), ``D + 5`` (75) with ``"extended"``. Fields, in order
    (slices in :attr:`obs_layout`, identical to the batched env's):

    ================ ======== ======= =======================================================
    field            shape    range   meaning
    ================ ======== ======= =======================================================
    cobot_done       (Tc,)    {0, 1}  1 if the cobot completed that task in this folder
    operator_done    (To,)    {0, 1}  1 if the operator completed that task in this folder
    cobot_busy       (Tc+1,)  {0, 1}  one-hot of the cobot's task in progress; last = none
    operator_busy    (To+1,)  {0, 1}  one-hot of the operator's task in progress; last = none
    cobot_times      (Tc,)    [0, M]  the cobot's fixed task times, minutes
    stress           (1,)     [0, 1]  the operator's stress Λ (0 without the stress model)
    agent            (2,)     {0, 1}  one-hot of the agent decided for: (cobot, operator)
    *extended only:*
    busy_elapsed     (2,)     [0, F]  minutes each agent has spent on its task in progress
                                      (0 when idle): (cobot, operator)
    iteration_clock  (1,)     [0, F]  minutes since the current folder's first assignment
                                      (at a boundary: since the previous folder ended, i.e.
                                      the minutes rested so far)
    iteration_index  (1,)     [0, 1)  index of the current folder / I (at a boundary: of the
                                      next folder)
    at_boundary      (1,)     {0, 1}  1 between two folders (stress setup: rest allowed)
    ================ ======== ======= =======================================================

    ``observation_space`` holds these ranges: ``M`` = ``errors.MAX_MINUTES`` (the largest valid
    task time), ``F`` = the largest finite float32 (sampled durations have unbounded tails, so the
    elapsed-time fields are bounded only by what the simulator keeps finite). The operator's
    sampled durations are not observed (but in the stress setup Λ jumps by λ·Δ
    when an operator task of duration Δ is assigned, so Δ can be read off ``stress``). Task order within a field is increasing
    task id (``assembly.cobot_tasks`` / ``assembly.operator_tasks``).

    Action: ``Discrete(T+1)``; ``k >= 1`` assigns task index ``k-1`` (for the folder: task id
    ``k``) to the agent being decided for; ``0`` = idle: at a folder boundary, rest for
    ``rest_minutes`` (1 min; Λ ← (1-η)Λ, or max(0, Λ-η) with ``rest_mode=subtract``), valid only
    with the stress model, at most ``max_consecutive_rests`` (10) in a row; inside a folder,
    wait (only with ``problem.waiting``): the agent stays idle until the next task completion,
    valid only when the other agent is busy or idle with a task it may start now, so it never
    deadlocks; a wait is not counted in ``num_steps`` (the batched env's rule, docs/waiting.md).
    Valid actions: :meth:`action_masks` (bool ``(T+1,)``, the sb3-contrib
    ``MaskablePPO`` convention) and ``info["action_mask"]`` (the same). A non-terminal state always
    has a valid action. An action the mask forbids (``invalid_action``):

    - ``"terminate"`` (default; the convention of Jumanji's envs, so that Gymnasium's and
      Stable-Baselines3's ``check_env``, which step unmasked ``action_space`` samples, pass): the
      state is left unchanged, the reward is 0.0, ``terminated=True`` and ``info`` holds
      ``"invalid_action": True`` and ``"action"`` (the forbidden action) besides
      ``"action_mask"``; the episode is over (``step`` before ``reset`` raises
      ``gymnasium.error.ResetNeeded``). A learner that ignores the mask sees short, zero-reward
      episodes and the flag, never a silently corrected action;
    - ``"raise"``: ``ValueError``, the state unchanged (the batched env's behaviour);
    - ``"resample"``: replaced by a valid action drawn uniformly with :attr:`np_random`.

    An action that is not an integer raises ``TypeError`` in every mode.

    Reward (float, γ = 1), config group ``reward``: ``elapsed`` (default outside the stress
    scenario): ``-(minutes the clock advanced during the step)``, so the return is exactly
    ``-total_time``; ``task_duration``: ``-duration of the assigned task`` (rest: ``-rest_minutes``);
    ``stress`` (default of the stress scenario): the base reward ``- β (Λ' - Λ*) 1{Λ' ≥ Λ*}`` with
    Λ' the stress after the assignment or rest.

    Episode end: ``terminated=True`` when the last task of the last folder completes;
    ``truncated`` is always False. The terminal step's ``info`` also holds the episode statistics:
    ``total_time`` (float, minutes, rests included), ``iteration_times`` (float32 ``(I,)``, first
    assignment to last completion of each folder, minutes), ``iteration_stress`` (float32
    ``(I,)``, Λ when each folder ended), ``num_rests``, ``num_steps`` (decision steps, tasks and
    rests), ``steps_above_threshold`` (steps after which Λ ≥ Λ*; 0 without stress), and
    ``episode_return`` (float). Stepping a terminated episode with action 0 is a no-op with reward
    0 (the batched env's placeholder); any other action there is a forbidden action (above).

    Seeding: ``reset(seed=s)`` seeds a ``torch.Generator`` with ``s`` and draws the episode's
    operator times with ``operator_model.sample((1, I), generator)`` — what
    ``make_env(scenario, num_envs=1, seed=s).reset()`` draws. ``reset()`` without a seed continues
    the generator (the batched env's next episode); the first unseeded reset seeds it from
    :attr:`np_random`.

    Args:
        problem: the problem (``obs_mode`` ``"paper"`` or ``"extended"``, no reward shaping, the
            operator model on cpu).
        invalid_action: ``"terminate"``, ``"raise"`` or ``"resample"`` (see Action).
        render_mode: only ``None`` (no rendering).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, problem: Problem, *, invalid_action: str = "terminate",
                 render_mode: str | None = None):
        p = _check_problem(problem)
        if not isinstance(invalid_action, str) or invalid_action not in INVALID_ACTION_MODES:
            raise ConfigError(f"invalid_action: expected one of {list(INVALID_ACTION_MODES)}, "
                              f"got {short_repr(invalid_action)}")
        if render_mode is not None:
            raise ConfigError(f"render_mode: FolderAssemblyEnv does not render; expected None, "
                              f"got {short_repr(render_mode)}")
        self.problem = p
        self.render_mode = None
        self.invalid_action = invalid_action
        asm = p.assembly
        self.assembly, self.operator_model, self.iterations = asm, p.operator_model, p.iterations
        self.stress_cfg, self.reward_cfg, self.obs_mode = p.stress, p.reward, p.obs_mode
        self.obs_layout = lay = p.obs_layout
        T = asm.num_tasks
        self.T, self.A = T, T + 1
        self.obs_dim = max(s.stop for s in lay.values())

        # -- static tables, indexed by task index k (or by agent, then k)
        feasible = [[t.cobot_ok for t in asm.tasks], [t.operator_ok for t in asm.tasks]]
        self._agents_of = [tuple(a for a in (COBOT, OPERATOR) if feasible[a][k]) for k in range(T)]
        self._cobot_time = [_F32(t.cobot_time or 0.0) for t in asm.tasks]
        self._done_pos: list[list[int]] = [[-1] * T, [-1] * T]
        self._busy_pos: list[list[int]] = [[-1] * T, [-1] * T]
        for a, done_key, busy_key, idx in ((COBOT, "cobot_done", "cobot_busy", asm.cobot_tasks),
                                           (OPERATOR, "operator_done", "operator_busy",
                                            asm.operator_tasks)):
            for j, k in enumerate(idx):
                self._done_pos[a][k] = lay[done_key].start + j
                self._busy_pos[a][k] = lay[busy_key].start + j
        self._busy_none = (lay["cobot_busy"].stop - 1, lay["operator_busy"].stop - 1)
        self._done_slices = (lay["cobot_done"], lay["operator_done"])
        self._stress_pos = lay["stress"].start
        self._agent_pos = lay["agent"].start
        self._extended = p.obs_mode == "extended"
        if self._extended:
            self._elapsed_pos = lay["busy_elapsed"].start
            self._iter_clock_pos = lay["iteration_clock"].start
            self._iter_index_pos = lay["iteration_index"].start
            self._boundary_pos = lay["at_boundary"].start

        # precedence: successors and predecessor counts; a task is available once its count is 0
        self._succ: list[list[int]] = [[] for _ in range(T)]
        n_pred = [0] * T
        for before, after in asm.precedence:
            self._succ[before].append(after)
            n_pred[after] += 1
        self._has_precedence = bool(asm.precedence)
        self._n_pred0 = n_pred
        # per agent: valid task actions of a fresh folder (index 0 = the rest slot, set apart)
        self._agent_mask0 = np.zeros((2, self.A), dtype=bool)
        for k in range(T):
            if n_pred[k] == 0:
                for a in self._agents_of[k]:
                    self._agent_mask0[a, k + 1] = True
        self._n_can0 = [int(self._agent_mask0[COBOT].sum()), int(self._agent_mask0[OPERATOR].sum())]

        self._stress_on = self.stress_cfg.enabled
        self._fatigue = float(p.fatigue or 0.0)  # operator durations x exp(fatigue * Λ)
        self._wait_on = p.waiting  # action 0 inside a folder = wait for the next completion
        self._rest_minutes = _F32(self.stress_cfg.rest_minutes)
        self._ended_invalid = False

        # -- spaces
        low = np.zeros(self.obs_dim, dtype=np.float32)
        high = np.ones(self.obs_dim, dtype=np.float32)
        high[lay["cobot_times"]] = max(MAX_MINUTES, *self._cobot_time)
        for key in ("busy_elapsed", "iteration_clock"):
            if key in lay:
                high[lay[key]] = _F32_MAX
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Discrete(self.A)

        # -- state buffers (reused across episodes)
        self._obs = np.zeros(self.obs_dim, dtype=np.float32)
        self._obs[lay["cobot_times"]] = [self._cobot_time[k] for k in asm.cobot_tasks]
        self._agent_mask = self._agent_mask0.copy()
        self._mask_rows = (self._agent_mask[COBOT], self._agent_mask[OPERATOR])  # 1-D views
        self._n_can = list(self._n_can0)
        self._n_pred = list(self._n_pred0)
        self._iteration_times = np.zeros(self.iterations, dtype=np.float32)
        self._iteration_stress = np.zeros(self.iterations, dtype=np.float32)
        self._rng = torch.Generator(device="cpu")
        self._rng_seeded = False
        self._op_times: np.ndarray | None = None

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._rng.manual_seed(int(seed))
        elif not self._rng_seeded:
            self._rng.manual_seed(int(self.np_random.integers(2**63)))
        self._rng_seeded = True
        times = self.operator_model.sample((1, self.iterations), self._rng)
        self._op_times = times[0].cpu().numpy()  # float32 [I, T], NaN where not operator-feasible

        self._clock = self._iter_start = self._stress = self._return = _ZERO
        self._iter = 0
        self._op_row = self._op_times[0]
        self._busy = [-1, -1]
        self._waiting = [False, False]
        self._busy_start = [_ZERO, _ZERO]
        self._busy_end = [_INF, _INF]
        self._at_boundary = self._terminated = self._ended_invalid = False
        self._consecutive_rests = self._num_rests = self._num_steps = self._steps_above = 0
        self._iteration_times[:] = 0.0
        self._iteration_stress[:] = 0.0
        self._clear_busy_obs()
        self._new_folder()
        self._advance()
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = self._check_action(action)
        if a is None:  # invalid_action="terminate": the episode ends here, the state unchanged
            self._ended_invalid = True
            info = self._info()
            info.update(invalid_action=True, action=self._last_invalid)
            return self._observation(), 0.0, True, False, info
        if self._terminated:  # the placeholder no-op of a finished episode
            info = self._info()
            info.update(self.episode_statistics())
            return self._observation(), 0.0, True, False, info
        agent = self._agent
        clock_before = self._clock
        stress_cfg = self.stress_cfg
        if a:
            k = a - 1
            dur = self._cobot_time[k] if agent == COBOT else rules.fatigued_duration(
                self._op_row[k], self._stress, self._fatigue)
            if self._at_boundary:  # the first assignment starts the next folder
                self._iter_start = self._clock
                self._at_boundary = False
            self._busy[agent] = k
            self._busy_start[agent] = self._clock
            self._busy_end[agent] = self._clock + dur
            rows, n_can = self._mask_rows, self._n_can
            for b in self._agents_of[k]:
                rows[b][a] = False
                n_can[b] -= 1
            obs = self._obs
            obs[self._busy_none[agent]] = 0.0
            obs[self._busy_pos[agent][k]] = 1.0
            if self._stress_on and rules.work_stresses(agent, stress_cfg):
                self._stress = rules.stress_after_work(self._stress, dur, stress_cfg)
            self._consecutive_rests = 0
        elif self._at_boundary:  # rest, at a folder boundary
            dur = _ZERO
            self._clock = self._clock + self._rest_minutes
            self._stress = rules.stress_after_rest(self._stress, stress_cfg)
            self._consecutive_rests += 1
            self._num_rests += 1
        else:  # wait for the next completion (not a decision step)
            dur = _ZERO
            self._waiting[agent] = True
        rest = not a and self._at_boundary
        if a or rest:
            self._num_steps += 1
            if rules.above_threshold(self._stress, stress_cfg):
                self._steps_above += 1
        stress_after = self._stress
        self._advance()

        r = rules.step_reward(self.reward_cfg, elapsed=self._clock - clock_before, duration=dur,
                              rest=rest, rest_minutes=self._rest_minutes,
                              stress_after=stress_after)
        self._return = self._return + r
        info = self._info()
        if self._terminated:
            info.update(self.episode_statistics())
        return self._observation(), float(r), self._terminated, False, info

    def action_masks(self) -> np.ndarray:
        """Valid actions, bool ``(T+1,)`` (sb3-contrib ``MaskablePPO``); a fresh array."""
        m = self._mask_rows[self._agent].copy()
        m[0] = self._rest_ok
        return m

    def episode_statistics(self) -> dict[str, Any]:
        """The running episode statistics (final once terminated); see the class docstring."""
        return {
            "total_time": float(self._clock),
            "iteration_times": self._iteration_times.copy(),
            "iteration_stress": self._iteration_stress.copy(),
            "num_rests": self._num_rests,
            "num_steps": self._num_steps,
            "steps_above_threshold": self._steps_above,
            "episode_return": float(self._return),
        }

    @property
    def agent(self) -> int:
        """The agent being decided for: 0 = cobot, 1 = operator."""
        return self._agent

    @property
    def operator_times(self) -> np.ndarray:
        """This episode's sampled operator durations, float32 ``(I, T)`` minutes (hidden from the
        policy; NaN where the operator cannot do a task)."""
        if self._op_times is None:
            raise RuntimeError("operator_times: call reset() first")
        return self._op_times.copy()

    # ------------------------------------------------------------------ dynamics
    def _clear_busy_obs(self) -> None:
        obs = self._obs
        for a, key in ((COBOT, "cobot_busy"), (OPERATOR, "operator_busy")):
            obs[self.obs_layout[key]] = 0.0
            obs[self._busy_none[a]] = 1.0

    def _new_folder(self) -> None:
        """Clear the per-folder state: nothing done, every unconstrained task available."""
        for sl in self._done_slices:
            self._obs[sl] = 0.0
        self._agent_mask[:] = self._agent_mask0
        self._n_can[:] = self._n_can0  # in place: _advance holds a reference
        self._n_done = 0
        if self._has_precedence:
            self._n_pred[:] = self._n_pred0

    def _advance(self) -> None:
        """Run events (completions, folder ends) until a decision is due or the episode ends."""
        busy, busy_end, n_can, waiting = self._busy, self._busy_end, self._n_can, self._waiting
        while True:
            can_c = busy[COBOT] < 0 and not waiting[COBOT] and n_can[COBOT] > 0
            self._agent = COBOT if can_c else OPERATOR
            if can_c or self._terminated or self._at_boundary or (
                    busy[OPERATOR] < 0 and not waiting[OPERATOR] and n_can[OPERATOR] > 0):
                break
            e_c, e_o = busy_end
            t_next = e_c if e_c <= e_o else e_o
            if t_next == _INF:
                raise RuntimeError("FolderAssemblyEnv: no task in progress and none available "
                                   "(infeasible assembly?)")
            self._clock = t_next
            if busy[COBOT] >= 0 and e_c == t_next:
                self._complete(COBOT)
            if busy[OPERATOR] >= 0 and e_o == t_next:
                self._complete(OPERATOR)
            waiting[COBOT] = waiting[OPERATOR] = False
            if self._n_done == self.T:
                self._end_folder()
        self._rest_ok = self._terminated or rules.rest_allowed(
            self._at_boundary, self._consecutive_rests, self.stress_cfg)
        if self._wait_on and not self._rest_ok and not self._at_boundary:
            # wait: the next completion is bound to come (as in the batched env)
            o = 1 - self._agent
            self._rest_ok = busy[o] >= 0 or (not waiting[o] and n_can[o] > 0)

    def _complete(self, a: int) -> None:
        k = self._busy[a]
        obs = self._obs
        obs[self._done_pos[a][k]] = 1.0
        obs[self._busy_pos[a][k]] = 0.0
        obs[self._busy_none[a]] = 1.0
        self._busy[a] = -1
        self._busy_end[a] = _INF
        self._n_done += 1
        if self._has_precedence:
            n_pred, rows, n_can = self._n_pred, self._mask_rows, self._n_can
            for s in self._succ[k]:
                n_pred[s] -= 1
                if n_pred[s] == 0:
                    for b in self._agents_of[s]:
                        rows[b][s + 1] = True
                        n_can[b] += 1

    def _end_folder(self) -> None:
        it = self._iter
        self._iteration_times[it] = self._clock - self._iter_start
        self._iteration_stress[it] = self._stress
        if it == self.iterations - 1:
            self._terminated = True
            return
        self._iter = it + 1
        self._op_row = self._op_times[it + 1]
        self._new_folder()
        self._consecutive_rests = 0
        self._iter_start = self._clock  # set again at the first assignment after rests
        if self.stress_cfg.rest_enabled:
            self._at_boundary = True

    def _check_action(self, action: Any) -> int | None:
        """The action as an int, a valid one drawn in its place (``resample``), or None for a
        forbidden action with ``invalid_action="terminate"`` (kept in ``_last_invalid``)."""
        if self._op_times is None:
            raise gym.error.ResetNeeded("FolderAssemblyEnv.step: call reset() before step()")
        if self._ended_invalid:
            raise gym.error.ResetNeeded("FolderAssemblyEnv.step: the episode ended on a forbidden "
                                        "action (info['invalid_action']); call reset()")
        if isinstance(action, (bool, np.bool_)):
            raise TypeError("FolderAssemblyEnv.step: action must be an integer (task index + 1, "
                            f"0 = rest or wait), got {action!r}")
        try:
            a = operator.index(action)
        except TypeError:
            arr = np.asarray(action)
            if arr.size != 1 or arr.dtype.kind not in "iu":
                raise TypeError("FolderAssemblyEnv.step: action must be an integer (task index "
                                f"+ 1, 0 = rest or wait), got {action!r}") from None
            a = int(arr.reshape(()))
        if a == 0:
            ok = self._rest_ok
        else:
            ok = 0 < a < self.A and self._mask_rows[self._agent][a]
        if ok:
            return a
        if self.invalid_action == "terminate":
            self._last_invalid = a
            return None
        if self._terminated:
            raise ValueError(f"FolderAssemblyEnv.step: the episode has terminated and got action "
                             f"{a}; a terminated episode only takes the placeholder action 0 (a "
                             "no-op); call reset() to start a new episode")
        if self.invalid_action == "resample":
            valid = np.flatnonzero(self.action_masks())
            return int(valid[self.np_random.integers(valid.size)])
        valid = np.flatnonzero(self.action_masks()).tolist()
        agent = ("cobot", "operator")[self._agent]
        raise ValueError(f"FolderAssemblyEnv.step: action {a} is not allowed by the action mask "
                         f"for the {agent} (0 = rest or wait, k = task index k-1); valid actions: {valid}")

    # ------------------------------------------------------------------ outputs
    def _observation(self) -> np.ndarray:
        obs = self._obs
        obs[self._stress_pos] = self._stress
        ap = self._agent_pos
        obs[ap] = 1.0 - self._agent
        obs[ap + 1] = self._agent
        if self._extended:
            clock, busy, start = self._clock, self._busy, self._busy_start
            e = self._elapsed_pos
            obs[e] = clock - start[COBOT] if busy[COBOT] >= 0 else _ZERO
            obs[e + 1] = clock - start[OPERATOR] if busy[OPERATOR] >= 0 else _ZERO
            obs[self._iter_clock_pos] = clock - self._iter_start
            obs[self._iter_index_pos] = _F32(self._iter) / self.iterations
            obs[self._boundary_pos] = self._at_boundary
        return obs.copy()

    def _info(self) -> dict[str, Any]:
        return {"action_mask": self.action_masks()}
