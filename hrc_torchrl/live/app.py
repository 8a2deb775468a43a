"""The HTTP API of a :class:`~hrc_torchrl.live.session.LiveService` (FastAPI; OpenAPI at
``/docs`` and ``/openapi.json``) and the status page at ``/``.

=========================================== ======================================================
``GET  /api/health``                        service status (no token needed)
``POST /api/sessions``                      create a session (``{"scheduler": ..., "session": ...}``,
                                            both optional) -> 201
``GET  /api/sessions``                      every session, one line each
``GET  /api/sessions/{id}``                 one session: clock, folder, Λ, agents, next
                                            suggestions, schedule so far
``POST /api/sessions/{id}/events``          post one event (:data:`~hrc_torchrl.live.session.EVENT_TYPES`)
``GET  /api/sessions/{id}/decision``        ``?agent=cobot|operator[&t=minutes]``: the decision
``GET  /api/sessions/{id}/schedule``        the schedule so far
=========================================== ======================================================

Errors: 401 a missing or wrong bearer token, 404 an unknown
session, 409 an event that does not fit the session's state (the message names the event),
413 a body over ``max_body`` bytes, 422 a body that is not JSON or a body or query of the wrong shape, type or range.
No error changes a session. With ``token`` set, every ``/api`` route but ``health`` needs
``Authorization: Bearer <token>``; the status page reads it from the URL fragment
(``/#token=...``), which browsers never send to the server.
"""

from __future__ import annotations

import hmac
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field, StrictInt

from hrc_torchrl.live.page import STATUS_PAGE
from hrc_torchrl.live.session import (
    EVENT_TYPES,
    LIVE_SCHEDULERS,
    MAX_MINUTES,
    EventError,
    LiveService,
    UnknownSession,
)

MAX_BODY = 16 * 1024  # bytes; an event is about 100
SessionId = Annotated[str, PathParam(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")]
Minutes = Annotated[float, Field(ge=0.0, le=MAX_MINUTES, allow_inf_nan=False, strict=True)]
TaskId = StrictInt | Annotated[str, Field(min_length=1, max_length=32)]


class BodyLimit:
    """ASGI middleware: refuse (413) a request whose body is over ``max_body`` bytes, by its
    ``Content-Length`` or, without one, while reading it; the app sees the body read here."""

    def __init__(self, app, max_body: int = MAX_BODY):
        self.app, self.max_body = app, max_body

    async def _refuse(self, scope, receive, send) -> None:
        await JSONResponse({"detail": f"request body over {self.max_body} bytes"}, 413)(
            scope, receive, send)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body):
            return await self._refuse(scope, receive, send)
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body:
                return await self._refuse(scope, receive, send)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CreateSession(_Strict):
    """Body of ``POST /api/sessions``: the scheduler (default: the service's) and an optional
    session id (default: a random one)."""

    scheduler: Literal[LIVE_SCHEDULERS] | None = None  # type: ignore[valid-type]
    session: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")] | None = None


class Event(_Strict):
    """One cell event. ``t``: minutes since the session's episode began (never before the last
    accepted event); ``agent``/``task`` for task events; ``value`` (Λ ∈ [0, 1]) for ``stress``."""

    type: Literal[EVENT_TYPES]  # type: ignore[valid-type]
    t: Minutes
    agent: Literal["cobot", "operator"] | None = None
    task: TaskId | None = None
    value: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False, strict=True)] | None = None


class Option(BaseModel):
    task: int | None = Field(description="task id, or null for rest")
    score: float | None = Field(description="the scheduler's score of this option (see score_kind)")


class DecisionOut(BaseModel):
    agent: str
    t: float = Field(description="minutes")
    kind: Literal["task", "rest", "wait", "busy", "resting", "done"]
    task: int | None
    action: int = Field(description="env action: 0 rest, k task index k-1, -1 none")
    valid: list[Option]
    score_kind: Literal["q_value", "minutes_left"] | None
    folder: int


class Accepted(BaseModel):
    seq: int = Field(description="events accepted by the session so far")
    event: dict[str, Any]


def create_app(service: LiveService, *, token: str | None = None, max_body: int = MAX_BODY
               ) -> FastAPI:
    """The FastAPI app serving ``service``; ``token``: the bearer token every ``/api`` route
    but ``health`` requires (None: no authentication, for a loopback-only service)."""
    app = FastAPI(title="hrc_torchrl live scheduling", version="1",
                  description="Live sessions of a trained or rule-based scheduler for one "
                              "human-robot assembly cell (times in minutes).")

    def auth(request: Request) -> None:
        if token is None:
            return
        given = request.headers.get("authorization", "")
        scheme, _, value = given.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.encode(), token.encode()):
            raise HTTPException(401, "missing or wrong bearer token",
                                headers={"WWW-Authenticate": "Bearer"})

    app.add_middleware(BodyLimit, max_body=max_body)

    @app.exception_handler(EventError)
    async def _conflict(request: Request, exc: EventError):
        return JSONResponse({"detail": str(exc)}, 409)

    @app.exception_handler(UnknownSession)
    async def _unknown(request: Request, exc: UnknownSession):
        return JSONResponse({"detail": str(exc)}, 404)

    secured = [Depends(auth)]

    @app.get("/api/health")
    def health() -> dict[str, Any]:
        p = service.problem
        return {"status": "ok", "sessions": len(service.ids()), "scheduler": service.default,
                "scenario": p.scenario, "assembly": p.assembly.identity["name"],
                "folders_per_session": p.iterations,
                "journal": service.journal is not None}

    @app.post("/api/sessions", status_code=201, dependencies=secured)
    def create(body: CreateSession) -> dict[str, Any]:
        s = service.create(body.scheduler, body.session)
        return {"session": s.id, "scheduler": s.name, "folders": s.problem.iterations,
                "tasks": s.ids}

    @app.get("/api/sessions", dependencies=secured)
    def sessions() -> list[dict[str, Any]]:
        out = []
        for sid in service.ids():
            s = service.get(sid)
            with service.lock(sid):
                out.append({"session": sid, "scheduler": s.name, "clock": s.clock,
                            "folder": s.folder, "terminated": s.terminated, "events": s.events})
        return out

    @app.get("/api/sessions/{sid}", dependencies=secured)
    def status(sid: SessionId) -> dict[str, Any]:
        return service.status(sid)

    @app.post("/api/sessions/{sid}/events", dependencies=secured)
    def post_event(sid: SessionId, event: Event) -> Accepted:
        return Accepted(**service.post(sid, event.model_dump(exclude_none=True)))

    @app.get("/api/sessions/{sid}/decision", dependencies=secured)
    def decision(sid: SessionId, agent: Literal["cobot", "operator"],
                 t: Annotated[float | None, Query(ge=0.0, le=MAX_MINUTES,
                                                  allow_inf_nan=False)] = None) -> DecisionOut:
        return DecisionOut(**service.decide(sid, agent, t).to_dict())

    @app.get("/api/sessions/{sid}/schedule", dependencies=secured)
    def schedule(sid: SessionId) -> dict[str, Any]:
        st = service.status(sid)
        return {k: st[k] for k in ("session", "clock", "folder", "terminated", "schedule")}

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page() -> str:
        return STATUS_PAGE

    return app
