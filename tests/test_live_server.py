"""The live service as a real process (``python -m hrc_torchrl.serve`` under uvicorn on
127.0.0.1): a simulated cell over HTTP decides exactly as the batched env (``rl`` from a trained
checkpoint, ``dispatch``), a SIGKILL in the middle of a folder loses no acknowledged event and
the restarted service gives the same next decision, and the status page renders in a real
headless browser (Debian's ``chromium``)."""

from __future__ import annotations

import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from tiny_runs import SUBPROCESS_ENV, TINY_TRAIN

from hrc_torchrl.config import compose_config
from hrc_torchrl.evaluation.runner import sample_folders
from hrc_torchrl.live.cell import HttpTransport, drive_episode
from hrc_torchrl.live.session import LiveService
from hrc_torchrl.live_sim import run as run_cell

pytestmark = pytest.mark.slow  # long end-to-end runs (pyproject.toml's markers)

REPO = Path(__file__).resolve().parents[1]
ENV = SUBPROCESS_ENV
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").is_file()
                                        else None)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    from hrc_torchrl.config import compose_config
    from hrc_torchrl.train import train

    run = tmp_path_factory.mktemp("live") / "run"
    train(compose_config(TINY_TRAIN), run)  # the CLI's training, without its interpreter start
    assert (run / "checkpoints" / "best.pt").is_file()
    return run


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``python -m hrc_torchrl.serve`` in a subprocess on a free loopback port."""

    def __init__(self, *args: str, log: Path):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(log, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "hrc_torchrl.serve",
                                      f"port={self.port}", *args], cwd=REPO, env=ENV,
                                     stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, Path(log).read_text()[-3000:]
            try:
                if httpx.get(self.url + "/api/health", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.2)
        raise AssertionError(f"the service did not start: {Path(log).read_text()[-3000:]}")

    def kill(self, sig=signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=30)
        self.log.close()


@pytest.fixture(scope="module")
def local(run_dir) -> LiveService:
    """The same problem and schedulers in this process (folders, reference runs)."""
    return LiveService(compose_config([], config_name="evaluate"), scheduler="rl",
                       checkpoint=str(run_dir))


def test_http_cell_decides_as_the_batched_env(run_dir, local, tmp_path):
    server = Server(f"checkpoint={run_dir}", f"journal={tmp_path / 'j'}",
                    log=tmp_path / "serve.log")
    try:
        for name in ("rl", "dispatch"):
            out = run_cell(lambda: HttpTransport(server.url), local, 20, 10000, 0.0, name, True,
                           concurrency=2)
            assert out["episodes_same_decisions"] == 20, out
            assert out["episodes_same_makespan"] == 20 and out["max_abs_makespan_diff"] == 0.0
            assert out["episodes_with_violations"] == 0
    finally:
        server.kill(signal.SIGTERM)


class Counting(HttpTransport):
    """Counts the events the service acknowledged, per session."""

    def __init__(self, url: str):
        super().__init__(url, timeout=10)
        self.acked: dict[str, int] = {}

    def post(self, session_id, event):
        out = super().post(session_id, event)
        self.acked[session_id] = self.acked.get(session_id, 0) + 1
        return out


def test_sigkill_mid_folder_loses_nothing(run_dir, local, tmp_path):
    journal = tmp_path / "journal"
    server = Server(f"checkpoint={run_dir}", f"journal={journal}", log=tmp_path / "a.log")
    problem = local.problem
    times = sample_folders(problem, 40, 4242)
    tr = Counting(server.url)
    # one session stopped in the middle of its folder, deterministically
    sid = tr.create("rl")
    tr.post(sid, {"type": "folder_started", "t": 0.0})
    first = {}
    for agent in ("cobot", "operator"):
        d = tr.decide(sid, agent, 0.0)
        first[agent] = d["task"]
        tr.post(sid, {"type": "task_started", "t": 0.0, "agent": agent, "task": d["task"]})
    cobot_end = float(problem.assembly.tasks[[t.id for t in problem.assembly.tasks]
                                             .index(first["cobot"])].cobot_time)
    tr.post(sid, {"type": "task_finished", "t": cobot_end, "agent": "cobot",
                  "task": first["cobot"]})
    before = tr.status(sid)
    nxt = tr.decide(sid, "cobot", cobot_end)
    assert nxt["kind"] == "task" and before["agents"]["operator"]["task"] == first["operator"]
    # ... and others being driven while the process is killed
    errors = []

    def drive():
        try:
            for e in range(40):
                drive_episode(tr, tr.create("dispatch" if e % 2 else "rl"), problem,
                              times[e].numpy())
        except (httpx.TransportError, RuntimeError) as exc:
            errors.append(exc)

    worker = threading.Thread(target=drive)
    worker.start()
    time.sleep(1.5)
    server.kill(signal.SIGKILL)
    worker.join(timeout=60)
    assert errors, "the kill should have interrupted the driving"
    restarted = Server(f"checkpoint={run_dir}", f"journal={journal}", log=tmp_path / "b.log")
    try:
        again = HttpTransport(restarted.url)
        assert again.status(sid) == before
        assert again.decide(sid, "cobot", cobot_end) == nxt
        ids = {s["session"]: s["events"] for s in again.client.get("/api/sessions").json()}
        assert set(tr.acked) <= set(ids)
        for s, n in tr.acked.items():  # every acknowledged event is there (+1: unanswered)
            assert n <= ids[s] <= n + 1, (s, n, ids[s])
        # the resumed session goes on
        r = again.post(sid, {"type": "task_started", "t": cobot_end, "agent": "cobot",
                             "task": nxt["task"]})
        assert r["seq"] == before["events"] + 1
    finally:
        restarted.kill(signal.SIGTERM)


def _chromium(url: str, tmp_path: Path, *mode: str) -> subprocess.CompletedProcess:
    profile = tmp_path / "chromium-profile"
    return subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--no-first-run", f"--user-data-dir={profile}", "--virtual-time-budget=5000",
         "--window-size=1000,700", *mode, url],
        capture_output=True, timeout=120, cwd=tmp_path)


def test_status_page_in_a_headless_browser(tmp_path):
    if CHROMIUM is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is not installed but CI=true: .ci/run must install it "
                        "(apt-get install -y chromium)")
        pytest.skip("chromium is not installed (apt-get install -y chromium): the status page "
                    "was not checked in a browser")
    server = Server("scheduler=dispatch", f"journal={tmp_path / 'j'}", log=tmp_path / "s.log")
    try:
        tr = HttpTransport(server.url)
        sid = tr.create()
        tr.post(sid, {"type": "folder_started", "t": 0.0})
        posted = []
        for agent in ("cobot", "operator"):
            d = tr.decide(sid, agent, 0.0)
            tr.post(sid, {"type": "task_started", "t": 0.0, "agent": agent, "task": d["task"]})
            posted.append(d["task"])
        tr.post(sid, {"type": "task_finished", "t": 0.5, "agent": "cobot", "task": posted[0]})
        nxt = tr.decide(sid, "cobot", 0.5)
        tr.post(sid, {"type": "task_started", "t": 0.5, "agent": "cobot", "task": nxt["task"]})
        posted.append(nxt["task"])
        _page_checks(f"{server.url}/?session={sid}", sid, posted, tmp_path)
    finally:
        server.kill(signal.SIGTERM)


def _page_checks(page: str, sid: str, posted: list, tmp_path: Path) -> None:
    dom = _chromium(page, tmp_path, "--dump-dom")
    html = dom.stdout.decode()
    assert dom.returncode == 0 and 'data-loaded="1"' in html, dom.stderr.decode()[-2000:]
    for task in posted:
        assert f'data-task="{task}"' in html  # the Gantt bars of the events just posted
    assert sid in html and "in progress" in html and "0.500" in html
    shot = tmp_path / "status.png"
    proc = _chromium(page, tmp_path, f"--screenshot={shot}")
    assert proc.returncode == 0 and shot.is_file(), proc.stderr.decode()[-2000:]
    from PIL import Image

    img = Image.open(io.BytesIO(shot.read_bytes())).convert("RGB")
    colours = img.getcolors(maxcolors=1 << 20)
    assert img.size == (1000, 700) and len(colours) > 8, "the screenshot is blank"
