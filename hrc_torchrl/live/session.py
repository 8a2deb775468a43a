"""Live scheduling sessions: one cell's state, the events it reports, the scheduler's next move.

A :class:`Session` drives one cell through ``problem.iterations`` folders (one episode). Its state
is the :attr:`~hrc_torchrl.sim.HRCSchedulingEnv.state` TensorDict of a one-env
:class:`~hrc_torchrl.sim.HRCSchedulingEnv`; the observation, the action mask and the agent being
decided for are computed by that env's own code (:meth:`~hrc_torchrl.sim.HRCSchedulingEnv.observe`)
and the scheduler is the one evaluation builds (:mod:`hrc_torchrl.schedulers.registry`), so a
session decides exactly as the simulator does on the same history. Times are minutes since the
session's episode began (the cell's clock; float32 in the state, as in the simulator).

Events (:data:`EVENT_TYPES`; each has ``t``, minutes, never before the last accepted event):

=============== =================== ==========================================================
type            fields              effect
=============== =================== ==========================================================
folder_started  t                   the next folder is on the table (no task of it started yet)
task_started    t, agent, task      the agent starts the task (any feasible task, suggested or
                                    not: the session re-plans from what happened)
task_finished   t, agent, task      the agent completes the task it works on; the folder ends
                                    with its last task
rest_started    t                   a rest begins (only between folders, where rest is allowed)
rest_finished   t                   the rest ends (Λ falls as after one rest, docs/model.md eq. 2)
stress          t, value            a measured Λ ∈ [0, 1] replaces the model's
=============== =================== ==========================================================

An infeasible event (unknown type or agent, task already done or in progress, agent not allowed
or busy, precedence not met, time going backwards, a finished episode) raises
:class:`EventError` naming the event, and the state is unchanged: every check runs before the
first write.

With the stress model on, the simulator raises Λ by λΔ when a task is *assigned*, knowing its
sampled duration Δ; a live session does not know Δ until the task ends, so it raises Λ then
(the cobot's fixed durations: at the start, as the simulator). Decisions in the stress setup can
therefore differ from the simulator's while an operator task is in progress; a ``stress``
reading overrides the model at any time.

:class:`LiveService` builds sessions for one configured problem and journals every accepted
event (:class:`Journal`: one JSON line per event, appended and fsynced before the event is
acknowledged), so a restarted service replays the journals and resumes every session.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from hrc_torchrl.errors import ConfigError, short_repr
from hrc_torchrl.problem.assembly import AGENT_NAMES, COBOT, OPERATOR
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.schedulers import registry
from hrc_torchrl.schedulers.dispatch import DispatchScheduler
from hrc_torchrl.schedulers.policy import PolicyScheduler
from hrc_torchrl.sim import HRCSchedulingEnv, rules

EVENT_TYPES = ("folder_started", "task_started", "task_finished", "rest_started",
               "rest_finished", "stress")
#: schedulers a live session can run: closed-loop policies that decide from the state alone
#: (the open-loop lists need the simulator's idling; rollout simulates from hidden state)
LIVE_SCHEDULERS = ("rl", "dispatch", "dispatch_greedy", "random")
MAX_MINUTES = 1e7  # a time beyond this (19 years) is a unit error
SESSION_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
JOURNAL_VERSION = 1


class EventError(ValueError):
    """An event or a decision request that does not fit the session's state; nothing changed."""


class UnknownSession(KeyError):
    """No session of that id."""

    def __str__(self) -> str:
        return str(self.args[0])


class JournalError(RuntimeError):
    """A journal cannot be replayed (corrupt line, another problem); the message names the file."""


def _f32(x: float) -> float:
    """``x`` rounded to float32, as the state stores it."""
    return float(np.float32(x))


@dataclass
class Decision:
    """What the scheduler suggests for ``agent`` at ``t`` (minutes).

    ``kind``: ``task`` (start ``task``), ``rest`` (rest before the next folder), ``wait`` (no task
    this agent may do is available now), ``busy`` (the agent is working on ``task``),
    ``resting`` (a rest is in progress) or ``done`` (every folder is finished). ``action``: the
    env action (0 = rest, ``k`` = task index ``k - 1``; -1 when nothing was decided).
    ``valid``: the valid options, each ``{"task": id or None for rest, "score": float or None}``;
    ``score_kind``: what the scores are (``q_value`` for ``rl``: higher is better;
    ``minutes_left`` for ``dispatch``: the rule's estimate of the minutes left after the choice,
    lower is better; None where the scheduler has none).
    """

    agent: str
    t: float
    kind: str
    task: int | None = None
    action: int = -1
    valid: list[dict[str, Any]] = field(default_factory=list)
    score_kind: str | None = None
    folder: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class _Recorder:
    """Calls ``fn`` (a policy module, or the dispatch rule's scoring) and keeps its last output:
    the scores behind the action, from the very call that chose it."""

    def __init__(self, fn: Callable):
        self.fn = fn
        self.last = None

    def __call__(self, td):
        self.last = self.fn(td)
        return self.last


class Session:
    """One cell's episode (``problem.iterations`` folders) under one scheduler.

    ``scheduler`` is a fresh scheduler object (not shared with another session); ``name`` its
    registry name. Thread-unsafe: :class:`LiveService` serialises calls per session.
    """

    def __init__(self, session_id: str, problem: Problem, scheduler, name: str):
        self.id, self.name = session_id, name
        p = problem
        if scheduler.obs_mode is not None and scheduler.obs_mode != problem.obs_mode:
            from hrc_torchrl.evaluation.runner import with_obs_mode

            p = with_obs_mode(problem, scheduler.obs_mode)
        self.problem = p
        self.assembly = p.assembly
        self.env = HRCSchedulingEnv(p, num_envs=1, seed=0)
        self.env.reset()
        self.env.op_times.fill_(math.nan)  # a live cell's durations are unknown until they end
        self.scheduler = scheduler
        self.recorder = None
        if isinstance(scheduler, PolicyScheduler):
            self.recorder = _Recorder(scheduler.policy)
            scheduler.policy = self.recorder
        elif isinstance(scheduler, DispatchScheduler) and scheduler.rule == "replan":
            # the rule's estimates behind its choice, from the same call (not recomputed)
            self.recorder = _Recorder(scheduler._replan_scores)
            scheduler._replan_scores = self.recorder
        scheduler.reset(self.env)
        self.ids = [t.id for t in self.assembly.tasks]
        self._index = {str(i): k for k, i in enumerate(self.ids)}
        self._preds: list[list[int]] = [[] for _ in self.ids]
        for a, b in self.assembly.precedence:
            self._preds[b].append(a)
        self.resting_since: float | None = None
        self.schedule: list[dict[str, Any]] = []
        self._open: dict[int, int] = {}  # agent -> row of self.schedule in progress
        self.events = 0

    # ------------------------------------------------------------------ reading the state
    def _s(self, key: str):
        return self.env.state[key][0]

    @property
    def clock(self) -> float:
        return float(self._s("clock"))

    @property
    def terminated(self) -> bool:
        return bool(self._s("terminated"))

    @property
    def folder(self) -> int:
        return int(self._s("iter_index"))

    def _busy(self, a: int) -> int:
        return int(self._s("busy")[a])

    def _task_index(self, event: str, task: Any) -> int:
        if task is None or isinstance(task, bool) or not isinstance(task, int | str):
            raise EventError(f"{event}: expected a task id (one of the assembly's ids "
                             f"{self.ids[0]}..{self.ids[-1]}), got {short_repr(task)}")
        k = self._index.get(str(task))
        if k is None:
            raise EventError(f"{event}: unknown task {short_repr(task)}; the assembly's ids are "
                             f"{self.ids}")
        return k

    def _agent_index(self, event: str, agent: Any) -> int:
        if agent not in AGENT_NAMES:
            raise EventError(f"{event}: agent must be one of {list(AGENT_NAMES)}, got "
                             f"{short_repr(agent)}")
        return AGENT_NAMES.index(agent)

    def _time(self, event: str, t: Any) -> float:
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) \
                or not 0 <= t <= MAX_MINUTES:
            raise EventError(f"{event}: t must be a finite number of minutes in [0, "
                             f"{MAX_MINUTES:g}], got {short_repr(t)}")
        t32 = _f32(t)
        if t32 < self.clock:
            raise EventError(f"{event}: time goes backwards: t={t} min is before the session's "
                             f"last event at {self.clock} min")
        return t32

    def _available(self, k: int) -> str | None:
        """Why task ``k`` cannot start now (None: it can)."""
        if bool(self._s("done")[k]):
            return "is already done in this folder"
        if bool(self._s("in_progress")[k]):
            return "is in progress"
        missing = [self.ids[p] for p in self._preds[k] if not bool(self._s("done")[p])]
        if missing:
            return f"waits for its predecessors {missing} (precedence)"
        return None

    def _can_work(self, a: int) -> bool:
        """Whether some task agent ``a`` may do is available (as the env's ``_available``)."""
        done = self._s("done")
        avail = ~done & ~self._s("in_progress") & self.env.feasible[a]
        if self.env.has_precedence:
            avail &= ~((~done).to(torch.float32) @ self.env._pred.T > 0)
        return bool(avail.any())

    # ------------------------------------------------------------------ events
    def apply(self, event: Mapping[str, Any]) -> dict[str, Any]:
        """Validate ``event`` fully, then apply it; :class:`EventError` (state unchanged) if it
        is infeasible. Returns the event as applied (times rounded to float32)."""
        if not isinstance(event, Mapping):
            raise EventError(f"event: expected a mapping with 'type' and 't', got "
                             f"{short_repr(event)}")
        kind = event.get("type")
        if kind not in EVENT_TYPES:
            raise EventError(f"event type {short_repr(kind)}: expected one of {list(EVENT_TYPES)}")
        desc = f"{kind} {_describe(event)}"
        if self.terminated:
            raise EventError(f"{desc}: every folder of session {self.id!r} is finished")
        t = self._time(desc, event.get("t"))
        if self.resting_since is not None and kind not in ("rest_finished", "stress"):
            raise EventError(f"{desc}: a rest is in progress since t={self.resting_since} min; "
                             "post rest_finished first")
        getattr(self, f"_{kind}")(desc, t, event)
        self.events += 1
        out = {k: event[k] for k in ("type", "agent", "task", "value") if event.get(k) is not None}
        out["t"] = t
        return out

    def _folder_started(self, desc: str, t: float, event) -> None:
        if bool(self._s("done").any()) or bool(self._s("in_progress").any()):
            raise EventError(f"{desc}: folder {self.folder} already has tasks started; a folder "
                             "starts before its first task")
        self._s("clock").fill_(t)
        self._s("iter_start").fill_(t)

    def _task_started(self, desc: str, t: float, event) -> None:
        a = self._agent_index(desc, event.get("agent"))
        k = self._task_index(desc, event.get("task"))
        if not bool(self.env.feasible[a, k]):
            raise EventError(f"{desc}: the {AGENT_NAMES[a]} is not allowed to do task "
                             f"{self.ids[k]}")
        if self._busy(a) >= 0:
            raise EventError(f"{desc}: the {AGENT_NAMES[a]} is busy with task "
                             f"{self.ids[self._busy(a)]} (post its task_finished first)")
        why = self._available(k)
        if why is not None:
            raise EventError(f"{desc}: task {self.ids[k]} {why}")
        # -- as HRCSchedulingEnv._step assigns a task (the duration is unknown: busy_end = inf)
        s, cfg = self.env.state, self.env.stress_cfg
        s["clock"][0] = t
        if bool(s["at_boundary"][0]):
            s["iter_start"][0] = t
            s["at_boundary"][0] = False
        s["busy"][0, a] = k
        s["busy_start"][0, a] = t
        s["hidden", "busy_end"][0, a] = math.inf
        s["in_progress"][0, k] = True
        if cfg.enabled and a == COBOT and bool(rules.work_stresses(a, cfg)):
            s["stress"][0] = rules.stress_after_work(s["stress"][0], self.env.cobot_time[k], cfg)
        s["consecutive_rests"][0] = 0
        self._count_step()
        self._open[a] = len(self.schedule)
        self.schedule.append({"task": self.ids[k], "agent": AGENT_NAMES[a], "start": t,
                              "end": None, "iteration": self.folder})

    def _task_finished(self, desc: str, t: float, event) -> None:
        a = self._agent_index(desc, event.get("agent"))
        k = self._task_index(desc, event.get("task"))
        if self._busy(a) != k:
            now = self._busy(a)
            doing = f"works on task {self.ids[now]}" if now >= 0 else "is idle"
            raise EventError(f"{desc}: the {AGENT_NAMES[a]} {doing}, not task {self.ids[k]}")
        # -- as HRCSchedulingEnv._advance completes a task
        s, cfg = self.env.state, self.env.stress_cfg
        start = s["busy_start"][0, a].clone()
        s["clock"][0] = t
        one = torch.ones(1, dtype=torch.bool, device=self.env.device)
        if self.env.pace is not None and a == OPERATOR:  # the pace estimate learns its duration
            self.env._observe_operator(one)
        s["done_by"][0, a, k] = True
        s["done"][0, k] = True
        s["in_progress"][0, k] = False
        s["busy"][0, a] = -1
        s["hidden", "busy_end"][0, a] = math.inf
        if cfg.enabled and a == OPERATOR:  # λΔ once Δ is known (module docstring)
            dur = s["clock"][0] - start
            s["stress"][0] = rules.stress_after_work(s["stress"][0], dur, cfg)
        self.schedule[self._open.pop(a)]["end"] = t
        if bool(s["done"][0].all()):
            self.env._end_iteration(one)
            if self.env.pace is not None:
                self.env.pace.end_folder(one)

    def _rest_started(self, desc: str, t: float, event) -> None:
        s, cfg = self.env.state, self.env.stress_cfg
        if not bool(rules.rest_allowed(s["at_boundary"], s["consecutive_rests"], cfg)[0]):
            why = ("the scenario has no rest model" if not cfg.rest_enabled else
                   "a rest is allowed only between folders" if not bool(s["at_boundary"][0])
                   else f"{cfg.max_consecutive_rests} rests in a row already")
            raise EventError(f"{desc}: rest not allowed now ({why})")
        s["clock"][0] = t
        self.resting_since = t
        self.schedule.append({"task": None, "agent": "rest", "start": t, "end": None,
                              "iteration": self.folder})
        self._open[-1] = len(self.schedule) - 1

    def _rest_finished(self, desc: str, t: float, event) -> None:
        if self.resting_since is None:
            raise EventError(f"{desc}: no rest is in progress")
        # -- as HRCSchedulingEnv._apply_rest (the rest lasted t - start, not rest_minutes)
        s, cfg = self.env.state, self.env.stress_cfg
        s["clock"][0] = t
        s["stress"][0] = rules.stress_after_rest(s["stress"][0], cfg)
        s["consecutive_rests"][0] += 1
        s["num_rests"][0] += 1
        self._count_step()
        self.resting_since = None
        self.schedule[self._open.pop(-1)]["end"] = t

    def _stress(self, desc: str, t: float, event) -> None:
        v = event.get("value")
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise EventError(f"{desc}: value must be a stress level Λ in [0, 1], got "
                             f"{short_repr(v)}")
        self.env.state["clock"][0] = t
        self.env.state["stress"][0] = float(v)

    def _count_step(self) -> None:
        s, cfg = self.env.state, self.env.stress_cfg
        s["num_steps"][0] += 1
        if cfg.enabled:
            s["steps_above"][0] += int(bool(rules.above_threshold(s["stress"][0], cfg)))

    def undo_point(self) -> tuple:
        """What :meth:`restore` needs to take back the next event (cheap: the state and the
        schedule rows an event can touch)."""
        rows = {i: dict(self.schedule[i]) for i in self._open.values()}
        return (self.env.state.clone(), self.resting_since, len(self.schedule), rows,
                dict(self._open), self.events)

    def restore(self, undo: tuple) -> None:
        state, self.resting_since, n, rows, self._open, self.events = undo
        self.env.state.update_(state)
        del self.schedule[n:]
        for i, row in rows.items():
            self.schedule[i] = row

    # ------------------------------------------------------------------ decisions
    def decide(self, agent: str, t: float | None = None) -> Decision:
        """The scheduler's suggestion for ``agent`` at ``t`` (default: the last event's time);
        read-only (the state is restored even if the scheduler raises)."""
        a = self._agent_index("decision", agent)
        t = self.clock if t is None else self._time(f"decision for the {agent}", t)
        d = Decision(agent=agent, t=t, kind="wait", folder=self.folder)
        if self.terminated:
            d.kind = "done"
            return d
        if self.resting_since is not None:
            d.kind = "resting"
            return d
        if self._busy(a) >= 0:
            d.kind, d.task = "busy", self.ids[self._busy(a)]
            return d
        if not self._can_work(a):
            return d
        s = self.env.state
        clock = s["clock"].clone()
        other = 1 - a
        hold = self._busy(other) < 0  # keep the other idle agent from being decided for
        try:
            s["clock"][0] = t
            if hold:
                s["waiting"][0, other] = True
            td = self.env.observe()
            if self.recorder is not None:
                self.recorder.last = None
            with torch.no_grad():
                action = int(self.scheduler.act(td)[0])
            scores, d.score_kind = self._scores(td)
        finally:
            s["waiting"][0, other] = False
            s["clock"].copy_(clock)
        mask = td["action_mask"][0].tolist()
        d.action = action
        d.kind = "rest" if action == 0 else "task"
        d.task = None if action == 0 else self.ids[action - 1]
        d.valid = [{"task": None if j == 0 else self.ids[j - 1],
                    "score": None if scores is None else scores[j]}
                   for j, ok in enumerate(mask) if ok]
        return d

    def _scores(self, td) -> tuple[list[float] | None, str | None]:
        last = None if self.recorder is None else self.recorder.last
        if last is None:
            return None, None
        if isinstance(last, torch.Tensor):  # dispatch: est(j) [1, A], inf where invalid
            return [x if math.isfinite(x) else None for x in last[0].tolist()], "minutes_left"
        q = last.get("action_value", None)
        return (None, None) if q is None else (q.reshape(-1).tolist(), "q_value")

    # ------------------------------------------------------------------ summaries
    def status(self) -> dict[str, Any]:
        """The session at a glance: clock, folder, Λ, what each agent does, the next
        suggestions (for idle agents), the schedule so far."""
        s = self.env.state
        agents = {}
        for a, name in enumerate(AGENT_NAMES):
            k = self._busy(a)
            agents[name] = {"task": None if k < 0 else self.ids[k],
                            "since": None if k < 0 else float(s["busy_start"][0, a])}
        nxt = {} if self.terminated else {name: self.decide(name).to_dict()
                                          for name in AGENT_NAMES}
        return {"session": self.id, "scheduler": self.name, "clock": self.clock,
                "folder": self.folder, "folders": self.problem.iterations,
                "stress": float(s["stress"][0]), "terminated": self.terminated,
                "resting_since": self.resting_since, "events": self.events,
                "agents": agents, "next": nxt,
                "folder_times": [float(x) for x in s["iteration_times"][0][:self.folder + (
                    1 if self.terminated else 0)]],
                "schedule": self.schedule}


def _describe(event: Mapping[str, Any]) -> str:
    parts = [f"{k}={short_repr(event.get(k))}" for k in ("agent", "task", "t", "value")
             if event.get(k) is not None]
    return "(" + ", ".join(parts) + ")"


# ====================================================================== journal
class Journal:
    """Per-session event journals in one folder: ``<id>.jsonl``, one JSON object per line (the
    ``create`` record, then one ``event`` record per accepted event). Each line is appended with
    one ``write`` and ``fsync``-ed before the event is acknowledged; a last line without its
    newline (a kill mid-write: never acknowledged) is cut off when the journal is read."""

    def __init__(self, folder: str | os.PathLike, fsync: bool = True):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync

    def path(self, session_id: str) -> Path:
        return self.folder / f"{session_id}.jsonl"

    def append(self, session_id: str, record: Mapping[str, Any]) -> None:
        line = (json.dumps(record, separators=(",", ":"), sort_keys=True) + "\n").encode()
        fd = os.open(self.path(session_id), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)
            if self.fsync:
                os.fsync(fd)
        finally:
            os.close(fd)

    def read(self) -> dict[str, list[dict[str, Any]]]:
        """Every journal: id -> its records, in order. Raises :class:`JournalError` for a line
        that is not a complete JSON record."""
        out = {}
        for p in sorted(self.folder.glob("*.jsonl")):
            data = p.read_bytes()
            if data and not data.endswith(b"\n"):  # torn last write: never acknowledged
                data = data[:data.rfind(b"\n") + 1]
                with open(p, "r+b") as f:
                    f.truncate(len(data))
            records = []
            for n, line in enumerate(data.splitlines(), 1):
                try:
                    rec = json.loads(line)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    raise JournalError(f"journal {str(p)!r} line {n} is not JSON: "
                                       f"{short_repr(line[:80])}") from None
                if not isinstance(rec, dict) or rec.get("kind") not in ("create", "event"):
                    raise JournalError(f"journal {str(p)!r} line {n}: expected a create or event "
                                       f"record, got {short_repr(rec)}")
                records.append(rec)
            if records:
                if records[0]["kind"] != "create":
                    raise JournalError(f"journal {str(p)!r} does not start with a create record")
                out[p.stem] = records
        return out


# ====================================================================== service
class LiveService:
    """Sessions of one configured problem, journalled.

    ``cfg``: a composed ``conf/evaluate.yaml`` (:func:`hrc_torchrl.config.compose_config` with
    ``config_name="evaluate"``: scenario, assembly, ``scheduler.<block>`` settings);
    ``scheduler``: the default scheduler name (:data:`LIVE_SCHEDULERS`); ``checkpoint``: the
    run or ``.pt`` file ``rl`` loads (:func:`hrc_torchrl.learn.checkpoint.load_policy`), or
    ``policy=(module, obs_mode)`` already loaded; ``journal``: the journal folder (None: no
    journal, sessions die with the process). Opening replays every journal in the folder.
    """

    def __init__(self, cfg: DictConfig, *, scheduler: str = "rl", checkpoint: str | None = None,
                 policy: tuple[Callable, str] | None = None, journal: str | None = None,
                 fsync: bool = True, max_sessions: int = 10_000):
        from hrc_torchrl.config import problem_from_cfg

        self.cfg = cfg
        self.problem = problem_from_cfg(cfg, obs_mode=OmegaConf.select(cfg, "env.obs_mode",
                                                                       default="paper"))
        self.settings = registry.check_settings(_plain(cfg.get("scheduler")),
                                                names=LIVE_SCHEDULERS)
        self.checkpoint = checkpoint
        self.policy, self.policy_obs_mode = policy if policy is not None else (None, "paper")
        if checkpoint is not None and policy is None:
            self.policy, self.policy_obs_mode = self._load_checkpoint(checkpoint)
        self.default = self._check_name(scheduler)
        self.max_sessions = max_sessions
        self._built: dict[str, Any] = {}
        self._sessions: dict[str, Session] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._lock = threading.Lock()
        self.journal = Journal(journal, fsync=fsync) if journal is not None else None
        self.started = time.time()
        if self.journal is not None:
            self._replay()

    # ---- setup
    def _load_checkpoint(self, path: str) -> tuple[Callable, str]:
        from hrc_torchrl.learn import checkpoint as ckpt_io

        try:
            ck = ckpt_io.read_checkpoint(path, prefer=ckpt_io.POLICY_PREFER)
            ident = ckpt_io.checkpoint_identity(ck)
            here = self.problem.assembly.identity
            if ident["assembly"] is not None and ident["assembly"]["hash"] != here["hash"]:
                raise ConfigError(f"checkpoint {ck['path']!r} was trained on assembly "
                                  f"{ident['assembly']['name']!r} (hash "
                                  f"{ident['assembly']['hash']}), this service uses "
                                  f"{here['name']!r} (hash {here['hash']}); pass assembly=...")
            actor, _ = ckpt_io.load_policy(path)
        except ckpt_io.CheckpointError as exc:
            raise ConfigError(str(exc)) from None
        return actor, ident["obs_mode"]

    def _check_name(self, name: Any) -> str:
        if name not in LIVE_SCHEDULERS:
            known = f"expected one of {list(LIVE_SCHEDULERS)}"
            if name in registry.REGISTRY:
                raise ConfigError(f"scheduler={name}: not available live ({known}; the open-loop "
                                  "lists need the simulator's idling, rollout and the bound "
                                  "simulate hidden durations)")
            raise ConfigError(f"scheduler={short_repr(name)}: unknown; {known}")
        why = registry.not_applicable(name, self.problem, self.policy is not None)
        if why is not None:
            raise ConfigError(f"scheduler={name}: {why}" + (" (pass checkpoint=<run>)"
                                                             if name == "rl" else ""))
        return name

    def _scheduler(self, name: str):
        """A fresh scheduler object of ``name`` (the registry's build, done once per name)."""
        if name not in self._built:
            inputs = registry.BuildInputs(self.problem, None, self.settings, policy=self.policy,
                                          policy_obs_mode=self.policy_obs_mode)
            self._built[name] = registry.build(name, inputs)[0]
        return copy.copy(self._built[name])

    def identity(self) -> dict[str, Any]:
        """What a journal's sessions were created under (checked on replay)."""
        return {"assembly": self.problem.assembly.identity["hash"],
                "scenario": self.problem.scenario, "iterations": self.problem.iterations}

    # ---- sessions
    def create(self, scheduler: str | None = None, session_id: str | None = None,
               _replaying: bool = False) -> Session:
        name = self.default if scheduler is None else scheduler
        try:
            name = self._check_name(name)
        except ConfigError as exc:
            raise EventError(str(exc)) from None
        if session_id is None:
            session_id = uuid.uuid4().hex[:16]
        if not isinstance(session_id, str) or not SESSION_ID.match(session_id):
            raise EventError(f"session id {short_repr(session_id)}: expected 1-64 letters, digits, "
                             "'_' or '-' (starting with a letter or digit)")
        with self._lock:
            if session_id in self._sessions:
                raise EventError(f"session {session_id!r} exists already")
            if len(self._sessions) >= self.max_sessions:
                raise EventError(f"the service holds {self.max_sessions} sessions (its limit)")
            session = Session(session_id, self.problem, self._scheduler(name), name)
            if self.journal is not None and not _replaying:
                self.journal.append(session_id, {"kind": "create", "v": JOURNAL_VERSION,
                                                 "scheduler": name, "wall": time.time(),
                                                 **self.identity()})
            self._sessions[session_id] = session
            self._locks[session_id] = threading.Lock()
        return session

    def get(self, session_id: str) -> Session:
        try:
            return self._sessions[session_id]
        except (KeyError, TypeError):
            raise UnknownSession(f"unknown session {short_repr(session_id)}") from None

    def lock(self, session_id: str) -> threading.Lock:
        self.get(session_id)
        return self._locks[session_id]

    def post(self, session_id: str, event: Mapping[str, Any]) -> dict[str, Any]:
        """Apply ``event`` to the session and journal it; returns the applied event with its
        sequence number. :class:`EventError` / :class:`UnknownSession`: nothing changed."""
        session = self.get(session_id)
        with self._locks[session_id]:
            undo = session.undo_point() if self.journal is not None else None
            applied = session.apply(event)
            if self.journal is not None:
                try:
                    self.journal.append(session_id, {"kind": "event", "seq": session.events,
                                                     "event": applied})
                except OSError:  # not durable: undo, so that state and journal agree
                    session.restore(undo)
                    raise
            return {"seq": session.events, "event": applied}

    def decide(self, session_id: str, agent: str, t: float | None = None) -> Decision:
        session = self.get(session_id)
        with self._locks[session_id]:
            return session.decide(agent, t)

    def status(self, session_id: str) -> dict[str, Any]:
        session = self.get(session_id)
        with self._locks[session_id]:
            return session.status()

    def ids(self) -> list[str]:
        with self._lock:
            return list(self._sessions)

    def _replay(self) -> None:
        here = self.identity()
        for sid, records in self.journal.read().items():
            head = records[0]
            made = {k: head.get(k) for k in here}
            if made != here:
                raise JournalError(f"journal {str(self.journal.path(sid))!r} was written for "
                                   f"{made}, this service runs {here}")
            line = 1
            try:
                session = self.create(head.get("scheduler"), sid, _replaying=True)
                for rec in records[1:]:
                    line += 1
                    session.apply(rec["event"])
            except (EventError, KeyError, TypeError) as exc:
                raise JournalError(f"journal {str(self.journal.path(sid))!r} line {line} cannot "
                                   f"be replayed: {exc}") from None


def _plain(value) -> dict:
    if isinstance(value, DictConfig):
        return OmegaConf.to_container(value, resolve=True)
    return dict(value or {})
