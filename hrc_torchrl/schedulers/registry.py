"""The one list of schedulers and bounds evaluation knows (docs/model.md §6).

Every name maps to a :class:`SchedulerSpec`: how to build it from typed inputs
(:class:`BuildInputs`: the :class:`~hrc_torchrl.problem.problem.Problem`, the nominal schedule,
the scheduler settings, the loaded policy), whether it applies to a problem (and why not),
whether it needs an env with idling (open-loop lists), whether it is a ``policy`` (stepped in
the env) or a ``bound`` (solved per folder with the times known), and which blocks of the
``scheduler`` settings (``conf/scheduler/``) it reads. The order of :data:`REGISTRY` is the order
of every table that lists schedulers (the bound last). Nothing here reads Hydra config.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from hrc_torchrl.errors import ConfigError, check_choice, check_int, check_number, short_repr
from hrc_torchrl.problem.operator_models import expected_durations
from hrc_torchrl.problem.pace import PacePrior
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers.adaptive import (
    AdaptiveDispatchScheduler,
    RestAheadDispatchScheduler,
)
from hrc_torchrl.schedulers.bounds import Clairvoyant
from hrc_torchrl.schedulers.dispatch import DispatchScheduler
from hrc_torchrl.schedulers.policy import PolicyScheduler
from hrc_torchrl.schedulers.random_valid import RandomScheduler
from hrc_torchrl.schedulers.solver import Schedule
from hrc_torchrl.schedulers.static import static_saa_scheduler, static_scheduler

EXPECTED_TIMES = ("model", "nominal")


@dataclass(frozen=True)
class BuildInputs:
    """What a builder may use.

    - ``problem``: the evaluation problem (assembly, operator model, iterations, stress, ...);
    - ``nominal``: the CP-SAT optimum of the nominal problem (``static`` executes it);
    - ``settings``: the ``scheduler`` settings, one plain mapping per block
      (``settings["dispatch"]["rule"]``), validated by :func:`check_settings`;
    - ``policy``: the module ``rl`` wraps (reads ``observation`` / ``action_mask``, writes
      ``action``), or None; ``policy_obs_mode``: the observation layout it was trained on.
    """

    problem: Problem
    nominal: Schedule
    settings: Mapping[str, Mapping[str, Any]]
    policy: Callable | None = None
    policy_obs_mode: str = "paper"


Built = tuple[Any, dict]  # (scheduler or bound object, extra report info for results.json)


@dataclass(frozen=True)
class SchedulerSpec:
    """One registered scheduler or bound.

    ``build(inputs) -> (object, info)``; ``not_applicable(problem, has_policy) -> reason`` (None
    when it applies); ``kind``:
    ``"policy"`` (stepped in the env by ``run_scheduler``) or ``"bound"`` (``run_bound``: per-folder
    optimum with the times known); ``settings``: the blocks of the ``scheduler`` settings it
    reads, in ``conf/scheduler/<block>.yaml``.
    """

    name: str
    build: Callable[[BuildInputs], Built]
    not_applicable: Callable[[Problem, bool], str | None]
    kind: str = "policy"
    settings: tuple[str, ...] = ()


# ---- applicability ----------------------------------------------------------------------------
def _always(problem: Problem, has_policy: bool) -> str | None:
    return None


def _setup1_only(what: str) -> Callable[[Problem, bool], str | None]:
    def check(problem: Problem, has_policy: bool) -> str | None:
        return None if problem.iterations == 1 else what
    return check


def _rollout_hedged_applies(problem: Problem, has_policy: bool) -> str | None:
    if problem.stress.enabled:
        return ("rollout_hedged looks ahead to the folder's end only, not to the stress "
                "setup's rests and stress costs")
    if float(getattr(problem.operator_model, "interruption_rate", 0.0)) > 0:
        return ("rollout_hedged does not draw interruptions (the operator model's "
                "interruption_rate is > 0)")
    return None


def _needs_rest(problem: Problem, has_policy: bool) -> str | None:
    s = problem.stress
    rest = s.enabled and s.allow_rest and s.max_consecutive_rests > 0
    return None if rest else "static_rest needs the stress setup (rest enabled)"


def _needs_rest_named(name: str) -> Callable[[Problem, bool], str | None]:
    def check(problem: Problem, has_policy: bool) -> str | None:
        return None if _needs_rest(problem, has_policy) is None else \
            f"{name} needs the stress setup (rest enabled)"
    return check


def _needs_policy(problem: Problem, has_policy: bool) -> str | None:
    return None if has_policy else "no checkpoint given"


# ---- builders ---------------------------------------------------------------------------------
def dispatch_means(inputs: BuildInputs) -> list[float] | None:
    """The operator's expected durations the dispatching rules rank by
    (``scheduler.dispatch.expected_times``: ``model`` = Monte Carlo mean of the problem's
    operator model, ``samples`` draws from generator ``seed``; ``nominal`` = None, the
    assembly's means)."""
    d = inputs.settings["dispatch"]
    if d["expected_times"] != "model":
        return None
    return expected_durations(inputs.problem.operator_model, samples=int(d["samples"]),
                              seed=int(d["seed"]))


def _static(rest: bool) -> Callable[[BuildInputs], Built]:
    def build(inputs: BuildInputs) -> Built:
        return static_scheduler(inputs.problem.assembly, schedule=inputs.nominal,
                                rest_at_threshold=rest), {}
    return build


def _static_saa(inputs: BuildInputs) -> Built:
    s, assembly = inputs.settings["static_saa"], inputs.problem.assembly
    sched, res = static_saa_scheduler(assembly, inputs.problem.operator_model,
                                      samples=int(s["samples"]), seed=int(s["seed"]),
                                      max_candidates=int(s["max_candidates"]))
    return sched, {"saa": {"operator_common_ids": [assembly.tasks[i].id
                                                   for i in res.operator_common],
                           "sample_mean": res.sample_mean, "nominal_sample_mean": res.nominal_mean,
                           "samples": res.samples, "method": res.method,
                           "candidates": res.candidates}}


def _dispatch(greedy: bool) -> Callable[[BuildInputs], Built]:
    name = "dispatch_greedy" if greedy else "dispatch"

    def build(inputs: BuildInputs) -> Built:
        d = inputs.settings["dispatch"]
        rule = "greedy" if greedy else d["rule"]
        sched = DispatchScheduler(rule=rule, operator_means=dispatch_means(inputs), name=name)
        return sched, {"rule": rule, "expected_times": d["expected_times"]}
    return build


def pace_prior(inputs: BuildInputs) -> PacePrior:
    """The prior of the adaptive rules: the problem's operator model (a population model's own
    spreads; another model's Monte Carlo moments with the population defaults' spreads)."""
    d = inputs.settings["dispatch"]
    return PacePrior.from_model(inputs.problem.operator_model, inputs.problem.iterations,
                                samples=int(d["samples"]), seed=int(d["seed"]))


def _adaptive(hedge: bool, name: str) -> Callable[[BuildInputs], Built]:
    """``dispatch_adaptive`` (``hedge=False``) or ``dispatch_hedged``: the re-planning rule on
    the online pace estimate, ranked by the makespan of the expected times or by the expected
    makespan under the estimate's uncertainty."""
    def build(inputs: BuildInputs) -> Built:
        prior = pace_prior(inputs)
        sched = AdaptiveDispatchScheduler(prior, hedge=hedge, operator_means=dispatch_means(inputs),
                                          name=name)
        info = {"rule": "replan", "expected_times": "online pace estimate",
                "prior": {"sd_operator": prior.sd_operator, "sd_folder": prior.sd_folder,
                          "sd_operator_task": prior.sd_task, "outlier_rate": prior.outlier_rate}}
        if hedge:
            info["estimate"] = "expected makespan under the predictive uncertainty"
        return sched, info
    return build


def _dispatch_rest_ahead(inputs: BuildInputs) -> Built:
    sched = RestAheadDispatchScheduler(pace_prior(inputs), operator_means=dispatch_means(inputs))
    return sched, {"rule": "replan", "rest": "anticipating",
                   "expected_times": inputs.settings["dispatch"]["expected_times"]}


def _rollout_kwargs(settings: Mapping[str, Mapping[str, Any]]) -> dict:
    r = settings.get("rollout") or {}
    return {k: r[k] for k in ("samples", "z", "seed", "max_envs", "max_tries") if k in r}


def _rollout(hedged: bool) -> Callable[[BuildInputs], Built]:
    """``rollout`` (over ``dispatch``, the future from the operator model) or ``rollout_hedged``
    (over ``dispatch_hedged``, the future from its pace posterior)."""
    def build(inputs: BuildInputs) -> Built:
        from hrc_torchrl.schedulers.lookahead import HedgedRolloutScheduler, RolloutScheduler

        # the look-ahead's base is the replan rule, whatever scheduler.dispatch.rule says; it
        # moves its model to the env's device, so it gets its own (shallow) copy of the problem's
        model = copy.copy(inputs.problem.operator_model)
        kwargs = {"operator_means": dispatch_means(inputs), **_rollout_kwargs(inputs.settings)}
        if hedged:
            return (HedgedRolloutScheduler(model, pace_prior(inputs), **kwargs),
                    {"base": "dispatch_hedged", "future": "drawn from the online pace posterior"})
        return RolloutScheduler(model, **kwargs), {
            "base": "dispatch (replan)",
            "expected_times": inputs.settings["dispatch"]["expected_times"]}
    return build


def _random(inputs: BuildInputs) -> Built:
    return RandomScheduler(seed=int(inputs.settings["random"]["seed"])), {}


def _rl(inputs: BuildInputs) -> Built:
    return (PolicyScheduler(inputs.policy, obs_mode=inputs.policy_obs_mode),
            {"obs_mode": inputs.policy_obs_mode})


def _clairvoyant(inputs: BuildInputs) -> Built:
    return Clairvoyant(time_limit_s=float(inputs.settings["clairvoyant"]["time_limit_s"])), {}


_SPECS = (
    SchedulerSpec("static", _static(False), _always),
    SchedulerSpec("static_rest", _static(True), _needs_rest),
    SchedulerSpec("static_saa", _static_saa, _always, settings=("static_saa",)),
    SchedulerSpec("dispatch", _dispatch(False), _always, settings=("dispatch",)),
    SchedulerSpec("dispatch_greedy", _dispatch(True), _always, settings=("dispatch",)),
    SchedulerSpec("dispatch_adaptive", _adaptive(False, "dispatch_adaptive"), _always,
                  settings=("dispatch",)),
    SchedulerSpec("dispatch_hedged", _adaptive(True, "dispatch_hedged"), _always,
                  settings=("dispatch",)),
    SchedulerSpec("dispatch_rest_ahead", _dispatch_rest_ahead,
                  _needs_rest_named("dispatch_rest_ahead"), settings=("dispatch",)),
    SchedulerSpec("rollout", _rollout(False),
                  _setup1_only("rollout simulates one folder per episode (setup 1) only"),
                  settings=("rollout", "dispatch")),
    SchedulerSpec("rollout_hedged", _rollout(True), _rollout_hedged_applies,
                  settings=("rollout", "dispatch")),
    SchedulerSpec("random", _random, _always, settings=("random",)),
    SchedulerSpec("rl", _rl, _needs_policy),
    SchedulerSpec("clairvoyant", _clairvoyant,
                  _setup1_only("clairvoyant is defined for setup 1 (one folder per episode) only"),
                  kind="bound", settings=("clairvoyant",)),
)

#: name -> spec, in table order (the bound last)
REGISTRY: dict[str, SchedulerSpec] = {s.name: s for s in _SPECS}
SCHEDULER_NAMES: tuple[str, ...] = tuple(REGISTRY)
#: every settings block some scheduler reads (``conf/scheduler/<block>.yaml``)
SETTINGS_BLOCKS: tuple[str, ...] = tuple(dict.fromkeys(b for s in _SPECS for b in s.settings))


def get(name: str) -> SchedulerSpec:
    """The spec of ``name``; :class:`ConfigError` listing the known names otherwise."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown scheduler {name!r}; expected one of "
                          f"{list(SCHEDULER_NAMES)}") from None


def not_applicable(name: str, problem: Problem, has_policy: bool) -> str | None:
    """Why scheduler ``name`` does not apply to ``problem`` (None when it does)."""
    return get(name).not_applicable(problem, has_policy)


def check_settings(settings: Mapping[str, Mapping[str, Any]], names=SCHEDULER_NAMES
                   ) -> dict[str, dict[str, Any]]:
    """Validate the ``scheduler`` settings blocks read by ``names``; return them as plain
    dicts. A bad value raises :class:`ConfigError` naming ``scheduler.<block>.<key>``."""
    if not isinstance(settings, Mapping):
        raise ConfigError(f"scheduler: expected the blocks {list(SETTINGS_BLOCKS)}, got "
                          f"{short_repr(settings)}")
    for b in SETTINGS_BLOCKS:
        if not isinstance(settings.get(b), Mapping):
            raise ConfigError(f"scheduler.{b}: expected a mapping of settings, got "
                              f"{short_repr(settings.get(b))}")
    out = {b: dict(settings[b]) for b in SETTINGS_BLOCKS}
    d, s = out["dispatch"], out["static_saa"]
    check_choice("scheduler.dispatch.rule", d.get("rule"), DispatchScheduler.RULES)
    check_choice("scheduler.dispatch.expected_times", d.get("expected_times"), EXPECTED_TIMES)
    check_int("scheduler.dispatch.samples", d.get("samples"), minimum=1)
    check_int("scheduler.dispatch.seed", d.get("seed"))
    check_int("scheduler.static_saa.samples", s.get("samples"), minimum=1)
    check_int("scheduler.static_saa.seed", s.get("seed"))
    check_int("scheduler.static_saa.max_candidates", s.get("max_candidates"), minimum=1)
    check_int("scheduler.random.seed", out["random"].get("seed"))
    check_number("scheduler.clairvoyant.time_limit_s", out["clairvoyant"].get("time_limit_s"),
                 positive=True)
    if "rollout" in names or "rollout_hedged" in names:
        from hrc_torchrl.schedulers.lookahead import RolloutScheduler

        try:
            RolloutScheduler(None, **_rollout_kwargs(out))
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"scheduler.{exc}" if str(exc).startswith("rollout.")
                              else str(exc)) from None
    return out


def build(name: str, inputs: BuildInputs) -> Built:
    """``(object, info)`` of scheduler ``name`` (see :class:`SchedulerSpec`)."""
    return get(name).build(inputs)
