"""Adaptive dispatching (docs/populations.md §4): ``dispatch`` re-planning on an online estimate
of *this* operator's pace (``dispatch_adaptive``), ``dispatch`` with a rest rule that
anticipates the next folder's stress (``dispatch_rest_ahead``), the per-folder clairvoyant
bound summed over an episode of several folders (:class:`FolderClairvoyant`), a reference
that is told the operator's true pace (:class:`PaceOracleDispatchScheduler`) and one that
explores to learn it sooner (:class:`ExploringDispatchScheduler`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from hrc_torchrl.problem.assembly import COBOT, OPERATOR
from hrc_torchrl.problem.pace import PaceEstimate, PacePrior
from hrc_torchrl.schedulers.bounds import Clairvoyant
from hrc_torchrl.schedulers.dispatch import DispatchScheduler
from hrc_torchrl.sim.makespan_estimate import PerEnvMakespanPotential, rests_ahead


class CompletionTracker:
    """Recovers the operator's completed durations from successive env states.

    A scheduler makes every assignment, so between two of its decisions the operator finishes at
    most the task it was on. The state shows the completion (the task no longer in progress); its
    time is the current clock, unless the cobot also finished exactly now (its end is known from
    its fixed time), in which case the operator may have finished earlier with nothing to do, and
    only the interval ``(previous decision, now]`` is known. :meth:`update` returns both kinds.
    """

    def __init__(self, env):
        self.env = env
        state = env.state
        self.cob = env.cobot_time  # [T] float32, the env's own values (same float32 sums)
        self.busy = state["busy"].clone()
        self.start = state["busy_start"].clone()
        self.clock = state["clock"].clone()
        self.iter = state["iter_index"].clone()

    def update(self) -> dict[str, torch.Tensor]:
        """What changed since the last :meth:`record`: ``done [N]`` bool (the operator finished
        ``task [N]`` started at ``start [N]``), ``exact [N]`` bool (its end is ``clock``),
        ``low`` / ``high [N]`` (bounds of its duration where not exact, minutes), ``new_folder
        [N]`` (folders ended since, 0 or 1) and ``new_episode [N]`` bool (the env was reset)."""
        state = self.env.state
        busy, start, clock, it = (state["busy"], state["busy_start"], state["clock"],
                                  state["iter_index"])
        new_episode = (clock < self.clock) | (it < self.iter)
        pb, ps = self.busy[:, OPERATOR], self.start[:, OPERATOR]
        done = (pb >= 0) & ((busy[:, OPERATOR] != pb) | (start[:, OPERATOR] != ps)
                            | (it != self.iter)) & ~new_episode
        cb = self.busy[:, COBOT]
        cob_end = self.start[:, COBOT] + torch.index_select(self.cob, 0, cb.clamp(min=0))
        cobot_now = (cb >= 0) & (cob_end == clock)
        high = (clock - ps).double()
        low = (self.clock - ps).double().clamp(min=0.0)
        return {"done": done, "task": pb.clone(), "exact": done & ~cobot_now, "low": low,
                "high": high, "new_folder": (it - self.iter).clamp(min=0) * ~new_episode,
                "new_episode": new_episode}

    def record(self, agent: torch.Tensor, action: torch.Tensor) -> None:
        """Remember the state of this decision, with the assignment ``action [N]`` to ``agent``
        about to be made (task ``action - 1`` starting now; 0: none)."""
        state = self.env.state
        self.busy.copy_(state["busy"])
        self.start.copy_(state["busy_start"])
        self.clock.copy_(state["clock"])
        self.iter.copy_(state["iter_index"])
        ar = torch.arange(self.busy.shape[0], device=self.busy.device)
        task = action > 0
        self.busy[ar[task], agent[task]] = action[task] - 1
        self.start[ar[task], agent[task]] = state["clock"][task]


class AdaptiveDispatchScheduler(DispatchScheduler):
    """``dispatch_adaptive``: the re-planning ``dispatch`` rule whose operator expected times are
    this operator's, from :class:`~hrc_torchrl.problem.pace.PaceEstimate` (prior: ``prior``,
    the population; updated at every operator completion read from the env state: done flags,
    start times, the clock; never ``state["hidden"]``), carried across the folders of an
    episode. A completion whose time is only known to an interval enters as the predictive's
    mean log-duration on that interval. The rest rule is ``dispatch``'s (``rest_ahead``: the
    anticipating one of :class:`RestAheadDispatchScheduler`).

    ``hedge=True`` (``dispatch_hedged``): candidates are ranked by the *expected* makespan under
    the estimate's predictive uncertainty (each remaining operator task's task-level variance
    and the pace's posterior variance) instead of the makespan of the expected times
    (:class:`~hrc_torchrl.sim.makespan_estimate.PerEnvMakespanPotential`, hedged): a split that
    lets the uncertain operator's end approach the cobot's is charged for the chance that it
    overruns. The ``obs_mode="hedged"`` planning fields are this estimate."""

    adapt = True

    def __init__(self, prior: PacePrior, *, rest_ahead: bool = False, hedge: bool = False,
                 operator_means: Sequence[float] | None = None, name: str = "dispatch_adaptive",
                 max_enum_common: int = 12):
        super().__init__("replan", rest_at_threshold=not rest_ahead, max_enum_common=max_enum_common,
                         operator_means=operator_means, name=name)
        self.prior = prior
        self.rest_ahead = rest_ahead
        self.hedge = bool(hedge)

    def reset(self, env) -> None:
        super().reset(env)
        k = len(env.assembly.common_tasks)
        self.estimate = PerEnvMakespanPotential(env, self.mu.tolist(), max_common=max(k, 1))
        self.pace = PaceEstimate(self.prior, env.num_envs, device=env.device)
        self.tracker = CompletionTracker(env)

    def _observe(self) -> None:
        c = self.tracker.update()
        pace = self.pace
        pace.reset(c["new_episode"])
        dur = torch.where(c["exact"], c["high"], torch.exp(pace.interval_log_mean(
            c["task"], c["low"], c["high"])))
        pace.observe(c["done"], c["task"], dur)
        pace.end_folder(c["new_folder"] > 0)

    def act(self, td: TensorDictBase) -> torch.Tensor:
        if self.adapt:
            self._observe()
            self._follow()
        action = super().act(td)
        if self.rest_ahead:
            action = torch.where(self._rest_ahead(td), torch.zeros_like(action), action)
        self.tracker.record(td["agent"], action)
        return action

    def _follow(self) -> None:
        """Give the makespan estimate the expected times (and, hedged, the uncertainty) that this
        rule plans on: the pace estimate's."""
        self.estimate.follow(self.pace, self.hedge)

    def _rest_ahead(self, td: TensorDictBase) -> torch.Tensor:
        """[N] bool: at a boundary where rest is valid, the anticipating rest rule
        (:func:`~hrc_torchrl.sim.makespan_estimate.rests_ahead`) on Λ and the next folder's
        expected stress gain under this rule's expected times
        (:meth:`~hrc_torchrl.sim.makespan_estimate.MakespanPotential.stress_gain`)."""
        env = self.env
        if not env.stress_cfg.rest_enabled:
            return torch.zeros(td.batch_size, dtype=torch.bool, device=td.device)
        stress = td["observation"][:, env.obs_layout["stress"]].squeeze(-1).double()
        rest = rests_ahead(stress, self.estimate.stress_gain(env.stress_cfg),
                           env.stress_cfg.threshold)
        return env.at_boundary & td["action_mask"][:, 0] & rest


class PaceOracleDispatchScheduler(AdaptiveDispatchScheduler):
    """A reference, not an online scheduler: ``dispatch`` re-planning on the expected times of
    the operator's *true* levels, ``u + w_k + v + L`` of each folder and task (``level [E, I,
    T]``, log scale, from
    :meth:`~hrc_torchrl.problem.operator_models.PopulationTimeModel.sample_with_levels`; env row
    ``e`` works the folders of level row ``e``). It knows who it works with (operator, its task
    profile, day, learning) but not the task-level noise, so its margin over ``dispatch`` is what any
    estimate of the operator's pace can win at most under the certainty-equivalent rule
    (``hedge=True``: under the hedged one, with the task-level variance only)
    (``benchmarks/pace_headroom.py``). Not in the registry: it reads what a controller cannot."""

    def __init__(self, prior: PacePrior, level: torch.Tensor, *, hedge: bool = False,
                 operator_means: Sequence[float] | None = None, name: str = "dispatch_pace_oracle"):
        super().__init__(prior, hedge=hedge, operator_means=operator_means, name=name)
        if level.dim() != 3:
            raise ValueError(f"{name}: level must be [episodes, iterations, tasks], got "
                             f"{tuple(level.shape)}")
        self.level = level.to(torch.float64)

    def reset(self, env) -> None:
        if tuple(self.level.shape) != (env.num_envs, env.iterations, env.T):
            raise ValueError(f"{self.name}: level is {tuple(self.level.shape)}, the env runs "
                             f"{env.num_envs} episodes of {env.iterations} folders")
        super().reset(env)
        self.level = self.level.to(env.device)

    def act(self, td: TensorDictBase) -> torch.Tensor:
        it = self.env.state["iter_index"].clamp(max=self.env.iterations - 1)
        n = it.shape[0]
        level = self.level[torch.arange(n, device=it.device), it]  # [N, T] this folder's levels
        level = level.nan_to_num(0.0)
        mu = self.prior.expected(level, torch.zeros_like(level))
        if self.hedge:  # the task-level noise only: the pace is known
            self.estimate.set_means(mu, self.prior.task_variance(mu), torch.zeros_like(it,
                                    dtype=torch.float64))
        else:
            self.estimate.set_means(mu)
        return DispatchScheduler.act(self, td)


class ExploringDispatchScheduler(AdaptiveDispatchScheduler):
    """A reference for the value of exploring, not a registry entry: ``dispatch_hedged`` that
    plans on expected times chosen to *learn* the operator's task profile ``w`` sooner, at some
    cost now (``benchmarks/pace_headroom.py --explore-sample / --explore-optimism``). The
    estimate itself is ``dispatch_hedged``'s, updated from the same completions.

    - ``explore="sample"``: posterior sampling (Thompson sampling, one draw per folder and env):
      at each folder's first decision a profile ``w~`` is drawn from the estimate's posterior
      (:meth:`~hrc_torchrl.problem.pace.PaceEstimate.sample_state`), and the folder is planned
      as if the task levels were the folder level's posterior mean plus ``w~``: the operator gets
      the tasks it *may* be fast at, and its completions say whether it is. The hedge keeps the
      task-level noise and the level's uncertainty, not the profile's (the draw stands for it).
    - ``explore="optimism"``: optimism under uncertainty, at every decision: each task's level
      is its posterior mean minus ``kappa`` times its posterior sd beyond the folder level's (the
      profile's uncertainty: large for tasks the operator has rarely done); variances as
      ``dispatch_hedged``'s. ``kappa = 0`` is ``dispatch_hedged`` (tested).

    ``seed``: the draws' generator (re-seeded at every :meth:`reset`)."""

    EXPLORE = ("sample", "optimism")

    def __init__(self, prior: PacePrior, *, explore: str, kappa: float = 1.0, seed: int = 0,
                 operator_means: Sequence[float] | None = None, name: str | None = None):
        if explore not in self.EXPLORE:
            raise ValueError(f"ExploringDispatchScheduler: explore must be one of "
                             f"{list(self.EXPLORE)}, got {explore!r}")
        if not kappa >= 0.0:
            raise ValueError(f"ExploringDispatchScheduler: kappa must be >= 0, got {kappa!r}")
        label = "posterior sample" if explore == "sample" else f"optimism {kappa:g}"
        super().__init__(prior, hedge=True, operator_means=operator_means,
                         name=name or f"dispatch_hedged (explore: {label})")
        self.explore, self.kappa, self.seed = explore, float(kappa), int(seed)

    def reset(self, env) -> None:
        super().reset(env)
        self.gen = torch.Generator(device=env.device).manual_seed(self.seed)
        self.profile = torch.zeros(env.num_envs, env.T, dtype=torch.float64, device=env.device)
        self.drawn_for = torch.full((env.num_envs,), -1, dtype=torch.long, device=env.device)
        self.clock = torch.full((env.num_envs,), torch.inf, device=env.device)

    def _follow(self) -> None:
        pace, prior = self.pace, self.prior
        mean, var = pace.theta()  # [N] the folder level's posterior
        if self.explore == "sample":
            # a fresh draw where a folder starts (another folder index, or the clock went back:
            # a new episode)
            folder, clock = self.env.state["iter_index"], self.env.state["clock"]
            new = (folder != self.drawn_for) | (clock < self.clock)
            if bool(new.any()):
                rows = new.nonzero().squeeze(-1)
                self.profile[rows] = pace.sample_state(rows, 1, self.gen)[:, 0, 2:]
            self.drawn_for, self.clock = folder.clone(), clock.clone()
            level = mean.unsqueeze(-1) + self.profile  # [N, T]
            mu = prior.expected(level, var.unsqueeze(-1).expand_as(level))
            task_var = prior.task_variance(mu)
        else:
            mean_k, var_k = pace.task_theta()  # [N, T]
            profile_var = (var_k - var.unsqueeze(-1)).clamp(min=0.0)
            mu = prior.expected(mean_k - self.kappa * profile_var.sqrt(), var_k)
            task_var = prior.task_variance(mu, profile_var)
        self.estimate.set_means(mu, task_var, torch.expm1(var))


class FolderClairvoyant(Clairvoyant):
    """The clairvoyant bound of a shift: for episodes of several folders with nothing carried between
    them but the operator (no stress, no rest: an iteration starts when the previous one ends),
    the sum over the episode's folders of each folder's clairvoyant optimum, a lower bound on
    any scheduler's total time. :meth:`solve` takes ``[E, I, T]``."""

    name = "clairvoyant_folders"  # not a registry entry: the evaluation lists one bound

    def solve(self, assembly, op_times: torch.Tensor):
        episodes, folders, tasks = op_times.shape
        ms, opt = super().solve(assembly, op_times.reshape(episodes * folders, 1, tasks))
        return ms.reshape(episodes, folders).sum(1), opt.reshape(episodes, folders).all(1)


class RestAheadDispatchScheduler(AdaptiveDispatchScheduler):
    """``dispatch_rest_ahead`` (stress setup): ``dispatch`` on the population's expected times
    (the same as ``dispatch``'s, no adaptation) with the anticipating rest rule: at a boundary,
    rest while Λ plus the next folder's expected stress gain (λ × the expected stressing work of
    the best split) would reach Λ*."""

    adapt = False

    def __init__(self, prior: PacePrior, *, operator_means: Sequence[float] | None = None,
                 name: str = "dispatch_rest_ahead"):
        super().__init__(prior, rest_ahead=True, operator_means=operator_means, name=name)
