"""Running schedulers on common random numbers (docs/model.md §6).

Every function takes the typed :class:`~hrc_torchrl.problem.problem.Problem` (never a config).
The evaluation folders are sampled once (:func:`sample_folders`: ``[E, I, T]`` operator times
from the problem's operator model with a ``torch.Generator`` seeded by the evaluation seed). Every
scheduler then gets its own env (the wait action for open-loop lists, ``scheduler.waiting``;
the ``obs_mode`` a learned policy was trained on) with ``num_envs = E`` whose operator model replays those times
(:class:`~hrc_torchrl.problem.operator_models.OperatorTimeBank`), is reset once and runs every episode to termination
(:func:`run_scheduler`), so all schedulers see identical folders and every comparison is paired.

Episodes end at different steps; a terminated env takes the placeholder action 0 as a no-op
(reward 0, state frozen), so the batch is stepped until every episode has terminated and the
final ``td["episode"]`` holds every episode's statistics.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from hrc_torchrl.problem.operator_models import OperatorTimeBank, expected_durations
from hrc_torchrl.problem.operator_models import sample_folders as draw_folders
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers import Clairvoyant, Scheduler
from hrc_torchrl.sim import HRCSchedulingEnv
from hrc_torchrl.sim.episodes import run_to_termination


@dataclass
class EpisodeResults:
    """Per-folder results of one scheduler (numpy, minutes); ``optimal`` only for a bound."""

    name: str
    total_time: np.ndarray  # [E]
    iteration_times: np.ndarray | None = None  # [E, I]
    iteration_stress: np.ndarray | None = None  # [E, I]
    num_rests: np.ndarray | None = None  # [E]
    num_steps: np.ndarray | None = None  # [E]
    steps_above_threshold: np.ndarray | None = None  # [E]
    returns: np.ndarray | None = None  # [E], sum of the env's rewards
    optimal: np.ndarray | None = None  # [E] bool (bound)
    op_times: torch.Tensor | None = None  # [E, I, T] the env's times after the reset (CRN check)
    wall_s: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def is_policy(self) -> bool:
        return self.returns is not None


def sample_folders(problem: Problem, episodes: int, seed: int) -> torch.Tensor:
    """Operator times ``[E, I, T]`` float32 (minutes, on the CPU) for the evaluation, from the
    problem's operator model (``I = problem.iterations``)."""
    return draw_folders(problem.operator_model, episodes, problem.iterations, seed).cpu()


def with_obs_mode(problem: Problem, obs_mode: str | None) -> Problem:
    """``problem`` with observation layout ``obs_mode`` (None: unchanged); the makespan estimate's
    expected means are added when the new layout needs them (``planning``)."""
    if obs_mode is None or obs_mode == problem.obs_mode:
        return problem
    means = problem.expected_means
    if means is None and obs_mode == "planning":
        means = tuple(expected_durations(problem.operator_model))
    return dataclasses.replace(problem, obs_mode=obs_mode, expected_means=means)


def make_eval_env(problem: Problem, scheduler, times: torch.Tensor, *,
                  log_schedule: bool = False, device: str = "cpu") -> HRCSchedulingEnv:
    """The env for ``scheduler`` replaying ``times [E, I, T]`` (num_envs = E): built with
    the wait switch the scheduler requires (``scheduler.waiting``; None: the problem's
    ``waiting``) and with the observation layout it requires (``scheduler.obs_mode``; None: the
    problem's)."""
    p = with_obs_mode(problem, scheduler.obs_mode)
    waiting = getattr(scheduler, "waiting", None)
    if waiting is not None and waiting != p.waiting:
        p = dataclasses.replace(p, waiting=waiting)
    bank = OperatorTimeBank(p.assembly, times, device=device)
    return HRCSchedulingEnv(dataclasses.replace(p, operator_model=bank),
                            num_envs=int(times.shape[0]),
                            log_schedule=log_schedule, device=device, seed=0)


def run_scheduler(problem: Problem, scheduler: Scheduler, times: torch.Tensor, *,
                  device: str = "cpu", max_envs: int | None = None,
                  check_actions: bool = False) -> EpisodeResults:
    """Run ``scheduler`` on every folder of ``times [E, I, T]`` (in chunks of ``max_envs``)."""
    t0 = time.perf_counter()
    E = int(times.shape[0])
    chunk = E if not max_envs else max(1, int(max_envs))
    parts = [_run_chunk(problem, scheduler, times[lo:lo + chunk], device, check_actions)
             for lo in range(0, E, chunk)]
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "op_times"}
    op = torch.cat([p["op_times"] for p in parts])
    return EpisodeResults(name=scheduler.name, op_times=op, wall_s=time.perf_counter() - t0,
                          **cat)


def _run_chunk(problem, scheduler, times, device, check_actions) -> dict:
    env = make_eval_env(problem, scheduler, times, device=device)
    td = env.reset()
    op_times = env.op_times.clone().cpu()
    scheduler.reset(env)

    def policy(td):
        action = scheduler.act(td)
        if check_actions:
            live = ~td["done"].squeeze(-1)
            ok = td["action_mask"].gather(1, action.unsqueeze(-1)).squeeze(-1) | ~live
            if not bool(ok.all()):
                bad = (~ok).nonzero().squeeze(-1)[:5].tolist()
                raise AssertionError(f"{scheduler.name}: invalid action at env indices {bad}")
        td.set("action", action)
        return td

    try:
        ep = run_to_termination(env, policy, td=td)
    except RuntimeError as exc:
        raise RuntimeError(f"{scheduler.name}: {exc}") from None
    out = {k: ep[k].cpu().numpy().astype(np.float64 if ep[k].dtype.is_floating_point else np.int64)
           for k in ("total_time", "iteration_times", "iteration_stress", "num_rests",
                     "num_steps", "steps_above_threshold")}
    out["returns"] = ep["episode_return"].cpu().double().numpy()
    out["op_times"] = op_times
    return out


def run_bound(problem: Problem, bound: Clairvoyant, times: torch.Tensor) -> EpisodeResults:
    """A bound (kind ``"bound"`` in the registry): ``bound.solve(assembly, times)`` per folder,
    no env; ``optimal [E]`` is False where the solver stopped at its time limit."""
    t0 = time.perf_counter()
    makespans, optimal = bound.solve(problem.assembly, times)
    return EpisodeResults(name=bound.name, total_time=makespans, optimal=optimal,
                          wall_s=time.perf_counter() - t0)


def run_gantt(problem: Problem, scheduler: Scheduler, times: torch.Tensor, episode: int = 0,
              device: str = "cpu") -> tuple[list[dict], float]:
    """The logged schedule (``env.schedule(0)``) of ``scheduler`` on folder ``episode``, and that
    episode's total time."""
    env = make_eval_env(problem, scheduler, times[episode:episode + 1], log_schedule=True,
                        device=device)
    td = env.reset()
    scheduler.reset(env)
    while not bool(td["terminated"].all()):
        td.set("action", scheduler.act(td))
        td = env.step(td)["next"]
    return env.schedule(0), float(td["episode", "total_time"][0])
