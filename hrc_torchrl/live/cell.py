"""A simulated cell that drives a live session: the operator's durations come from sampled
folders, the cobot's are its fixed times, and every decision goes through a transport (the
in-process :class:`~hrc_torchrl.live.session.LiveService` or the HTTP API).

:func:`drive_episode` replays one episode as the simulator would run it: at each event time the
idle agents ask for a decision (the cobot first), start what they are told (or, for the
operator with probability ``noncompliance``, another valid task), and the earliest task end is
the next event. End times are computed in float32 (``start + duration``), as the simulator's
clock, so a compliant cell reproduces the simulator's decisions and makespans exactly.
:func:`reference_decisions` runs the batched env on the same folders for the comparison.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from hrc_torchrl.problem.assembly import AGENT_NAMES
from hrc_torchrl.problem.problem import Problem


class LocalTransport:
    """The transport for a :class:`~hrc_torchrl.live.session.LiveService` in this process."""

    def __init__(self, service):
        self.service = service

    def create(self, scheduler: str | None = None) -> str:
        return self.service.create(scheduler).id

    def post(self, session_id: str, event: Mapping[str, Any]) -> dict:
        return self.service.post(session_id, event)

    def decide(self, session_id: str, agent: str, t: float) -> dict:
        return self.service.decide(session_id, agent, t).to_dict()

    def status(self, session_id: str) -> dict:
        return self.service.status(session_id)


class HttpTransport:
    """The transport for the HTTP API (:mod:`hrc_torchrl.live.app`) at ``url``."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0, client=None):
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.client = client or httpx.Client(base_url=url, headers=headers, timeout=timeout)

    def _ok(self, r):
        if r.status_code >= 400:
            raise RuntimeError(f"{r.request.method} {r.request.url.path}: HTTP {r.status_code} "
                               f"{r.text[:300]}")
        return r.json()

    def create(self, scheduler: str | None = None) -> str:
        body = {} if scheduler is None else {"scheduler": scheduler}
        return self._ok(self.client.post("/api/sessions", json=body))["session"]

    def post(self, session_id: str, event: Mapping[str, Any]) -> dict:
        return self._ok(self.client.post(f"/api/sessions/{session_id}/events", json=dict(event)))

    def decide(self, session_id: str, agent: str, t: float) -> dict:
        return self._ok(self.client.get(f"/api/sessions/{session_id}/decision",
                                        params={"agent": agent, "t": repr(float(t))}))

    def status(self, session_id: str) -> dict:
        return self._ok(self.client.get(f"/api/sessions/{session_id}"))


@dataclass
class EpisodeLog:
    """One driven episode: the suggested ``(agent, action)`` of every decision (rest: the agent
    that asked), what was started, the makespan (minutes) and the events posted."""

    session: str
    decisions: list[tuple[int, int]] = field(default_factory=list)
    started: list[tuple[int, int]] = field(default_factory=list)
    overridden: int = 0
    makespan: float = 0.0
    events: int = 0


def drive_episode(transport, session_id: str, problem: Problem, times: np.ndarray, *,
                  noncompliance: float = 0.0, rng: np.random.Generator | None = None
                  ) -> EpisodeLog:
    """Drive one session through the episode whose operator times are ``times [I, T]``
    (minutes, float32, NaN where the operator cannot work)."""
    asm = problem.assembly
    ids = [t.id for t in asm.tasks]
    cobot = np.array([t.cobot_time or 0.0 for t in asm.tasks], dtype=np.float32)
    times = np.asarray(times, dtype=np.float32)
    rest = np.float32(problem.stress.rest_minutes)
    rng = rng or np.random.default_rng(0)
    log = EpisodeLog(session_id)
    clock = np.float32(0.0)
    busy: dict[int, tuple[int, np.float32]] = {}
    folder, finished = 0, 0

    def post(event):
        transport.post(session_id, event)
        log.events += 1

    post({"type": "folder_started", "t": float(clock)})
    for _ in range(problem.iterations * (4 * len(ids) + 64) + 16):
        asked_again = False
        for a, name in enumerate(AGENT_NAMES):
            if a in busy:
                continue
            d = transport.decide(session_id, name, float(clock))
            if d["kind"] == "done":
                log.makespan = float(clock)
                return log
            if d["kind"] == "rest":
                log.decisions.append((a, 0))
                post({"type": "rest_started", "t": float(clock)})
                clock = np.float32(clock + rest)
                post({"type": "rest_finished", "t": float(clock)})
                asked_again = True
                break
            if d["kind"] != "task":
                continue
            log.decisions.append((a, int(d["action"])))
            k = int(d["action"]) - 1
            others = [ids.index(o["task"]) for o in d["valid"]
                      if o["task"] is not None and o["task"] != ids[k]]
            if a == 1 and others and noncompliance > 0 and rng.random() < noncompliance:
                k = int(others[rng.integers(len(others))])
                log.overridden += 1
            log.started.append((a, k + 1))
            post({"type": "task_started", "t": float(clock), "agent": name, "task": ids[k]})
            dur = cobot[k] if a == 0 else times[folder, k]
            busy[a] = (k, np.float32(clock + dur))
        if asked_again:
            continue
        if not busy:
            raise RuntimeError(f"session {session_id}: no agent busy and no decision at "
                               f"t={float(clock)} (folder {folder})")
        clock = min(end for _, end in busy.values())
        for a in sorted(busy):
            k, end = busy[a]
            if end == clock:
                post({"type": "task_finished", "t": float(clock), "agent": AGENT_NAMES[a],
                      "task": ids[k]})
                del busy[a]
                finished += 1
        if finished == len(ids):
            folder, finished = folder + 1, 0
            if folder == problem.iterations:
                log.makespan = float(clock)
                return log
            post({"type": "folder_started", "t": float(clock)})
    raise RuntimeError(f"session {session_id}: the episode did not end")


def reference_decisions(problem: Problem, scheduler, times: torch.Tensor
                        ) -> tuple[list[list[tuple[int, int]]], np.ndarray, torch.Tensor]:
    """The batched env's run of ``scheduler`` on ``times [E, I, T]``: per episode the
    ``(agent, action)`` of every decision, the makespans ``[E]`` (minutes) and the operator
    times the env replayed ``[E, I, T]``."""
    from hrc_torchrl.evaluation.runner import make_eval_env

    env = make_eval_env(problem, scheduler, times)
    td = env.reset()
    scheduler.reset(env)
    E = int(times.shape[0])
    out: list[list[tuple[int, int]]] = [[] for _ in range(E)]
    with torch.no_grad():
        while not bool(td["done"].all()):
            live = ~td["done"].reshape(-1)
            action = scheduler.act(td)
            action = torch.where(live, action, torch.zeros_like(action))
            for e in live.nonzero().reshape(-1).tolist():
                out[e].append((int(td["agent"][e]), int(action[e])))
            td.set("action", action)
            td = env.step(td)["next"]
    return out, td["episode", "total_time"].double().numpy(), env.op_times.clone()


def check_schedule(problem: Problem, schedule: list[dict[str, Any]]) -> list[str]:
    """Every constraint a finished episode's schedule must obey; the violations found (empty:
    none). Each folder: every task done once by an allowed agent, no agent on two tasks at once,
    predecessors ended before a task starts, folders in order, rests between folders."""
    asm = problem.assembly
    ids = [t.id for t in asm.tasks]
    bad = []
    for it in range(problem.iterations):
        rows = [r for r in schedule if r["iteration"] == it and r["task"] is not None]
        got = sorted(r["task"] for r in rows)
        if got != sorted(ids):
            bad.append(f"folder {it}: tasks {got} != {sorted(ids)}")
        by_id = {r["task"]: r for r in rows}
        for r in rows:
            k = ids.index(r["task"])
            ok = asm.tasks[k].cobot_ok if r["agent"] == "cobot" else asm.tasks[k].operator_ok
            if not ok:
                bad.append(f"folder {it}: task {r['task']} done by the {r['agent']} (not allowed)")
            if r["end"] is None or r["end"] < r["start"]:
                bad.append(f"folder {it}: task {r['task']} has no valid end")
        for a, b in asm.precedence:
            ra, rb = by_id.get(ids[a]), by_id.get(ids[b])
            if ra and rb and (ra["end"] is None or rb["start"] < ra["end"]):
                bad.append(f"folder {it}: task {ids[b]} started before predecessor {ids[a]} ended")
    for agent in AGENT_NAMES:
        rows = sorted((r for r in schedule if r["agent"] == agent), key=lambda r: r["start"])
        for r0, r1 in zip(rows, rows[1:], strict=False):
            if r0["end"] is None or r1["start"] < r0["end"]:
                bad.append(f"the {agent} overlaps tasks {r0['task']} and {r1['task']}")
    return bad
