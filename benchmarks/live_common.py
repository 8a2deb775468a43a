"""Shared by the live benchmarks: a ``python -m hrc_torchrl.serve`` subprocess on a free
loopback port, and a transport wrapper that times each call."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]


class Server:
    """The service in a subprocess on 127.0.0.1 (stopped with SIGTERM by :meth:`stop`)."""

    def __init__(self, *args: str, log: str | os.PathLike):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
        self.log = open(log, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "hrc_torchrl.serve",
                                      f"port={self.port}", *args], cwd=REPO, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited: {Path(log).read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/api/health", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.2)
        raise RuntimeError("the service did not start within 120 s")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=30)
        self.log.close()


class Stop(Exception):
    """Raised by :class:`Timed` past its deadline."""


class Timed:
    """Wraps a transport: records the seconds of every ``decide`` and ``post`` call, counts the
    acknowledged events per session, and raises :class:`Stop` once ``deadline`` (a
    ``time.perf_counter`` value) has passed."""

    def __init__(self, inner, deadline: float = float("inf")):
        self.inner, self.deadline = inner, deadline
        self.decide_s: list[float] = []
        self.post_s: list[float] = []
        self.acked: dict[str, int] = {}

    def _check(self):
        if time.perf_counter() > self.deadline:
            raise Stop

    def create(self, scheduler=None):
        self._check()
        return self.inner.create(scheduler)

    def decide(self, sid, agent, t):
        self._check()
        t0 = time.perf_counter()
        out = self.inner.decide(sid, agent, t)
        self.decide_s.append(time.perf_counter() - t0)
        return out

    def post(self, sid, event):
        self._check()
        t0 = time.perf_counter()
        out = self.inner.post(sid, event)
        self.post_s.append(time.perf_counter() - t0)
        self.acked[sid] = self.acked.get(sid, 0) + 1
        return out

    def status(self, sid):
        return self.inner.status(sid)


def percentiles_ms(seconds: list[float]) -> dict[str, float]:
    a = np.asarray(seconds) * 1e3
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3),
            "max_ms": round(float(a.max()), 3)}
