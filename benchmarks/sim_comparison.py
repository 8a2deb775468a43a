"""Simulator throughput: the batched ``HRCSchedulingEnv`` against per-episode envs.

Same dynamics, same number of episodes N stepped together, uniform random *valid* actions (drawn
from each env's action mask by the same algorithm, in torch or NumPy: one uniform per env, the
floor(u * count)-th valid action), automatic reset of finished episodes:

- ``batched``: ``HRCSchedulingEnv(num_envs=N)`` stepped with ``step_and_maybe_reset``;
- ``gym SyncVectorEnv``: Gymnasium's ``SyncVectorEnv`` over N ``FolderAssemblyEnv`` (same-step
  autoreset, masks from ``info["action_mask"]``);
- ``torchrl SerialEnv``: TorchRL ``SerialEnv`` over N ``GymWrapper(FolderAssemblyEnv)``;
- ``torchrl ParallelEnv(2)``: TorchRL ``ParallelEnv``, 2 worker processes, each a ``SerialEnv``
  of N/2 (skipped with ``--no-parallel`` or when it fails to start);
- and, for N = 1, a plain Python loop over one ``FolderAssemblyEnv``.

Each measurement runs for ``--seconds`` of wall time (at least ``--min-calls`` vector steps, at
most ``--max-steps`` transitions) after a short warm-up; steps/s counts environment transitions
(N per vector step). ``setup s`` is construction plus the first reset. Torch runs with
``--threads`` intra-op threads throughout (re-set after each ``ParallelEnv``, whose ``close()``
changes the parent's thread count). The last column is the
batched env's steps/s over the best other implementation at that N.

    python benchmarks/sim_comparison.py --num-envs 1 16 256 4096
"""

from __future__ import annotations

import argparse
import functools
import math
import random
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Binary
from torchrl.envs import EnvBase, GymWrapper, ParallelEnv, SerialEnv
from torchrl.envs.gym_like import default_info_dict_reader

from hrc_torchrl.config import make_env, make_folder_env
from hrc_torchrl.sim.batched_env import uniform_valid


class Budget:
    """Stop after ``seconds`` or ``max_steps`` transitions, but not before ``min_calls`` calls."""

    def __init__(self, seconds: float, max_steps: int, min_calls: int):
        self.seconds, self.max_steps, self.min_calls = seconds, max_steps, min_calls

    def run(self, call: Callable[[], int]) -> tuple[int, float, int]:
        """Repeat ``call`` (returns transitions made); returns (transitions, seconds, calls)."""
        steps = calls = 0
        t0 = time.perf_counter()
        while True:
            steps += call()
            calls += 1
            dt = time.perf_counter() - t0
            if calls >= self.min_calls and (dt >= self.seconds or steps >= self.max_steps):
                return steps, dt, calls


def masked_uniform(mask: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """One uniform valid action per row of a bool mask ``[N, A]`` (the env's own sampler)."""
    return uniform_valid(mask, torch.rand(mask.shape[:-1], generator=gen))


def masked_uniform_np(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The same algorithm in NumPy, for the Gymnasium vector: the floor(u * count)-th valid."""
    count = mask.cumsum(1)
    total = count[:, -1]
    k = np.minimum((rng.random(len(mask)) * total).astype(np.int64), total - 1)
    return (count <= k[:, None]).sum(1)


# ---------------------------------------------------------------------------------------- TorchRL
def bench_torchrl(env: EnvBase, budget: Budget, warmup: int = 3) -> tuple[int, float, int]:
    gen = torch.Generator().manual_seed(0)
    td = env.reset()

    def call() -> int:
        nonlocal td
        td["action"] = masked_uniform(td["action_mask"], gen)
        _, td = env.step_and_maybe_reset(td)
        return td.batch_size.numel()

    for _ in range(warmup):
        call()
    return budget.run(call)


def gym_wrapped(scenario: str) -> GymWrapper:
    """``GymWrapper`` around ``FolderAssemblyEnv`` that reads ``info["action_mask"]``."""
    base = make_folder_env(scenario)
    env = GymWrapper(base, categorical_action_encoding=True)
    env.set_info_dict_reader(default_info_dict_reader(
        ["action_mask"], spec=[Binary(base.A, shape=(base.A,), dtype=torch.bool)]))
    return env


def serial_gym_wrapped(scenario: str, n: int) -> SerialEnv:
    return SerialEnv(n, functools.partial(gym_wrapped, scenario))


# ------------------------------------------------------------------------------------- Gymnasium
def bench_sync_vector(scenario: str, n: int, budget: Budget,
                      warmup: int = 3) -> tuple[float, tuple[int, float, int]]:
    t0 = time.perf_counter()
    venv = gym.vector.SyncVectorEnv([functools.partial(make_folder_env, scenario)] * n,
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    _, info = venv.reset(seed=0)
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(0)

    def call() -> int:
        nonlocal info
        mask = info["action_mask"]
        _, _, _, _, info = venv.step(masked_uniform_np(mask, rng))
        return n

    for _ in range(warmup):
        call()
    result = budget.run(call)
    venv.close()
    return setup, result


def bench_plain(scenario: str, budget: Budget) -> tuple[float, tuple[int, float, int]]:
    t0 = time.perf_counter()
    env = make_folder_env(scenario)
    _, info = env.reset(seed=0)
    setup = time.perf_counter() - t0
    rand = random.Random(0).random
    chunk = 1000

    def call() -> int:
        nonlocal info
        for _ in range(chunk):
            valid = np.flatnonzero(info["action_mask"])
            _, _, terminated, _, info = env.step(int(valid[int(rand() * valid.size)]))
            if terminated:
                _, info = env.reset()
        return chunk

    call()
    return setup, budget.run(call)


# ------------------------------------------------------------------------------------------ main
def timed_setup(build: Callable[[], EnvBase]) -> tuple[EnvBase, float]:
    t0 = time.perf_counter()
    env = build()
    env.reset()
    return env, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 16, 256, 4096])
    ap.add_argument("--scenario", default="high_variance")
    ap.add_argument("--seconds", type=float, default=2.0, help="wall time per measurement")
    ap.add_argument("--max-steps", type=int, default=2_000_000,
                    help="transitions per measurement, at most")
    ap.add_argument("--min-calls", type=int, default=3, help="vector steps per measurement, at least")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--no-parallel", action="store_true", help="skip TorchRL ParallelEnv")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    budget = Budget(args.seconds, args.max_steps, args.min_calls)

    header = (f"{'N':>5}  {'implementation':<28} {'setup s':>8} {'steps':>9} {'calls':>6} "
              f"{'steps/s':>11}  {'batched/best other':>18}")
    print(f"scenario={args.scenario}  torch threads={args.threads}  seconds/measurement="
          f"{args.seconds}  (random valid actions, autoreset)")
    print(header)
    print("-" * len(header))
    for n in args.num_envs:
        torch.set_num_threads(args.threads)
        rows: list[tuple[str, float, tuple[int, float, int] | None, str]] = []
        env, setup = timed_setup(lambda n=n: make_env(args.scenario, num_envs=n, seed=0))
        rows.append(("batched HRCSchedulingEnv", setup, bench_torchrl(env, budget), ""))
        del env
        setup, res = bench_sync_vector(args.scenario, n, budget)
        rows.append(("gym SyncVectorEnv", setup, res, ""))
        env, setup = timed_setup(functools.partial(serial_gym_wrapped, args.scenario, n))
        rows.append(("torchrl SerialEnv", setup, bench_torchrl(env, budget), ""))
        env.close()
        if not args.no_parallel:
            workers = min(2, n)
            name = f"torchrl ParallelEnv({workers})"
            try:
                env, setup = timed_setup(functools.partial(
                    ParallelEnv, workers,
                    functools.partial(serial_gym_wrapped, args.scenario, n // workers)))
                rows.append((name, setup, bench_torchrl(env, budget), ""))
                env.close()
                # ParallelEnv.close() sets this process's torch threads back to its own default
                torch.set_num_threads(args.threads)
            except Exception as exc:  # noqa: BLE001 -- report and go on: it is a baseline
                rows.append((name, math.nan, None, f"failed: {type(exc).__name__}: {exc}"))
        if n == 1:
            setup, res = bench_plain(args.scenario, budget)
            rows.append(("plain FolderAssemblyEnv loop", setup, res, ""))

        rates = {name: (res[0] / res[1] if res else math.nan) for name, _, res, _ in rows}
        batched = rates["batched HRCSchedulingEnv"]
        best_other = max((r for k, r in rates.items()
                          if k != "batched HRCSchedulingEnv" and not math.isnan(r)), default=math.nan)
        for name, setup, res, note in rows:
            if res is None:
                print(f"{n:>5}  {name:<28} {'':>8} {'':>9} {'':>6} {'':>11}  {note}")
                continue
            steps, _, calls = res
            ratio = f"{batched / best_other:>17.2f}x" if name.startswith("batched") else ""
            print(f"{n:>5}  {name:<28} {setup:>8.2f} {steps:>9d} {calls:>6d} "
                  f"{rates[name]:>11,.0f}  {ratio:>18}")
        print("-" * len(header), flush=True)


if __name__ == "__main__":
    main()
