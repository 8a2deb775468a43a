"""``python -m hrc_torchrl.live_sim [url=http://127.0.0.1:8000] [episodes=100] [seed=10000]
[noncompliance=0.0] [scheduler=...] [checkpoint=<run>] [check=true] [concurrency=1] [out=...]
[<Hydra overrides>...]``: a simulated cell driving a live service over HTTP.

Each episode is one session; its operator durations are the scenario's model's folders
(:func:`~hrc_torchrl.evaluation.runner.sample_folders` with ``seed``), the cobot's its fixed
times. With ``noncompliance=p`` the operator starts another valid task than the suggested one
with probability ``p`` at each of its decisions. ``check=true`` also runs the batched env with
the same scheduler on the same folders (the scheduler and the problem are built here from the
same overrides and ``checkpoint``) and reports whether every decision and makespan agree (with
``noncompliance=0`` they must), and checks each finished schedule against every constraint.
``token``: the service's bearer token is read from ``HRC_TORCHRL_API_TOKEN``. Prints one JSON
summary (also written to ``out`` if given); exit status 1 if a check failed, 2 on bad input.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

KEYS = {"url": "http://127.0.0.1:8000", "episodes": "100", "seed": "10000",
        "noncompliance": "0.0", "scheduler": None, "checkpoint": None, "check": "true",
        "concurrency": "1", "out": None}


def run(transport_factory, service, episodes: int, seed: int, noncompliance: float,
        scheduler: str | None, check: bool, concurrency: int = 1) -> dict:
    """Drive ``episodes`` sessions through transports from ``transport_factory()`` (one per
    worker thread); ``service``: a local :class:`~hrc_torchrl.live.session.LiveService` of the
    same problem (the folders, the reference run). Returns the summary."""
    import threading

    from hrc_torchrl.evaluation.runner import sample_folders
    from hrc_torchrl.live.cell import check_schedule, drive_episode, reference_decisions

    problem = service.problem
    name = scheduler or service.default
    times = sample_folders(problem, episodes, seed)
    ref = reference_decisions(problem, service._scheduler(name), times) if check else None
    op = ref[2] if ref is not None else times
    local = threading.local()

    def one(e: int):
        if not hasattr(local, "transport"):
            local.transport = transport_factory()
        tr = local.transport
        sid = tr.create(name)
        log = drive_episode(tr, sid, problem, op[e].numpy(), noncompliance=noncompliance,
                            rng=np.random.default_rng([seed, e]))
        violations = check_schedule(problem, tr.status(sid)["schedule"]) if check else []
        return log, violations

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max(1, concurrency)) as pool:
        results = list(pool.map(one, range(episodes)))
    wall = time.perf_counter() - t0
    logs = [r[0] for r in results]
    live = np.array([lg.makespan for lg in logs])
    out = {"scheduler": name, "scenario": problem.scenario, "episodes": episodes, "seed": seed,
           "noncompliance": noncompliance, "overridden": sum(lg.overridden for lg in logs),
           "decisions": sum(len(lg.decisions) for lg in logs),
           "events": sum(lg.events for lg in logs), "wall_s": round(wall, 2),
           "mean_makespan": float(live.mean())}
    if ref is not None:
        decisions, makespans, _ = ref
        same_dec = [lg.decisions == decisions[e] for e, lg in enumerate(logs)]
        same_mk = live == makespans
        out.update({
            "reference_mean_makespan": float(makespans.mean()),
            "makespan_cost": float(live.mean() - makespans.mean()),
            "episodes_same_decisions": int(sum(same_dec)),
            "episodes_same_makespan": int(same_mk.sum()),
            "max_abs_makespan_diff": float(np.abs(live - makespans).max()),
            "constraint_violations": [v for _, vs in results for v in vs][:20],
            "episodes_with_violations": sum(1 for _, vs in results if vs),
        })
    return out


def main(argv: Sequence[str] | None = None) -> int:
    import torch
    from hydra.errors import HydraException

    from hrc_torchrl.config import compose_config, split_cli_args
    from hrc_torchrl.errors import AssemblyError, ConfigError, check_choice, check_int, check_number
    from hrc_torchrl.live.cell import HttpTransport
    from hrc_torchrl.live.session import LiveService

    torch.set_num_threads(1)
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        opts, overrides = split_cli_args(argv, KEYS)

        def integer(key):
            v = opts[key]
            return check_int(key, int(v) if v.lstrip("-").isdigit() else v, minimum=0)

        episodes, seed, conc = integer("episodes"), integer("seed"), integer("concurrency")
        try:
            p = float(opts["noncompliance"])
        except ValueError:
            p = opts["noncompliance"]
        p = check_number("noncompliance", p, unit=True)
        check = check_choice("check", opts["check"], ("true", "false")) == "true"
        cfg = compose_config(overrides, config_name="evaluate")
        service = LiveService(cfg, scheduler=opts["scheduler"] or (
            "rl" if opts["checkpoint"] else "dispatch"), checkpoint=opts["checkpoint"])
    except (ConfigError, AssemblyError, HydraException) as exc:
        print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    token = os.environ.get("HRC_TORCHRL_API_TOKEN")
    summary = run(lambda: HttpTransport(opts["url"], token), service, episodes, seed, p,
                  opts["scheduler"], check, conc)
    text = json.dumps(summary, indent=2)
    print(text)
    if opts["out"]:
        from hrc_torchrl.files import write_text

        write_text(opts["out"], text + "\n")
    failed = check and (summary["episodes_with_violations"] > 0 or (
        p == 0 and (summary["episodes_same_decisions"] < episodes
                    or summary["episodes_same_makespan"] < episodes)))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
