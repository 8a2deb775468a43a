"""Decision latency of a live session, in process and over HTTP (p50 / p99, milliseconds).

In process: :meth:`LiveService.decide` on every decision of simulated episodes (high_variance,
setup 1). Over HTTP: the same cell driven through ``GET /api/sessions/{id}/decision`` against
``python -m hrc_torchrl.serve`` on 127.0.0.1 (a subprocess; journal on, fsync on), with the event
``POST`` latency (journal append + fsync included) alongside. One client thread, torch at 1
thread; the client and the service share the machine.

    python benchmarks/live_latency.py                          # dispatch
    python benchmarks/live_latency.py --checkpoint <run>       # + rl
    python benchmarks/live_latency.py --episodes 200 --http-episodes 50
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from live_common import Server, Timed, percentiles_ms  # noqa: E402

from hrc_torchrl.config import compose_config  # noqa: E402
from hrc_torchrl.evaluation.runner import sample_folders  # noqa: E402
from hrc_torchrl.live.cell import HttpTransport, LocalTransport, drive_episode  # noqa: E402
from hrc_torchrl.live.session import LiveService  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="a trained run: also time rl")
    ap.add_argument("--episodes", type=int, default=200, help="in-process episodes per scheduler")
    ap.add_argument("--http-episodes", type=int, default=50, help="HTTP episodes per scheduler")
    ap.add_argument("--seed", type=int, default=10000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    names = ["dispatch"] + (["rl"] if args.checkpoint else [])
    cfg = compose_config([], config_name="evaluate")
    service = LiveService(cfg, scheduler=names[-1], checkpoint=args.checkpoint)
    problem = service.problem
    times = sample_folders(problem, max(args.episodes, args.http_episodes), args.seed)
    out = {"machine": platform.processor() or platform.machine(), "torch_threads": 1,
           "scenario": problem.scenario}
    for name in names:
        local = Timed(LocalTransport(service))
        for e in range(args.episodes):
            drive_episode(local, local.create(name), problem, times[e].numpy())
        out[f"{name}_in_process_decide"] = percentiles_ms(local.decide_s)
        out[f"{name}_in_process_event"] = percentiles_ms(local.post_s)
    with tempfile.TemporaryDirectory() as tmp:
        serve_args = [f"checkpoint={args.checkpoint}"] if args.checkpoint else ["scheduler=dispatch"]
        server = Server(*serve_args, f"journal={tmp}/journal", log=f"{tmp}/serve.log")
        try:
            for name in names:
                remote = Timed(HttpTransport(server.url))
                for e in range(args.http_episodes):
                    drive_episode(remote, remote.create(name), problem, times[e].numpy())
                out[f"{name}_http_decide"] = percentiles_ms(remote.decide_s)
                out[f"{name}_http_event_fsync"] = percentiles_ms(remote.post_s)
        finally:
            server.stop()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
