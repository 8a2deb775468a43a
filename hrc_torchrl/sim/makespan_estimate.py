"""Certainty-equivalent makespan estimates from the env state, for reward shaping and dispatching.

:class:`MakespanPotential` estimates, for every env of a batch, how many minutes of the episode
are left if every remaining operator task takes its *expected* duration and the remaining common
tasks are split optimally between the agents (a load-balance estimate: precedence is ignored).
It reads only state a real controller has (done / in-progress tasks, start times, the clock) and
the operator's expected durations, never the sampled ones.

Used as the potential Φ(s) = -(estimated minutes left) of potential-based reward shaping
(Ng, Harada & Russell, 1999): the env adds Φ(s') - Φ(s) to every reward (``reward.shaping=
makespan``). With γ = 1, Φ(terminal) = 0 and one fixed initial state, the shaped return of *any*
policy is its unshaped return minus the constant Φ(s_0), so the ranking of policies, and the
optimal policy, are unchanged; only the learning signal is denser (the one-step shaped reward of
an action is already its effect on the estimated makespan).

:meth:`MakespanPotential.candidate_left` is the same estimate after each candidate assignment:
the ``dispatch`` baseline's rule (take the least), and the ``obs_mode="planning"`` features;
:meth:`MakespanPotential.wait_left` the estimate after a wait (docs/waiting.md).
:class:`PerEnvMakespanPotential` is the same with the operator's expected times per env and,
*hedged*, the expected makespan under the operator's predictive uncertainty
(:func:`expected_max`) instead of the makespan of the expected times.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from hrc_torchrl.problem.assembly import COBOT, OPERATOR


def split_masks(k: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Every subset of ``k`` items as a 0/1 float64 matrix ``[2^k, k]`` (row m = bits of m)."""
    m = torch.arange(1 << k, device=device)
    return ((m.unsqueeze(-1) >> torch.arange(k, device=device)) & 1).double()


def tie_break_rank(durations: torch.Tensor, exclusive: torch.Tensor) -> torch.Tensor:
    """The dispatching rules' tie-break ``[2, T]`` (per deciding agent, per task): 2 for a task
    only one agent may do, plus the agent's (expected) duration ``durations [2, T]`` over the
    longest of either agent (in [0, 1]). Larger first: exclusive tasks, then the longest.
    ``exclusive [T]`` is 0/1; the result has ``durations``' dtype."""
    return 2.0 * exclusive + durations / durations.max().clamp(min=1e-9)


def rests_ahead(stress: torch.Tensor, gain: torch.Tensor, threshold: float) -> torch.Tensor:
    """The anticipating rest rule (``dispatch_rest_ahead``; docs/populations.md §4), bool like
    ``stress``: at a folder boundary, rest while Λ plus the next folder's expected stress gain
    would reach Λ* = ``threshold`` (``stress + gain >= threshold``); where even Λ = 0 would
    reach it (``gain >= threshold``), the reactive rule instead (rest while Λ ≥ Λ*). ``stress``
    and ``gain`` broadcast together (any float dtype). Written with ``&`` / ``|`` rather than a
    ``where`` on booleans, which ONNX Runtime does not implement (the exported residual holds
    this rule)."""
    ahead = gain < threshold
    return (ahead & (stress + gain >= threshold)) | (~ahead & (stress >= threshold))


class MakespanPotential:
    """Estimated minutes left ``[N]`` (float64) of the episode of each env of ``env``.

    With ``c`` the cobot's times, ``mu`` the operator's expected times, ``F`` each agent's
    expected free time (the cobot's exact, from its fixed times; the operator's
    ``max(start + mu, now)`` for its task in progress), ``L`` its remaining exclusive work and
    ``R`` the unstarted common tasks of the current iteration::

        left(s) = min over S ⊆ R of max(F_c + L_c + sum_{R \\ S} c,  F_o + L_o + sum_S mu) - now
                  + (iterations still to start) * C

    where ``C`` = ``left`` of a fresh iteration (nothing done, both agents free). ``left`` is 0
    exactly at termination. Cost: ``[N, 2^k]`` for ``k`` common tasks (``max_common`` caps k).
    """

    def __init__(self, env, operator_means: Sequence[float], max_common: int = 12):
        T = env.T
        if len(operator_means) != T:
            raise ValueError(f"MakespanPotential: operator_means has {len(operator_means)} "
                             f"entries, the assembly {T} tasks")
        dev = env.device
        self.env = env
        self.cob = env.cobot_time.double()  # [T], 0 where the cobot cannot work
        mu = torch.tensor(list(operator_means), dtype=torch.float64, device=dev)
        self.mu = torch.nan_to_num(mu, nan=0.0)  # [T], 0 where the operator cannot work
        feas = env.feasible  # [2, T]
        common = feas[COBOT] & feas[OPERATOR]
        self.excl_c = (feas[COBOT] & ~common).double() * self.cob  # [T]
        self.excl_o = (feas[OPERATOR] & ~common).double() * self.mu  # [T]
        self.common_idx = common.nonzero().squeeze(-1)
        k = self.common_idx.numel()
        if k > max_common:
            raise ValueError(f"MakespanPotential: {k} common tasks exceed max_common={max_common} "
                             f"(2^k splits are enumerated)")
        self.bits = split_masks(k, dev)  # [2^k, k]
        self._not_self = 1.0 - torch.eye(T, dtype=torch.float64, device=dev)[:, self.common_idx]
        all_common = torch.ones(1, k, dtype=torch.float64, device=dev)
        fresh = self._best_split(self.excl_c.sum().view(1), self.excl_o.sum().view(1), all_common)
        self.fresh_iteration = float(fresh)  # C, minutes

    def _best_split(self, load_c: torch.Tensor, load_o: torch.Tensor,
                    common_left: torch.Tensor) -> torch.Tensor:
        """min over splits S of the common tasks still to do (``common_left [*B, k]``, 0/1) of
        max(load_c + their cobot times outside S, load_o + their operator times in S): ``[*B]``."""
        c_w = common_left * self.cob[self.common_idx]
        o_w = common_left * self.mu[self.common_idx]
        cob_sum = c_w.sum(-1, keepdim=True) - c_w @ self.bits.T  # [*B, 2^k]
        op_sum = o_w @ self.bits.T
        return torch.maximum(load_c.unsqueeze(-1) + cob_sum,
                             load_o.unsqueeze(-1) + op_sum).min(-1).values

    def free_times(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Expected free times ``[N]`` (minutes, float64) of the cobot and the operator."""
        state = self.env.state
        t = state["clock"].double()
        busy, start = state["busy"], state["busy_start"]
        bc, bo = busy[:, COBOT], busy[:, OPERATOR]
        fc = torch.where(bc >= 0, start[:, COBOT].double() + self.cob[bc.clamp(min=0)], t)
        fo = torch.where(bo >= 0, torch.maximum(start[:, OPERATOR].double()
                                                + self._operator_mean(bo.clamp(min=0)), t), t)
        return fc, fo

    def _operator_mean(self, task: torch.Tensor) -> torch.Tensor:
        """The operator's expected duration ``[N]`` (minutes) of task index ``task [N]``."""
        return self.mu[task]

    def __call__(self) -> torch.Tensor:
        env, state = self.env, self.env.state
        fc, fo = self.free_times()
        rem = (~state["done"] & ~state["in_progress"]).double()  # [N, T] unstarted tasks
        end = self._best_split(fc + rem @ self.excl_c, fo + rem @ self.excl_o,
                               rem[:, self.common_idx])
        left = end - state["clock"].double()
        to_start = (env.iterations - 1 - state["iter_index"]).double()
        return torch.where(state["terminated"], torch.zeros_like(left),
                           left + to_start * self.fresh_iteration)

    def candidate_left(self, agent: torch.Tensor, valid: torch.Tensor | None = None
                       ) -> torch.Tensor:
        """Estimated minutes left ``[N, T]`` (float64) if ``agent [N]`` (idle, being decided for)
        starts task ``j`` now, for every ``j`` (meaningful where the assignment is valid;
        ``valid [N, T]``, if given, says where that is, and other entries may then be anything:
        :class:`PerEnvMakespanPotential` computes only the valid ones).

        The deciding agent's free time becomes ``now + d_j`` (its own duration of ``j``: the
        cobot's time or the operator's expectation); ``j`` leaves the remaining work (exclusive
        or common) and the rest is split as in :meth:`__call__`."""
        env, state = self.env, self.env.state
        N = env.num_envs
        t = state["clock"].double().view(N, 1)
        fc, fo = self.free_times()
        rem = (~state["done"] & ~state["in_progress"]).double()  # [N, T]
        lc, lo = (rem @ self.excl_c).view(N, 1), (rem @ self.excl_o).view(N, 1)
        is_cobot = (agent == COBOT).view(N, 1)
        # each agent's committed end after assigning j: [N, T]
        commit_c = torch.where(is_cobot, t + self.cob - self.excl_c + lc, fc.view(N, 1) + lc)
        commit_o = torch.where(is_cobot, fo.view(N, 1) + lo, t + self.mu - self.excl_o + lo)
        rc = rem[:, self.common_idx].unsqueeze(1) * self._not_self  # [N, T(j), k] left after j
        end = self._best_split(commit_c, commit_o, rc)
        to_start = (env.iterations - 1 - state["iter_index"]).double().view(N, 1)
        return end - t + to_start * self.fresh_iteration

    def operator_share(self) -> torch.Tensor:
        """The operator's load ``[N]`` (minutes) in the best split of a fresh iteration
        (certainty-equivalent; here the same for every env)."""
        c = self.cob[self.common_idx]
        cob_load = self.excl_c.sum() + c.sum() - c @ self.bits.T  # [2^k]
        op_load = self.excl_o.sum() + self.mu[self.common_idx] @ self.bits.T  # [2^k]
        best = torch.maximum(cob_load, op_load).argmin()
        return op_load[best].expand(self.env.num_envs)

    def stress_gain(self, stress) -> torch.Tensor:
        """The next folder's expected stress gain ``[N]`` (float64) under the stress setup
        ``stress`` (:class:`~hrc_torchrl.problem.settings.StressConfig`): λ × its expected
        stressing work, the operator's load in the best split (:meth:`operator_share`) and, with
        ``source="both"``, the cobot's work too."""
        work = self.operator_share()
        if stress.source == "both":
            work = work + self.cob.sum()
        return stress.rate * work

    def wait_left(self, agent: torch.Tensor) -> torch.Tensor:
        """Estimated minutes left ``[N]`` (float64) if ``agent [N]`` (idle, being decided for)
        waits until the other agent's expected free time and the remaining work is then split
        optimally: as :meth:`__call__` with the waiting agent's free time set to the other's
        (meaningful where the other agent is busy). Waiting is worth it where this is less than
        every :meth:`candidate_left` of a valid task: the tasks available now are better left to
        the other agent, or to later."""
        env, state = self.env, self.env.state
        fc, fo = self.free_times()
        free = torch.where(agent == COBOT, fo, fc)  # both agents free at the other's free time
        rem = (~state["done"] & ~state["in_progress"]).double()  # [N, T] unstarted tasks
        end = self._best_split(free + rem @ self.excl_c, free + rem @ self.excl_o,
                               rem[:, self.common_idx])
        to_start = (env.iterations - 1 - state["iter_index"]).double()
        return end - state["clock"].double() + to_start * self.fresh_iteration


def expected_max(c: torch.Tensor, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """``E[max(c, X)]`` for ``X ~ N(mean, var)`` and a constant ``c`` (broadcast, float64;
    ``var >= 0``): ``c + (mean - c) Phi(f) + sd phi(f)`` with ``f = (mean - c) / sd``. At
    ``var = 0`` (``sd`` floored at 1e-12, so ``f`` is +-inf or 0) this is ``max(c, mean)``; it is
    never below it (Jensen)."""
    sd = var.sqrt().clamp(min=1e-12)
    gap = mean - c
    f = gap / sd
    return c + gap * torch.special.ndtr(f) + sd * torch.exp(-0.5 * f * f) * _INV_SQRT_2PI


_INV_SQRT_2PI = 0.3989422804014327


class PerEnvMakespanPotential(MakespanPotential):
    """:class:`MakespanPotential` with the operator's expected times per env, ``mu [N, T]``
    (minutes, 0 where the operator cannot work), set by :meth:`set_means` whenever they change
    (an online estimate of this operator's pace: ``obs_mode="adaptive"``, ``dispatch_adaptive``).
    ``operator_means [T]`` are the initial values of every env (and :attr:`mu`, used for
    tie-breaks); the cobot's times are the env's.

    **Hedged** (``set_means`` given ``task_var`` and ``shared``): the estimate of a split is the
    *expected* end ``E[max(C, O)]`` instead of ``max(C, E[O])``, with the cobot's end ``C``
    exact and the operator's end ``O`` normal, of mean its committed end plus its share and of
    variance ``sum_k task_var_k`` over the unstarted operator tasks of the split (independent
    task-level noise) plus ``shared * (O - now)^2`` (the pace, shared by all its tasks, known to
    a relative variance ``shared``). A split that loads the uncertain operator up to the cobot's
    end is then charged for the chance that it overruns, which the certainty-equivalent estimate
    ignores; the best split is still chosen by enumeration. The task in progress adds no
    variance (its end is ``max(start + mu, now)`` as before)."""

    def __init__(self, env, operator_means: Sequence[float], max_common: int = 12):
        super().__init__(env, operator_means, max_common=max_common)
        self._op_excl = (env.feasible[OPERATOR] & ~env.feasible[COBOT]).double()  # [T]
        self.set_means(self.mu.expand(env.num_envs, -1))

    def set_means(self, mu: torch.Tensor, task_var: torch.Tensor | None = None,
                  shared: torch.Tensor | None = None) -> None:
        """Per-env operator expected times ``mu [N, T]`` (minutes); hedged (see the class
        docstring) with ``task_var [N, T]`` (minutes^2, each task's variance given the pace) and
        ``shared [N]`` (the pace's relative variance), certainty-equivalent without them."""
        if (task_var is None) != (shared is None):
            raise ValueError("set_means: task_var and shared go together (both or neither)")
        self.mu_n = mu.to(torch.float64)
        self.excl_o_n = self._op_excl * self.mu_n  # [N, T]
        self.mu_common = self.mu_n[:, self.common_idx]  # [N, k]
        n = self.mu_n.shape[0]
        self.hedged = task_var is not None
        if self.hedged:
            self.var_n = task_var.to(torch.float64)  # [N, T]
            self.excl_var_n = self._op_excl * self.var_n
            self.var_common = self.var_n[:, self.common_idx]  # [N, k]
            self.shared = shared.to(torch.float64)  # [N]
        every = torch.ones(n, self.common_idx.numel(), dtype=torch.float64, device=mu.device)
        hedge = (self.excl_var_n.sum(-1), self.var_common,
                 torch.zeros(n, dtype=torch.float64, device=mu.device), self.shared
                 ) if self.hedged else ()
        self.fresh_n = self._split(self.excl_c.sum().expand(n), self.excl_o_n.sum(-1), every,
                                   self.mu_common, *hedge)  # [N] minutes of a fresh iteration

    def follow(self, pace, hedged: bool) -> None:
        """:meth:`set_means` from a :class:`~hrc_torchrl.problem.pace.PaceEstimate` ``pace``:
        its expected durations, and with ``hedged`` its predictive uncertainty too."""
        self.set_means(*(pace.predictive() if hedged else (pace.expected(),)))

    def _split(self, load_c, load_o, common_left, mu_common, var_o=None, var_common=None,
               now=None, shared=None) -> torch.Tensor:
        """:meth:`MakespanPotential._best_split` with the operator's times ``mu_common``
        broadcast against ``common_left [*B, k]``; hedged where ``var_o`` (the variance of the
        operator's committed work, ``[*B]``), ``var_common`` (its common tasks', like
        ``mu_common``), ``now`` and ``shared`` (``[*B]``) are given."""
        c_w = common_left * self.cob[self.common_idx]
        o_w = common_left * mu_common
        cob_sum = c_w.sum(-1, keepdim=True) - c_w @ self.bits.T
        op_sum = o_w @ self.bits.T
        end_c, end_o = load_c.unsqueeze(-1) + cob_sum, load_o.unsqueeze(-1) + op_sum
        if var_o is None:
            return torch.maximum(end_c, end_o).min(-1).values
        var = var_o.unsqueeze(-1) + (common_left * var_common) @ self.bits.T \
            + shared.unsqueeze(-1) * (end_o - now.unsqueeze(-1)).clamp(min=0.0) ** 2
        return expected_max(end_c, end_o, var).min(-1).values

    def operator_share(self) -> torch.Tensor:
        """The operator's load ``[N]`` (minutes) in the best split of a fresh iteration
        (certainty-equivalent)."""
        c = self.cob[self.common_idx]
        cob_load = self.excl_c.sum() + c.sum() - c @ self.bits.T  # [2^k]
        op_load = self.excl_o_n.sum(-1, keepdim=True) + self.mu_common @ self.bits.T  # [N, 2^k]
        best = torch.maximum(cob_load, op_load).argmin(-1, keepdim=True)
        return op_load.gather(1, best).squeeze(-1)

    def _operator_mean(self, task: torch.Tensor) -> torch.Tensor:
        return self.mu_n.gather(1, task.unsqueeze(-1)).squeeze(-1)  # each env's own estimate

    def _left_from(self, load_c, load_o) -> torch.Tensor:
        env, state = self.env, self.env.state
        rem = (~state["done"] & ~state["in_progress"]).double()
        now = state["clock"].double()
        hedge = ((rem * self.excl_var_n).sum(-1), self.var_common, now,
                 self.shared) if self.hedged else ()
        end = self._split(load_c + rem @ self.excl_c, load_o + (rem * self.excl_o_n).sum(-1),
                          rem[:, self.common_idx], self.mu_common, *hedge)
        to_start = (env.iterations - 1 - state["iter_index"]).double()
        return end - now + to_start * self.fresh_n

    def __call__(self) -> torch.Tensor:
        fc, fo = self.free_times()
        left = self._left_from(fc, fo)
        return torch.where(self.env.state["terminated"], torch.zeros_like(left), left)

    def wait_left(self, agent: torch.Tensor) -> torch.Tensor:
        fc, fo = self.free_times()
        free = torch.where(agent == COBOT, fo, fc)
        return self._left_from(free, free)

    def candidate_left(self, agent: torch.Tensor, valid: torch.Tensor | None = None
                       ) -> torch.Tensor:
        """As :meth:`MakespanPotential.candidate_left`, per env's operator estimate (hedged where
        set), computed on the ``M`` entries of ``valid [N, T]`` only (bool; default every entry)
        as ``[M]`` rows, the others ``inf``: about a third of the work where a third of the tasks
        is valid, the typical case."""
        env, state = self.env, self.env.state
        N = env.num_envs
        if valid is None:
            valid = torch.ones(N, env.T, dtype=torch.bool, device=state["clock"].device)
        # [M] env and task of each valid entry (on CUDA a host sync, as the env's action check)
        row, j = valid.nonzero(as_tuple=True)
        t = state["clock"].double()[row]
        fc, fo = self.free_times()
        rem = (~state["done"] & ~state["in_progress"]).double()  # [N, T]
        lc = (rem @ self.excl_c)[row]
        lo = (rem * self.excl_o_n).sum(-1)[row]
        is_cobot = (agent == COBOT)[row]
        commit_c = torch.where(is_cobot, t + self.cob[j] - self.excl_c[j] + lc, fc[row] + lc)
        commit_o = torch.where(is_cobot, fo[row] + lo,
                               t + self.mu_n[row, j] - self.excl_o_n[row, j] + lo)
        rc = rem[row][:, self.common_idx] * self._not_self[j]  # [M, k] left after j
        hedge = ()
        if self.hedged:
            vo = (rem * self.excl_var_n).sum(-1)[row]
            commit_v = torch.where(is_cobot, vo, vo + self.var_n[row, j] - self.excl_var_n[row, j])
            hedge = (commit_v, self.var_common[row], t, self.shared[row])
        end = self._split(commit_c, commit_o, rc, self.mu_common[row], *hedge)
        to_start = (env.iterations - 1 - state["iter_index"]).double()[row]
        out = torch.full((N, env.T), torch.inf, dtype=torch.float64, device=valid.device)
        out[row, j] = end - t + to_start * self.fresh_n[row]
        return out
