"""Live sessions in process and through the FastAPI app (TestClient): a session decides exactly
as the batched env does, accepts every feasible event (non-compliance included), refuses an
infeasible one with the state unchanged, survives a restart through its journal; the HTTP layer
validates every request and never lets a bad one change a session."""

from __future__ import annotations

import copy
import json
import warnings

import httpx
import numpy as np
import pytest
import torch

from hrc_torchrl import serve as serve_args
from hrc_torchrl.config import compose_config, make_env_from_cfg
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation.runner import sample_folders
from hrc_torchrl.learn.dqn import make_qvalue_actor
from hrc_torchrl.live.app import create_app
from hrc_torchrl.live.cell import (
    LocalTransport,
    check_schedule,
    drive_episode,
    reference_decisions,
)
from hrc_torchrl.live.session import EventError, JournalError, LiveService, UnknownSession

with warnings.catch_warnings():  # starlette 1.x: "Using httpx with TestClient is deprecated"
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

SMALL = """
name: small
tasks:
  - {id: 1, agents: [operator], operator_mean: 0.5, operator_sd: 0.1}
  - {id: 2, agents: [cobot, operator], cobot_time: 0.4, operator_mean: 0.3, operator_sd: 0.05}
  - {id: 3, agents: [cobot], cobot_time: 0.6}
  - {id: 4, agents: [cobot, operator], cobot_time: 0.5, operator_mean: 0.6, operator_sd: 0.1}
  - {id: 5, agents: [cobot], cobot_time: 0.2}
precedence: [[1, 3], [2, 4]]
"""


def _cfg(*overrides: str):
    return compose_config(list(overrides), config_name="evaluate")


@pytest.fixture(scope="module")
def dispatch_service() -> LiveService:
    return LiveService(_cfg(), scheduler="dispatch")


@pytest.fixture(scope="module")
def random_policy():
    """An untrained Q-network (deterministic init): its argmax is as good a test of the rl path
    as a trained one's, and needs no training run."""
    torch.manual_seed(3)
    cfg = compose_config([])
    env = make_env_from_cfg(cfg, num_envs=1, seed=0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, cfg.network, env=env)
    return actor.eval()


def _same_as_batched(service: LiveService, name: str, episodes: int, seed: int = 10000):
    times = sample_folders(service.problem, episodes, seed)
    decisions, makespans, op = reference_decisions(service.problem, service._scheduler(name),
                                                   times)
    tr = LocalTransport(service)
    for e in range(episodes):
        sid = tr.create(name)
        log = drive_episode(tr, sid, service.problem, op[e].numpy())
        assert log.decisions == decisions[e], f"episode {e}: decisions differ"
        assert log.makespan == makespans[e], f"episode {e}: {log.makespan} != {makespans[e]}"
        assert check_schedule(service.problem, service.get(sid).schedule) == []
        assert service.get(sid).terminated
    return makespans


def test_dispatch_decides_as_the_batched_env(dispatch_service):
    _same_as_batched(dispatch_service, "dispatch", 60)
    _same_as_batched(dispatch_service, "dispatch_greedy", 10)


def test_dispatch_with_precedence_and_the_stress_setup(tmp_path):
    (tmp_path / "small.yaml").write_text(SMALL)
    _same_as_batched(LiveService(_cfg(f"assembly={tmp_path / 'small.yaml'}"),
                                 scheduler="dispatch"), "dispatch", 40)
    # 15 folders per episode, rests between folders while Λ ≥ Λ*
    svc = LiveService(_cfg("scenario=stress"), scheduler="dispatch")
    _same_as_batched(svc, "dispatch", 2)


def test_rl_decides_as_the_batched_env_and_reports_q_values(random_policy):
    svc = LiveService(_cfg(), scheduler="rl", policy=(random_policy, "paper"))
    _same_as_batched(svc, "rl", 40)
    s = svc.create()
    d = svc.decide(s.id, "cobot")
    td = s.env.observe()
    q = random_policy(td.select("observation", "action_mask").clone())["action_value"][0]
    valid = td["action_mask"][0]
    assert d.score_kind == "q_value" and d.kind == "task"
    assert [o["score"] for o in d.valid] == pytest.approx(q[valid].tolist())
    assert d.action == int(torch.where(valid, q, -torch.inf).argmax())


def test_dispatch_scores_are_the_rules_estimates(dispatch_service):
    s = dispatch_service.create()
    d = dispatch_service.decide(s.id, "operator", 0.0)
    assert d.score_kind == "minutes_left" and d.kind == "task"
    best = min(o["score"] for o in d.valid)
    assert next(o["score"] for o in d.valid if o["task"] == d.task) == pytest.approx(best)
    assert {o["task"] for o in d.valid} == {t.id for t in s.assembly.tasks if t.operator_ok}


def test_noncompliance_completes_every_folder_within_the_constraints(dispatch_service):
    problem = dispatch_service.problem
    times = sample_folders(problem, 40, 777)
    _, makespans, op = reference_decisions(problem, dispatch_service._scheduler("dispatch"), times)
    tr = LocalTransport(dispatch_service)
    live, overridden = [], 0
    for e in range(40):
        sid = tr.create()
        log = drive_episode(tr, sid, problem, op[e].numpy(), noncompliance=0.2,
                            rng=np.random.default_rng(e))
        assert dispatch_service.get(sid).terminated
        assert check_schedule(problem, dispatch_service.get(sid).schedule) == []
        live.append(log.makespan)
        overridden += log.overridden
    assert overridden > 10  # the operator really did other tasks
    assert np.mean(live) > makespans.mean() - 0.5  # a cost (or noise), never a free lunch


def _snapshot(service: LiveService, sid: str):
    s = service.get(sid)
    return s.env.state.clone(), copy.deepcopy(s.schedule), s.events, s.resting_since


def _same_tensors(a, b) -> bool:
    """Leaf by leaf, NaN equal to NaN (the unknown operator durations are NaN)."""
    return all(torch.equal(x.nan_to_num(-7.0), y.nan_to_num(-7.0))
               for x, y in zip(a.values(True, True), b.values(True, True), strict=True))


def _unchanged(service, sid, before):
    state, schedule, events, resting = _snapshot(service, sid)
    assert _same_tensors(state, before[0]), "the state changed"
    assert (schedule, events, resting) == before[1:]


def test_infeasible_events_are_refused_and_change_nothing(tmp_path):
    (tmp_path / "small.yaml").write_text(SMALL)
    svc = LiveService(_cfg(f"assembly={tmp_path / 'small.yaml'}"), scheduler="dispatch",
                      journal=str(tmp_path / "journal"))
    sid = svc.create(session_id="cell-1").id
    ok = [{"type": "folder_started", "t": 0.0},
          {"type": "task_started", "t": 0.0, "agent": "operator", "task": 2},
          {"type": "task_started", "t": 0.1, "agent": "cobot", "task": 5},
          {"type": "task_finished", "t": 0.3, "agent": "cobot", "task": 5}]
    for ev in ok:
        svc.post(sid, ev)
    lines = svc.journal.path(sid).read_text().splitlines()
    bad = {
        "already done": {"type": "task_started", "t": 0.4, "agent": "cobot", "task": 5},
        "in progress": {"type": "task_started", "t": 0.4, "agent": "cobot", "task": 2},
        "not allowed": {"type": "task_started", "t": 0.4, "agent": "cobot", "task": 1},
        "precedence": {"type": "task_started", "t": 0.4, "agent": "cobot", "task": 4},
        "backwards": {"type": "task_started", "t": 0.2, "agent": "cobot", "task": 3},
        "busy with task 2": {"type": "task_started", "t": 0.4, "agent": "operator", "task": 1},
        "works on task 2": {"type": "task_finished", "t": 0.4, "agent": "operator", "task": 1},
        "is idle": {"type": "task_finished", "t": 0.4, "agent": "cobot", "task": 3},
        "unknown task": {"type": "task_started", "t": 0.4, "agent": "cobot", "task": 99},
        "agent must be": {"type": "task_started", "t": 0.4, "agent": "robot", "task": 3},
        "event type": {"type": "teleport", "t": 0.4},
        "finite number": {"type": "task_started", "t": float("nan"), "agent": "cobot", "task": 3},
        "rest not allowed": {"type": "rest_started", "t": 0.4},
        "no rest is in progress": {"type": "rest_finished", "t": 0.4},
        "stress level": {"type": "stress", "t": 0.4, "value": 1.5},
        "already has tasks": {"type": "folder_started", "t": 0.4},
    }
    for why, ev in bad.items():
        before = _snapshot(svc, sid)
        with pytest.raises(EventError, match=why) as err:
            svc.post(sid, ev)
        if ev["type"] in ("task_started", "task_finished") and why not in ("event type",):
            assert ev["type"] in str(err.value)  # the message names the event
        _unchanged(svc, sid, before)
    assert svc.journal.path(sid).read_text().splitlines() == lines  # nothing journalled
    with pytest.raises(UnknownSession, match="unknown session 'nope'"):
        svc.post("nope", ok[0])
    with pytest.raises(EventError, match="exists already"):
        svc.create(session_id="cell-1")
    with pytest.raises(EventError, match="before the session's last event"):
        svc.decide(sid, "cobot", 0.1)
    # a feasible but unsuggested event is accepted: the cobot takes task 3 once 1 is done
    svc.post(sid, {"type": "task_finished", "t": 0.5, "agent": "operator", "task": 2})
    svc.post(sid, {"type": "task_started", "t": 0.5, "agent": "operator", "task": 1})
    assert svc.decide(sid, "cobot").kind == "task"  # task 4 (after 2) is open to the cobot


def test_journal_replay_resumes_sessions(tmp_path, dispatch_service):
    cfg = _cfg()
    svc = LiveService(cfg, scheduler="dispatch", journal=str(tmp_path))
    tr = LocalTransport(svc)
    problem = svc.problem
    times = sample_folders(problem, 2, 5)
    done = drive_episode(tr, tr.create(), problem, times[0].numpy()).session
    half = tr.create()
    svc.post(half, {"type": "folder_started", "t": 0.0})
    for agent in ("cobot", "operator"):
        d = svc.decide(half, agent)
        svc.post(half, {"type": "task_started", "t": 0.0, "agent": agent, "task": d.task})
    svc.post(half, {"type": "task_finished", "t": 0.47, "agent": "cobot",
                    "task": svc.get(half).schedule[0]["task"]})
    expect = svc.decide(half, "cobot").to_dict()
    status = svc.status(half)
    # a torn last line (killed mid-write, never acknowledged) is cut off
    with open(svc.journal.path(half), "ab") as f:
        f.write(b'{"kind":"event","seq":99,"ev')
    again = LiveService(cfg, scheduler="dispatch", journal=str(tmp_path))
    assert sorted(again.ids()) == sorted([done, half])
    assert again.status(half) == status
    assert again.decide(half, "cobot").to_dict() == expect
    assert again.get(done).terminated and again.status(done) == svc.status(done)
    # a corrupt line in the middle, or a journal of another problem, is refused loudly
    path = again.journal.path(half)
    good = path.read_text()
    path.write_text(good.replace('"kind":"event"', '"kind":"evnt"', 1))
    with pytest.raises(JournalError, match="expected a create or event record"):
        LiveService(cfg, scheduler="dispatch", journal=str(tmp_path))
    path.write_text(good)
    with pytest.raises(JournalError, match="was written for"):
        LiveService(_cfg("scenario=stress"), scheduler="dispatch", journal=str(tmp_path))


def test_service_refuses_what_it_cannot_run(random_policy):
    with pytest.raises(ConfigError, match="scheduler=rl: no checkpoint given"):
        LiveService(_cfg(), scheduler="rl")
    with pytest.raises(ConfigError, match="scheduler=static: not available live"):
        LiveService(_cfg(), scheduler="static")
    with pytest.raises(ConfigError, match="unknown"):
        LiveService(_cfg(), scheduler="bogus")
    with pytest.raises(ConfigError, match="needs an API token"):
        serve_args.build(["host=0.0.0.0", "scheduler=dispatch", "journal="], env={})
    with pytest.raises(ConfigError, match="at least 16 characters"):
        serve_args.build(["host=0.0.0.0", "scheduler=dispatch", "journal="],
                         env={"HRC_TORCHRL_API_TOKEN": "short"})
    with pytest.raises(ConfigError, match="port"):
        serve_args.build(["port=99999", "scheduler=dispatch", "journal="], env={})
    with pytest.raises(ConfigError, match="checkpoint not found"):
        serve_args.build(["checkpoint=/nonexistent/run", "journal="], env={})
    app, host, port, service = serve_args.build(
        ["host=0.0.0.0", "port=8123", "scheduler=dispatch", "journal=", "scenario=bimodal"],
        env={"HRC_TORCHRL_API_TOKEN": "x" * 20})
    assert (host, port, service.problem.scenario, service.journal) == ("0.0.0.0", 8123,
                                                                        "bimodal", None)


# ---------------------------------------------------------------------------- the HTTP layer
TOKEN = "t0ken-for-the-tests-0123"


@pytest.fixture()
def client(tmp_path):
    svc = LiveService(_cfg(), scheduler="dispatch", journal=str(tmp_path))
    with TestClient(create_app(svc, token=TOKEN)) as c:
        c.headers["Authorization"] = f"Bearer {TOKEN}"
        c.service = svc
        yield c


def test_api_round_trip(client):
    assert client.get("/api/health").json()["status"] == "ok"
    r = client.post("/api/sessions", json={"session": "line-3"})
    assert r.status_code == 201 and r.json()["session"] == "line-3"
    d = client.get("/api/sessions/line-3/decision", params={"agent": "cobot", "t": 0}).json()
    assert d["kind"] == "task" and d["score_kind"] == "minutes_left" and d["valid"]
    r = client.post("/api/sessions/line-3/events",
                    json={"type": "task_started", "t": 0, "agent": "cobot", "task": d["task"]})
    assert r.status_code == 200 and r.json()["seq"] == 1
    sched = client.get("/api/sessions/line-3/schedule").json()["schedule"]
    assert sched == [{"task": d["task"], "agent": "cobot", "start": 0.0, "end": None,
                      "iteration": 0}]
    st = client.get("/api/sessions/line-3").json()
    assert st["agents"]["cobot"]["task"] == d["task"] and st["next"]["cobot"]["kind"] == "busy"
    assert [s["session"] for s in client.get("/api/sessions").json()] == ["line-3"]
    schema = client.get("/openapi.json").json()
    assert "/api/sessions/{sid}/events" in schema["paths"] and "Event" in str(schema)
    assert client.get("/docs").status_code == 200
    assert "<svg" in client.get("/").text


def test_api_refuses_bad_requests_and_changes_nothing(client):
    client.post("/api/sessions", json={"session": "s1"})
    client.post("/api/sessions/s1/events", json={"type": "folder_started", "t": 0})
    journal = client.service.journal.path("s1")
    before = client.get("/api/sessions/s1").json(), journal.read_bytes()
    ev = {"type": "task_started", "t": 0.1, "agent": "cobot", "task": 11}
    url = "/api/sessions/s1/events"
    cases = [
        (401, {"headers": {"Authorization": "Bearer wrong-token-wrong-token"}, "json": ev}),
        (401, {"headers": {"Authorization": "Basic " + TOKEN}, "json": ev}),
        (422, {"json": {**ev, "extra": 1}}),
        (422, {"json": {**ev, "t": "0.1"}}),
        (422, {"json": {**ev, "t": -1}}),
        (422, {"json": {**ev, "t": 1e300}}),
        (422, {"json": {**ev, "agent": "robot"}}),
        (422, {"json": {**ev, "task": 1.5}}),
        (422, {"json": {**ev, "type": "teleport"}}),
        (422, {"content": b"{not json", "headers": {"Content-Type": "application/json"}}),
        (422, {"json": [ev]}),
        (413, {"content": b"{" + b" " * 20000 + b"}",
               "headers": {"Content-Type": "application/json"}}),
        (409, {"json": {**ev, "task": 1}}),  # task 1 is the operator's
        (409, {"json": {**ev, "t": 0.0, "type": "task_finished"}}),
    ]
    for status, kw in cases:
        headers = httpx.Headers(client.headers)
        headers.update(kw.pop("headers", {}))
        r = client.post(url, headers=headers, **kw)
        assert r.status_code == status, (kw, r.text)
        assert "detail" in r.json()
    r = client.post(url, json={**ev, "task": 1})
    assert "task_started" in r.json()["detail"] and "not allowed" in r.json()["detail"]
    assert client.post("/api/sessions/ghost/events", json=ev).status_code == 404
    assert client.post("/api/sessions/../x/events", json=ev).status_code in (404, 422)
    assert client.get("/api/sessions/s1/decision", params={"agent": "cobot",
                                                          "t": "nan"}).status_code == 422
    assert client.get("/api/sessions/s1/decision", params={"agent": "x"}).status_code == 422
    assert client.get("/api/sessions/s1", headers={"Authorization": ""}).status_code == 401
    assert client.post("/api/sessions", json={"session": "bad id!"}).status_code == 422
    assert client.post("/api/sessions", json={"scheduler": "static"}).status_code == 422
    assert (client.get("/api/sessions/s1").json(), journal.read_bytes()) == before
    assert json.loads(journal.read_bytes().splitlines()[-1])["event"]["type"] == "folder_started"


def test_an_event_that_cannot_be_journalled_is_undone(tmp_path, monkeypatch):
    svc = LiveService(_cfg(), scheduler="dispatch", journal=str(tmp_path))
    sid = svc.create().id
    svc.post(sid, {"type": "task_started", "t": 0.0, "agent": "cobot", "task": 18})
    before = _snapshot(svc, sid)

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(svc.journal, "append", full_disk)
    with pytest.raises(OSError, match="No space"):
        svc.post(sid, {"type": "task_finished", "t": 0.878, "agent": "cobot", "task": 18})
    _unchanged(svc, sid, before)
    monkeypatch.undo()
    svc.post(sid, {"type": "task_finished", "t": 0.878, "agent": "cobot", "task": 18})
    assert svc.get(sid).schedule[0]["end"] == pytest.approx(0.878)


def test_pace_aware_policy_decides_as_the_batched_env():
    """The recipe's residual on the ``hedged`` observation (its untrained greedy policy,
    dispatch_hedged) runs live on the population scenarios as it does in the batched env: the
    live env's pace estimate learns from the reported completions (without them it would stay
    at the prior and decisions would differ)."""
    env = make_env_from_cfg(compose_config(["scenario=population", "+experiment=population"]),
                            num_envs=1, seed=0)
    torch.manual_seed(0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched,
                              {"num_cells": [16, 16], "prior": "makespan"}, env=env).eval()
    svc = LiveService(_cfg("scenario=population"), scheduler="rl", policy=(actor, "hedged"))
    _same_as_batched(svc, "rl", 12)
    s = svc.create()
    assert s.env.obs_mode == "hedged" and s.env.pace is not None
    # a shift: what was learnt of the operator carries to its next folders, live as batched
    svc = LiveService(_cfg("scenario=shift"), scheduler="rl", policy=(actor, "hedged"))
    _same_as_batched(svc, "rl", 2)
