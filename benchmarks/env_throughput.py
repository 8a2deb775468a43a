"""Throughput of the batched simulator: env steps per second under mask-respecting random actions.

Every batched step is ``env.rand_action`` (uniform over the valid actions) followed by TorchRL's
``env.step_and_maybe_reset`` (finished episodes restart in place), i.e. the data-collection loop
of training. One *env step* is one decision in one of the ``N`` parallel episodes, so
``env steps/s = N * batched steps / s``.

    python benchmarks/env_throughput.py                       # all cores, high_variance, cpu
    python benchmarks/env_throughput.py --threads 1 --scenario stress --steps 100
    python benchmarks/env_throughput.py --device cuda --num-envs 4096 16384 65536
    python benchmarks/env_throughput.py --threads 1 --num-envs 4096 --waiting   # with the wait action
    python benchmarks/env_throughput.py --threads 1 --scenario shift --obs-mode hedged --num-envs 32
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from hrc_torchrl.config import make_env
from hrc_torchrl.problem.assembly import default_conf_dir
from hrc_torchrl.problem.settings import OBS_MODES

DEFAULT_NUM_ENVS = (1, 256, 4096, 16384)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(scenario: str, num_envs: int, steps: int, warmup: int, device: str, seed: int,
            reward: str | None = None, waiting: bool = False, obs_mode: str = "paper"
            ) -> dict[str, float]:
    """Time ``steps`` batched steps after ``warmup`` untimed ones; returns the rates.
    ``waiting``: ``env.waiting=true`` (the random actions then include waits); ``obs_mode``: the
    observation layout (``planning``, ``adaptive``, ``hedged`` compute the makespan estimate)."""
    kw = {"waiting": True} if waiting else {}
    env = make_env(scenario, num_envs=num_envs, seed=seed, device=device, reward=reward,
                   obs_mode=obs_mode, **kw)
    td = env.reset()
    for _ in range(warmup):
        td = env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)
    _sync(env.device)
    t0 = time.perf_counter()
    for _ in range(steps):
        td = env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)
    _sync(env.device)
    dt = time.perf_counter() - t0
    return {"num_envs": num_envs, "seconds": dt, "batched_steps_per_s": steps / dt,
            "env_steps_per_s": num_envs * steps / dt, "ms_per_batched_step": 1e3 * dt / steps}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="high_variance",
                   choices=sorted(f.stem for f in (default_conf_dir() / "scenario").glob("*.yaml")))
    p.add_argument("--reward", default=None, help="reward group (default: the scenario's)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:1 ...")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                   help="torch.set_num_threads (default: all cores)")
    p.add_argument("--steps", type=int, default=200, help="timed batched steps per batch size")
    p.add_argument("--warmup", type=int, default=20, help="untimed batched steps first")
    p.add_argument("--num-envs", type=int, nargs="+", default=list(DEFAULT_NUM_ENVS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--waiting", action="store_true",
                   help="env.waiting=true: action 0 inside a folder waits (docs/waiting.md)")
    p.add_argument("--obs-mode", default="paper", choices=OBS_MODES,
                   help="env.obs_mode (docs/model.md §3)")
    args = p.parse_args(argv)
    if args.steps < 1 or args.warmup < 0 or args.threads < 1 or min(args.num_envs) < 1:
        p.error("--steps, --threads and --num-envs must be positive, --warmup non-negative")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {args.device}: CUDA is not available")

    torch.set_num_threads(args.threads)
    dev_name = (torch.cuda.get_device_name(torch.device(args.device))
                if args.device.startswith("cuda") else platform.processor() or platform.machine())
    print(f"hrc_torchrl env throughput | scenario={args.scenario} reward={args.reward or 'default'}"
          f" waiting={args.waiting} obs_mode={args.obs_mode} device={args.device} ({dev_name}) threads={torch.get_num_threads()}/"
          f"{os.cpu_count()} cores | torch {torch.__version__}")
    print(f"rand_action + step_and_maybe_reset, {args.warmup} warm-up + {args.steps} timed "
          "batched steps per row")
    header = f"{'N':>8} | {'env steps/s':>13} | {'batched steps/s':>15} | {'ms / batched step':>17}"
    print(header)
    print("-" * len(header))
    for n in args.num_envs:
        r = measure(args.scenario, n, args.steps, args.warmup, args.device, args.seed,
                    args.reward, args.waiting, args.obs_mode)
        print(f"{n:>8} | {r['env_steps_per_s']:>13,.0f} | {r['batched_steps_per_s']:>15,.1f} | "
              f"{r['ms_per_batched_step']:>17.3f}", flush=True)


if __name__ == "__main__":
    main()
