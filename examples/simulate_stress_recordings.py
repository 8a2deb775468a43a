"""SYNTHETIC recordings *with a stress column*, made by the simulator: each operator of a stress
scenario (default ``stress_fatigue``: the stress setup worked by operators of the population whose
pace slows with stress, docs/populations.md §2) works one episode of folders scheduled by
``dispatch`` (re-planning, resting at the threshold). Every operator execution is written with
its folder, duration, start (minutes from the folder's start) and the stress at its start, the
Λ its duration was slowed by. For checking ``python -m hrc_torchrl.fit``'s fatigue estimate
(docs/populations.md §3) on recordings whose stress builds up with the work, as it does on a
real line; never real people's data.

    python examples/simulate_stress_recordings.py out.csv [--operators 48] [--seed 5] [key=value ...]

``key=value``: config overrides of the scenario (e.g. ``scenario.operator_model.fatigue=0.3``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from hrc_torchrl.config import make_env
from hrc_torchrl.problem.assembly import OPERATOR
from hrc_torchrl.problem.recordings import Recordings, write_recordings
from hrc_torchrl.schedulers import DispatchScheduler

COLUMNS = ("operator", "folder", "task", "duration_min", "start_min", "stress")


def simulate(scenario: str = "stress_fatigue", operators: int = 48, seed: int = 5,
             overrides: tuple[str, ...] = ()) -> Recordings:
    """One episode per operator (``operators`` envs of ``scenario``, env seed ``seed``) under
    ``dispatch`` with rests at the threshold; the operator's executions as recordings."""
    env = make_env(scenario, num_envs=operators, seed=seed, log_schedule=True,
                   overrides=list(overrides))
    if not env.problem.stress.enabled:
        raise SystemExit(f"error: scenario={scenario} has no stress model")
    rule = DispatchScheduler("replan", rest_at_threshold=True)
    td = env.reset()
    rule.reset(env)
    stress_at: dict[tuple[int, int, int], float] = {}  # (env, folder, task index) -> Λ
    while not bool(td["done"].all()):
        action = rule.act(td)
        assigning = (action > 0) & (env.agent == OPERATOR) & ~td["done"].squeeze(-1)
        for e in torch.nonzero(assigning).flatten().tolist():
            stress_at[(e, int(env.iter_index[e]), int(action[e]) - 1)] = float(env.stress[e])
        td = env.step(td.set("action", action))["next"]
    asm = env.problem.assembly
    rows = []
    for e in range(operators):
        folder_start: dict[int, float] = {}
        schedule = env.schedule(e)
        for r in schedule:
            if r["task"] is not None:
                folder_start[r["iteration"]] = min(folder_start.get(r["iteration"], r["start"]),
                                                   r["start"])
        for r in schedule:
            if r["agent"] != "operator":
                continue
            k, f = asm.index_of(r["task"]), r["iteration"]
            rows.append((e, f, k, r["end"] - r["start"], r["start"] - folder_start[f],
                         stress_at[(e, f, k)]))
    x = np.array(rows, dtype=np.float64)
    n = x.shape[0]
    return Recordings(assembly=asm, operators=tuple(f"sim-{e + 1}" for e in range(operators)),
                      operator=x[:, 0].astype(np.int64), folder=x[:, 1].astype(np.int64),
                      task=x[:, 2].astype(np.int64), duration=x[:, 3],
                      agent=np.full(n, OPERATOR, np.int8), start=x[:, 4], stress=x[:, 5],
                      columns=COLUMNS, source=f"simulated {scenario}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--scenario", default="stress_fatigue")
    ap.add_argument("--operators", type=int, default=48)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("overrides", nargs="*", metavar="key=value")
    args = ap.parse_intermixed_args()
    rec = simulate(args.scenario, args.operators, args.seed, tuple(args.overrides))
    path = write_recordings(Path(args.out), rec, comments=[
        f"SYNTHETIC task executions simulated on scenario {args.scenario} under dispatch "
        f"(rests at the threshold); {args.operators} operators, env seed {args.seed}",
        "Regenerate: python examples/simulate_stress_recordings.py " + " ".join(
            [args.out, "--scenario", args.scenario, "--operators", str(args.operators),
             "--seed", str(args.seed), *args.overrides])])
    print(f"wrote {path}: {rec.summary()}")
