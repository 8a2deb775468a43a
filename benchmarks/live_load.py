"""Sustained load on the live service: ``--sessions`` concurrent cells (one client thread each)
drive simulated folders against ``python -m hrc_torchrl.serve`` on 127.0.0.1 for ``--seconds``;
then every session's event count on the service is compared with the events the clients had
acknowledged (no lost event) and the errors are counted. Each client loop is bounded by the
deadline and by ``--max-episodes``; a cell stopped by the deadline stops mid-folder.

    python benchmarks/live_load.py                       # 50 sessions, 60 s, dispatch
    python benchmarks/live_load.py --checkpoint <run> --scheduler rl
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from live_common import Server, Stop, Timed, percentiles_ms  # noqa: E402

from hrc_torchrl.config import compose_config  # noqa: E402
from hrc_torchrl.evaluation.runner import sample_folders  # noqa: E402
from hrc_torchrl.live.cell import HttpTransport, drive_episode  # noqa: E402
from hrc_torchrl.problem.problem import Problem  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--max-episodes", type=int, default=10_000, help="per client (a bound)")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--scheduler", default="dispatch")
    ap.add_argument("--noncompliance", type=float, default=0.2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = compose_config([], config_name="evaluate")
    from hrc_torchrl.config import problem_from_cfg

    problem: Problem = problem_from_cfg(cfg)
    times = sample_folders(problem, 500, 20000).numpy()
    with tempfile.TemporaryDirectory() as tmp:
        serve = [f"checkpoint={args.checkpoint}"] if args.checkpoint else []
        server = Server(*serve, f"scheduler={args.scheduler}", f"journal={tmp}/journal",
                        log=f"{tmp}/serve.log")
        errors: list[str] = []
        clients: list[Timed] = []
        episodes = [0] * args.sessions
        start = time.perf_counter()
        deadline = start + args.seconds

        def cell(i: int) -> None:
            tr = Timed(HttpTransport(server.url, timeout=30), deadline)
            clients.append(tr)
            rng = np.random.default_rng(i)
            try:
                for e in range(args.max_episodes):
                    sid = tr.create()
                    drive_episode(tr, sid, problem, times[(i * 7919 + e) % len(times)],
                                  noncompliance=args.noncompliance, rng=rng)
                    episodes[i] += 1
            except Stop:
                return
            except Exception as exc:  # noqa: BLE001 - every error is counted and reported
                errors.append(f"cell {i}: {type(exc).__name__}: {exc}"[:300])

        threads = [threading.Thread(target=cell, args=(i,)) for i in range(args.sessions)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=args.seconds + 120)
        wall = time.perf_counter() - start
        try:
            counts = {s["session"]: s["events"] for s in
                      HttpTransport(server.url).client.get("/api/sessions").json()}
        finally:
            server.stop()
    acked = {sid: n for tr in clients for sid, n in tr.acked.items()}
    lost = {sid: (n, counts.get(sid)) for sid, n in acked.items() if counts.get(sid) != n}
    decide = [x for tr in clients for x in tr.decide_s]
    post = [x for tr in clients for x in tr.post_s]
    out = {"sessions": args.sessions, "seconds": round(wall, 1), "scheduler": args.scheduler,
           "noncompliance": args.noncompliance, "episodes_completed": sum(episodes),
           "events_acknowledged": sum(acked.values()), "decisions": len(decide),
           "requests_per_s": round((len(decide) + len(post)) / wall, 1),
           "errors": len(errors), "first_errors": errors[:5],
           "sessions_on_service": len(counts), "lost_events": len(lost),
           "decide_under_load": percentiles_ms(decide), "event_under_load": percentiles_ms(post)}
    print(json.dumps(out, indent=2))
    sys.exit(1 if errors or lost else 0)


if __name__ == "__main__":
    main()
