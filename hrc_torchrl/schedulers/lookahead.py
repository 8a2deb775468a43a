"""``rollout``: one-step Monte Carlo look-ahead over the ``dispatch`` rule (a rollout policy).

At a decision where the agent being decided for may start a common task, every candidate action
``a`` (each valid common task, plus the rule's own choice) is scored by simulating the rest of the
folder ``K`` times with :class:`~hrc_torchrl.schedulers.DispatchScheduler` (``replan``)
as the base policy::

    Q(s, a) ~ (1/K) sum_k  total time of [start a now, then dispatch]  under future draw k

The future draws use only what a controller knows (the scenario's operator model, the state):
the durations of the operator tasks not started yet are sampled afresh; the operator's task in
progress is sampled conditioned on having already run its elapsed minutes (``D | D > elapsed``,
by rejection); the cobot's task in progress ends at its start plus its fixed time. The sampled
durations of the folder being scheduled are never read. The same ``K`` draws serve every
candidate of a state (common random numbers), so the paired difference ``Q(s, a) - Q(s, base)``
is far less noisy than either estimate. The rule's action is replaced only by a candidate whose
mean paired difference is below ``-z`` times its standard error (``z = 0``: plain argmin); the
best such candidate is taken. Decisions without a valid common task keep the rule's action
(then only the order of the agent's own exclusive tasks is open, which does not change its load).

This is the classical rollout algorithm (Bertsekas, Tsitsiklis & Wu, 1997; Bertsekas,
*Rollout, Policy Iteration, and Distributed RL*, 2020): with exact Q-values the one-step
look-ahead of a base policy is never worse than the base policy. Its margin over ``dispatch`` is
therefore a measured lower bound on how much an online scheduler can gain over ``dispatch``
(the clairvoyant bound is the upper one): the headroom available to a learned policy.

Cost: each look-ahead decision simulates ``candidates * K`` continuations of up to ``T`` steps,
each step running the rule (``[M, T, 2^k]`` for ``k`` common tasks), in chunks of ``max_envs``
simulated envs. 40-50 min for 1000 folders with ``K = 64`` on the 2-core CPU machine, so it is
not in the evaluation's default scheduler list. ``rollout`` is for setup 1 only (one folder per
episode).

``rollout_hedged`` is the same look-ahead over ``dispatch_hedged``
(:class:`~hrc_torchrl.schedulers.adaptive.AdaptiveDispatchScheduler`, ``hedge=True``) with the
future drawn from what that rule believes about *this* operator: each of the ``K`` futures of a
state first draws the operator's task levels ``u + v + w_k + l_i`` from the rule's online pace
posterior (:meth:`~hrc_torchrl.problem.pace.PaceEstimate.sample_task_levels`, from the tasks it
saw end so far), then the task-level noise of the estimate's model. Where the operator is on a
task, a draw is kept only if that task runs past its elapsed minutes, and is redrawn whole
otherwise (levels too: a task still running makes a slower operator likelier). Every
continuation runs ``dispatch_hedged`` from a copy of the posterior, updated at its simulated
completions as the rule would be. On a population scenario these are draws from the posterior
predictive up to the estimate's own approximations (the learning offset at its mean over the
operators' experience; a completion known only to an interval entered at its conditional mean),
so ``rollout_hedged`` is one step of policy improvement over ``dispatch_hedged``: a measured
lower bound on what an online scheduler can gain over that rule. Models with interruptions are
not supported (the estimate moment-matches them; these draws would not). Each of its
continuation steps runs the hedged estimate: 74 min for 1000 folders with ``K = 64`` on one
thread of the 2-core CPU machine.

``rollout_hedged`` also runs on episodes of several folders of one operator (``shift``; not the
stress setup, whose rests and stress costs come after a folder's end): the posterior is the
rule's, carried across the folders so far, and each continuation ends when the folder of the
decision ends (:func:`~hrc_torchrl.sim.episodes.run_to_folder_end`), scoring a candidate by
that folder's end. In a shift that horizon leaves out what a candidate changes for the later
folders (what the estimate will have learnt from it), so there the look-ahead is an online
scheduler but no longer an exact policy-improvement step over the whole shift: a gain it
measures over ``dispatch_hedged`` is still a lower bound on the headroom, and finding none says
nothing about the value of that information.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from hrc_torchrl.errors import MAX_MINUTES, MIN_MINUTES
from hrc_torchrl.problem.assembly import COBOT, OPERATOR
from hrc_torchrl.problem.operator_models import OperatorTimeModel
from hrc_torchrl.problem.pace import PaceEstimate, PacePrior
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers import DispatchScheduler, Scheduler
from hrc_torchrl.schedulers.adaptive import AdaptiveDispatchScheduler, CompletionTracker
from hrc_torchrl.sim import HRCSchedulingEnv
from hrc_torchrl.sim.episodes import run_to_folder_end


class RolloutScheduler(Scheduler):
    """One-step Monte Carlo look-ahead over ``dispatch`` (see the module docstring).

    Args:
        operator_model: the scenario's operator time model (the distribution, not the draws).
        operator_means: expected operator durations ``[T]`` for the base rule (as ``dispatch``).
        samples: ``K``, simulated futures per state (>= 2: the gate needs a standard error).
        z: replace the rule's action only where the paired mean gain exceeds ``z`` standard
            errors (>= 0).
        seed: seeds the look-ahead's own generator, re-seeded at every :meth:`reset`.
        max_envs: simulated envs stepped at once (memory bound; at least ``samples``).
        max_tries: rejection draws for the operator's task in progress; where none exceeds the
            elapsed time the task is taken to end now (counted in ``conditional_fallbacks``).
    """

    name = "rollout"

    def __init__(self, operator_model: OperatorTimeModel, *,
                 operator_means: Sequence[float] | None = None, samples: int = 64,
                 z: float = 2.0, seed: int = 50_000, max_envs: int = 16384, max_tries: int = 128):
        for key, v, low in (("samples", samples, 2), ("max_envs", max_envs, samples),
                            ("max_tries", max_tries, 1), ("seed", seed, 0)):
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"rollout.{key}: expected an integer >= {low}, got {v!r}")
        if isinstance(z, bool) or not isinstance(z, int | float) or not z >= 0 or math.isinf(z):
            raise ValueError(f"rollout.z: expected a finite number >= 0, got {z!r}")
        self.model = operator_model
        self.operator_means = None if operator_means is None else list(operator_means)
        self.samples, self.z, self.seed = samples, float(z), int(seed)
        self.max_envs, self.max_tries = max_envs, max_tries
        #: totals over every reset: live decisions, decisions looked ahead, rule overridden,
        #: simulated continuations, in-progress draws that fell back to "ends now"
        self.counts = dict.fromkeys(("decisions", "looked_ahead", "switched", "rollouts",
                                     "conditional_fallbacks"), 0)

    def reset(self, env) -> None:
        self._check_env(env)
        super().reset(env)
        self.model.to(env.device)  # its draws go into env tensors
        self.base = self._base_rule()
        self.base.reset(env)
        self.gen = torch.Generator(device=env.device).manual_seed(self.seed)
        self._sims: dict[int, tuple[HRCSchedulingEnv, DispatchScheduler]] = {}

    def _check_env(self, env) -> None:
        """Refuse an env this look-ahead does not simulate: ``rollout`` is for setup 1 only."""
        if env.iterations != 1:
            raise ValueError(f"{self.name}: setup 1 only (one folder per episode), the env has "
                             f"{env.iterations} iterations")

    def _base_rule(self) -> DispatchScheduler:
        """The rule looked ahead over, for the scheduled env and for each simulation env."""
        return DispatchScheduler(operator_means=self.operator_means, name="dispatch")

    def run_info(self) -> dict:
        return {"samples": self.samples, "z": self.z, **self.counts}

    # ------------------------------------------------------------------ look-ahead
    def act(self, td: TensorDictBase) -> torch.Tensor:
        base = self.base.act(td)
        mask = td["action_mask"][:, 1:]
        live = ~self.env.state["terminated"]
        # a wait of the rule (action 0) is kept as it is: only task choices are looked ahead
        cand = mask & self.base.common & (live & (base > 0)).unsqueeze(-1)
        has_common = cand.any(-1)
        cand[has_common, (base[has_common] - 1).clamp(min=0)] = True  # the rule's own choice
        rows = (cand.sum(-1) > 1).nonzero().squeeze(-1)  # [n] states worth a look-ahead
        self.counts["decisions"] += int(live.sum())
        if rows.numel() == 0:
            return base
        q = self._q_values(rows, cand[rows])  # [n, T, K]
        n = rows.numel()
        base_col = base[rows] - 1
        diff = q - q[torch.arange(n, device=q.device), base_col].unsqueeze(1)
        gain, se = diff.mean(-1), diff.std(-1) / math.sqrt(self.samples)
        better = cand[rows] & (gain < 0) & (gain < -self.z * se)
        pick = torch.where(better, gain, torch.full_like(gain, math.inf)).argmin(-1) + 1
        switch = better.any(-1)
        action = base.clone()
        action[rows] = torch.where(switch, pick, base[rows])
        self.counts["looked_ahead"] += n
        self.counts["switched"] += int(switch.sum())
        return action

    def _q_values(self, rows: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
        """The clock when the current folder ends ``[n, T, K]`` (float64, minutes; 0 where
        ``cand [n, T]`` is False; in setup 1 the episode's total time) for every candidate of
        the states ``rows [n]`` under ``K`` shared future draws."""
        env, K = self.env, self.samples
        state = env.state.exclude("hidden", "log")[rows]  # what a controller knows
        n = rows.numel()
        busy_c, busy_o = state["busy"][:, COBOT], state["busy"][:, OPERATOR]
        start = state["busy_start"]
        elapsed = state["clock"] - start[:, OPERATOR]
        working = busy_o >= 0
        end_c = torch.where(busy_c >= 0, start[:, COBOT] + env.cobot_time[busy_c.clamp(min=0)],
                            torch.full_like(start[:, COBOT], math.inf))
        end_o = torch.full((n, K), math.inf, dtype=start.dtype, device=start.device)
        future, d = self._futures(rows, busy_o, elapsed)
        end_o[working] = start[working, OPERATOR].unsqueeze(-1) + d[working]
        pe, pa = cand.nonzero(as_tuple=True)  # (state, task) pairs
        q = torch.zeros(n, env.T, K, dtype=torch.float64, device=start.device)
        per = max(1, self.max_envs // K)
        for lo in range(0, pe.numel(), per):  # chunks of simulated envs, not episodes
            e, a = pe[lo:lo + per], pa[lo:lo + per]
            q[e, a] = self._simulate(rows[e], e, a, future, end_c, end_o)
        self.counts["rollouts"] += pe.numel() * K
        return q

    def _futures(self, rows: torch.Tensor, task: torch.Tensor, elapsed: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """``K`` futures of the envs ``rows [n]`` whose operator is on task ``task [n]`` (``-1``:
        idle) for ``elapsed [n]`` minutes: the unstarted tasks' durations ``[n, K, T]`` (here
        ``n * K`` draws of the operator model) and the task in progress's ``[n, K]`` (float32
        minutes, meaningless where idle; :meth:`_in_progress_draws`)."""
        n, K = rows.numel(), self.samples
        future = self.model.sample((n * K,), self.gen).view(n, K, -1)
        d = torch.zeros(n, K, dtype=elapsed.dtype, device=elapsed.device)
        working = task >= 0
        if bool(working.any()):
            d[working] = self._in_progress_draws(task[working], elapsed[working])
        return future, d

    def _in_progress_draws(self, task: torch.Tensor, elapsed: torch.Tensor) -> torch.Tensor:
        """``[m, K]`` durations of the operator's tasks in progress ``task [m]`` drawn from the
        model conditioned on exceeding ``elapsed [m]`` minutes (rejection, ``max_tries``)."""
        m, K = task.numel(), self.samples
        out = elapsed.unsqueeze(-1).expand(m, K).clone()
        todo = torch.ones(m, K, dtype=torch.bool, device=task.device)
        for _ in range(self.max_tries):
            ti, tk = todo.nonzero(as_tuple=True)
            if ti.numel() == 0:
                break
            draw = self.model.sample((ti.numel(),), self.gen).gather(
                1, task[ti].unsqueeze(-1)).squeeze(-1)
            ok = draw > elapsed[ti]
            out[ti[ok], tk[ok]] = draw[ok]
            todo[ti[ok], tk[ok]] = False
        self.counts["conditional_fallbacks"] += int(todo.sum())
        return out

    def _simulate(self, src: torch.Tensor, pos: torch.Tensor, action: torch.Tensor,
                  future: torch.Tensor, end_c: torch.Tensor, end_o: torch.Tensor) -> torch.Tensor:
        """The clock when the current folder ends ``[p, K]`` after starting task ``action [p]``
        in env ``src [p]`` of the scheduled batch (state ``pos [p]`` of the look-ahead), then
        following the rule."""
        K, p = self.samples, action.numel()
        sim, rule = self._sim(p * K)
        # the observable state only; the hidden durations are this look-ahead's own draws
        sim.state.update_(self.env.state.exclude("hidden", "log")[src.repeat_interleave(K)])
        pos = pos.repeat_interleave(K)
        k = torch.arange(K, device=pos.device).repeat(p)
        hidden = sim.state["hidden"]
        folder = sim.state["iter_index"].clone()  # the folder being looked ahead in
        hidden["op_times"][torch.arange(p * K, device=pos.device), folder] = future[pos, k]
        hidden["busy_end"][:, COBOT] = end_c[pos]
        hidden["busy_end"][:, OPERATOR] = end_o[pos, k]
        td = TensorDict({"action": action.repeat_interleave(K) + 1}, batch_size=[p * K],
                        device=sim.device)
        self._start_continuations(rule, sim, src.repeat_interleave(K), td["action"])
        td = sim.step(td)["next"]

        def policy(t: TensorDictBase) -> TensorDictBase:
            return t.set("action", rule.act(t))

        return run_to_folder_end(sim, policy, td, folder).double().view(p, K)

    def _start_continuations(self, rule: DispatchScheduler, sim: HRCSchedulingEnv,
                             src: torch.Tensor, action: torch.Tensor) -> None:
        """Before the first step of the continuations in ``sim`` (copies of the scheduled envs
        ``src``, about to take ``action``): ``dispatch`` keeps no state between decisions."""

    def _sim(self, size: int) -> tuple[HRCSchedulingEnv, DispatchScheduler]:
        """A simulation env of ``size`` envs (cached per size) and the rule bound to it."""
        if size not in self._sims:
            env = self.env
            problem = Problem(env.assembly, self.model, iterations=env.iterations,
                              stress=env.stress_cfg, waiting=env.wait_enabled)
            sim = HRCSchedulingEnv(problem, num_envs=size, device=env.device, seed=0)
            rule = self._base_rule()
            rule.reset(sim)
            self._sims[size] = (sim, rule)
        return self._sims[size]


class HedgedRolloutScheduler(RolloutScheduler):
    """``rollout_hedged``: the look-ahead over ``dispatch_hedged`` on ``prior``, its futures
    drawn from that rule's pace posterior (see the module docstring). The other arguments are
    :class:`RolloutScheduler`'s."""

    name = "rollout_hedged"

    def __init__(self, operator_model: OperatorTimeModel, prior: PacePrior, **kwargs):
        super().__init__(operator_model, **kwargs)
        self.prior = prior

    def _check_env(self, env) -> None:
        """Any number of folders per episode, but no stress setup (its rests and stress costs
        lie beyond the folder's end); no interruptions."""
        if env.stress_cfg.enabled:
            raise ValueError(f"{self.name}: the stress setup is not supported (its look-ahead "
                             f"ends at the folder's end, before the rests and stress costs)")
        if self.prior.delay > 0 or self.prior.outlier_rate > 0:
            raise ValueError(f"{self.name}: operator models with interruptions are not "
                             f"supported (the prior's mean delay is {self.prior.delay:g} min, "
                             f"its outlier rate {self.prior.outlier_rate:g}; expected 0)")

    def _base_rule(self) -> AdaptiveDispatchScheduler:
        return AdaptiveDispatchScheduler(self.prior, hedge=True, operator_means=self.operator_means,
                                         name="dispatch_hedged")

    def act(self, td: TensorDictBase) -> torch.Tensor:
        action = super().act(td)
        self.base.tracker.record(td["agent"], action)  # the action taken, not the rule's own
        return action

    def _futures(self, rows: torch.Tensor, task: torch.Tensor, elapsed: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """``K`` futures of the envs ``rows [n]`` drawn from the hedged rule's posterior
        predictive: each draw's task levels from the pace posterior, then every task's noise.
        Where the operator is on task ``task [n]`` (``-1``: idle) for ``elapsed [n]`` minutes,
        a draw is kept only if that task's duration exceeds them, and redrawn whole otherwise
        (its levels too: a task still running says the operator may be slower), up to
        ``max_tries``; past those it ends now (counted in ``conditional_fallbacks``).
        Returns the durations ``[n, K, T]`` and the task in progress's ``[n, K]`` (float32
        minutes; the latter meaningless where idle)."""
        pace, K = self.base.pace, self.samples
        base, sd = pace.prior.base, pace.prior.log_var.sqrt()  # on the env's device
        n, k = rows.numel(), task.clamp(min=0)

        def draw(r: torch.Tensor, samples: int) -> torch.Tensor:  # [m, samples, T] float32
            level = pace.sample_task_levels(r, samples, self.gen)  # [m, samples, T]
            z = torch.randn(level.shape, generator=self.gen, device=level.device,
                            dtype=level.dtype)  # NaN where the operator cannot work, as models
            d = torch.exp(base + level + sd * z).clamp(min=MIN_MINUTES, max=MAX_MINUTES)
            return d.to(torch.float32)

        future = draw(rows, K)
        now = elapsed.to(future.dtype).unsqueeze(-1).expand(n, K)
        todo = (task >= 0).unsqueeze(-1) & (future.gather(2, k.view(n, 1, 1).expand(n, K, 1))
                                            .squeeze(-1) <= now)
        for _ in range(self.max_tries):
            ti, tk = todo.nonzero(as_tuple=True)
            if ti.numel() == 0:
                break
            d = draw(rows[ti], 1)[:, 0]  # [m, T]
            ok = d.gather(1, k[ti].unsqueeze(-1)).squeeze(-1) > now[ti, tk]
            future[ti[ok], tk[ok]] = d[ok]
            todo[ti[ok], tk[ok]] = False
        self.counts["conditional_fallbacks"] += int(todo.sum())
        current = future.gather(2, k.view(n, 1, 1).expand(n, K, 1)).squeeze(-1)
        return future, torch.where(todo, now, current)

    def _start_continuations(self, rule: AdaptiveDispatchScheduler, sim: HRCSchedulingEnv,
                             src: torch.Tensor, action: torch.Tensor) -> None:
        """The simulated rule goes on from what the real one knows: its posterior, and a
        completion tracker that has seen ``action`` taken."""
        for name in PaceEstimate.FIELDS:
            getattr(rule.pace, name).copy_(getattr(self.base.pace, name)[src])
        rule.tracker = CompletionTracker(sim)
        rule.tracker.record(sim.state["agent"], action)
