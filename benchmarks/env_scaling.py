"""How the batched env's cost grows with the assembly size (number of tasks).

    python benchmarks/env_scaling.py                        # 20, 100, 500 tasks at N = 256, 4096
    python benchmarks/env_scaling.py --tasks 20 50 100 200 500 --num-envs 4096 --precedence 0.02

Generated assemblies: ``T`` tasks, about 35% operator-only, 35% cobot-only, 30% common, times
uniform in [0.2, 1.2] min, gaussian operator model (σ = 0.05), optionally random precedence
pairs (each forward pair with probability ``--precedence``). Random valid actions through
``step_and_maybe_reset``; steps/s counts env steps (decisions), so an episode of ``T`` tasks is
``T`` steps.
"""

from __future__ import annotations

import argparse
import random
import time

import torch

from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import GaussianTimeModel
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.sim import HRCSchedulingEnv


def generated_assembly(num_tasks: int, precedence: float, seed: int) -> Assembly:
    rng = random.Random(seed)
    tasks = []
    for i in range(num_tasks):
        kind = rng.random()
        agents = ["operator"] if kind < 0.35 else ["cobot"] if kind < 0.7 else ["cobot", "operator"]
        t = {"id": i + 1, "agents": agents}
        if "cobot" in agents:
            t["cobot_time"] = round(rng.uniform(0.2, 1.2), 3)
        if "operator" in agents:
            t["operator_mean"] = round(rng.uniform(0.2, 1.2), 3)
            t["operator_sd"] = 0.05
        tasks.append(t)
    pairs = [[a, b] for a in range(1, num_tasks + 1) for b in range(a + 1, num_tasks + 1)
             if precedence > 0 and rng.random() < precedence]
    return Assembly.from_dict({"name": f"generated-{num_tasks}", "tasks": tasks,
                               "precedence": pairs})


def measure(asm: Assembly, n: int, steps: int, warmup: int, device: str) -> float:
    env = HRCSchedulingEnv(Problem(asm, GaussianTimeModel(asm, sigma=0.05)), num_envs=n, seed=0,
                           device=device)
    td = env.reset()
    for _ in range(warmup):
        td = env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)
    t0 = time.perf_counter()
    for _ in range(steps):
        td = env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return n * steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", type=int, nargs="+", default=[20, 100, 500])
    p.add_argument("--num-envs", type=int, nargs="+", default=[256, 4096])
    p.add_argument("--precedence", type=float, default=0.0)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"env steps/s vs assembly size | precedence p={args.precedence} | device={args.device} "
          f"threads={args.threads} | torch {torch.__version__}")
    print(f"{'tasks':>6} | {'precedence pairs':>16} | " + " | ".join(
        f"N={n:>6} steps/s" for n in args.num_envs))
    for t in args.tasks:
        asm = generated_assembly(t, args.precedence, seed=t)
        rates = [measure(asm, n, args.steps, args.warmup, args.device) for n in args.num_envs]
        print(f"{t:>6} | {len(asm.precedence):>16} | " + " | ".join(
            f"{r:>15,.0f}" for r in rates))


if __name__ == "__main__":
    main()
