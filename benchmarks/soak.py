"""Soak test of the batched simulator: millions of env steps, every batch checked.

Runs ``make_env(<scenario>, num_envs=N, seed=S)`` (default: the stress setup, 4096 envs) under
mask-respecting random actions (``env.rand_action``) through TorchRL's ``step_and_maybe_reset``
(finished episodes restart in place) for ``--steps`` env steps (default 10 million; one env step
is one decision in one of the N episodes). Every batch is checked: observation, reward and every
episode statistic finite, Λ in [0, 1], every live env with at least one valid action, the
rewards of each finished episode summing to its recorded return. Reports the resident memory
(RSS) at start and end, env steps/s, completed episodes and the summary statistics of those
episodes (mean total time, rests, steps above Λ*); ``--repeat 2`` runs it again with the same
seed and checks that the statistics are bit-identical. Exit status 1 on any failed check.

    python benchmarks/soak.py                         # 10M steps, stress, 4096 envs
    python benchmarks/soak.py --steps 1000000 --repeat 2
    python benchmarks/soak.py --scenario high_variance --device cuda
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import torch

from hrc_torchrl.config import SCENARIOS, make_env

EPISODE_KEYS = ("total_time", "iteration_times", "iteration_stress", "num_rests", "num_steps",
                "steps_above_threshold", "episode_return")


def rss_mib() -> tuple[float, float]:
    """(current RSS, peak RSS) of this process in MiB, from /proc/self/status (Linux), else the
    peak from ``resource`` for both."""
    try:
        fields = {}
        with open("/proc/self/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    fields[key] = int(value.split()[0]) / 1024  # kB -> MiB
        return fields["VmRSS"], fields["VmHWM"]
    except (OSError, KeyError, ValueError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return peak, peak


class SoakFailure(AssertionError):
    pass


def soak(scenario: str, num_envs: int, steps: int, seed: int, device: str,
         log_every: float = 0.1) -> dict:
    """Run the soak once; returns the statistics (raises :class:`SoakFailure` on a bad batch)."""
    env = make_env(scenario, num_envs=num_envs, seed=seed, device=device)
    threshold = env.stress_cfg.threshold
    f64 = torch.float64
    acc = {k: torch.zeros((), dtype=f64, device=env.device) for k in
           ("episodes", "total_time", "total_time_sq", "num_rests", "steps_above", "num_steps",
            "episode_return", "reward_sum")}
    max_total = torch.zeros((), dtype=f64, device=env.device)
    running_return = torch.zeros(num_envs, dtype=f64, device=env.device)
    rss_start = rss_mib()
    batched = -(-steps // num_envs)  # ceil
    td = env.reset()
    t0 = time.perf_counter()
    next_log = log_every
    for b in range(batched):
        td = env.rand_action(td)
        td, td_next = env.step_and_maybe_reset(td)
        nxt = td["next"]
        obs, reward = nxt["observation"], nxt["reward"].squeeze(-1)
        ep = nxt["episode"]
        done = nxt["done"].squeeze(-1)
        ok = torch.isfinite(obs).all() & torch.isfinite(reward).all()
        for k in EPISODE_KEYS:
            v = ep[k]
            if v.dtype.is_floating_point:
                ok &= torch.isfinite(v).all()
            else:
                ok &= (v >= 0).all()
        stress = obs[:, env.obs_layout["stress"]]
        ok &= ((stress >= 0) & (stress <= 1)).all()
        # the next state (after the in-place resets) offers a valid action everywhere
        ok &= td_next["action_mask"].any(-1).all()
        running_return += reward.to(f64)
        # the return recorded by the env equals the sum of the rewards handed out
        ok &= ((running_return - ep["episode_return"].to(f64)).abs()
               <= 1e-3 * (1 + running_return.abs()))[done].all()
        if not bool(ok):
            raise SoakFailure(_diagnose(b, num_envs, obs, reward, ep, stress, td_next,
                                        running_return, done))
        d = done.to(f64)
        tt = ep["total_time"].to(f64)
        acc["episodes"] += d.sum()
        acc["total_time"] += (tt * d).sum()
        acc["total_time_sq"] += (tt * tt * d).sum()
        acc["num_rests"] += (ep["num_rests"].to(f64) * d).sum()
        acc["steps_above"] += (ep["steps_above_threshold"].to(f64) * d).sum()
        acc["num_steps"] += (ep["num_steps"].to(f64) * d).sum()
        acc["episode_return"] += (ep["episode_return"].to(f64) * d).sum()
        acc["reward_sum"] += reward.to(f64).sum()
        max_total = torch.maximum(max_total, torch.where(done, tt, torch.zeros_like(tt)).max())
        running_return = torch.where(done, torch.zeros_like(running_return), running_return)
        td = td_next
        if (b + 1) / batched >= next_log:
            next_log += log_every
            dt = time.perf_counter() - t0
            print(f"  {100 * (b + 1) / batched:5.1f}%  {(b + 1) * num_envs:>12,} steps  "
                  f"{(b + 1) * num_envs / dt:>11,.0f} steps/s  "
                  f"{int(acc['episodes']):>8,} episodes  RSS {rss_mib()[0]:8.1f} MiB", flush=True)
    if env.device.type == "cuda":
        torch.cuda.synchronize(env.device)
    dt = time.perf_counter() - t0
    rss_end = rss_mib()
    n = float(acc["episodes"])
    mean = (lambda k: float(acc[k]) / n) if n else (lambda k: float("nan"))
    var = max(0.0, mean("total_time_sq") - mean("total_time") ** 2) if n else float("nan")
    return {
        "env_steps": batched * num_envs, "batched_steps": batched, "seconds": dt,
        "env_steps_per_s": batched * num_envs / dt, "episodes": int(n),
        "mean_total_time": mean("total_time"), "sd_total_time": var ** 0.5,
        "max_total_time": float(max_total), "mean_rests": mean("num_rests"),
        "mean_steps_above_threshold": mean("steps_above"),
        "share_steps_above_threshold": float(acc["steps_above"] / acc["num_steps"]) if n else 0.0,
        "mean_steps_per_episode": mean("num_steps"), "mean_return": mean("episode_return"),
        "reward_sum": float(acc["reward_sum"]), "threshold": threshold,
        "rss_start_mib": rss_start[0], "rss_end_mib": rss_end[0], "rss_peak_mib": rss_end[1],
    }


def _diagnose(b, num_envs, obs, reward, ep, stress, td_next, running_return, done) -> str:
    bad = []
    if not torch.isfinite(obs).all():
        bad.append(f"non-finite observation in envs {_idx(~torch.isfinite(obs).all(-1))}")
    if not torch.isfinite(reward).all():
        bad.append(f"non-finite reward in envs {_idx(~torch.isfinite(reward))}")
    for k in EPISODE_KEYS:
        v = ep[k]
        finite = torch.isfinite(v) if v.dtype.is_floating_point else v >= 0
        if not finite.all():
            bad.append(f"bad episode.{k} in envs {_idx(~finite.reshape(num_envs, -1).all(-1))}")
    if not ((stress >= 0) & (stress <= 1)).all():
        bad.append("stress outside [0, 1]")
    if not td_next["action_mask"].any(-1).all():
        bad.append(f"no valid action in envs {_idx(~td_next['action_mask'].any(-1))}")
    off = (running_return - ep["episode_return"].double()).abs() > 1e-3 * (1 + running_return.abs())
    if (off & done).any():
        bad.append(f"episode_return != sum of rewards in envs {_idx(off & done)}")
    return f"batched step {b} ({b * num_envs:,} env steps): " + "; ".join(bad)


def _idx(mask: torch.Tensor) -> list[int]:
    return mask.nonzero().flatten()[:10].tolist()


STAT_ROWS = (("episodes", "completed episodes", "{:,}"),
             ("mean_total_time", "mean total time [min]", "{:.6f}"),
             ("sd_total_time", "sd total time [min]", "{:.6f}"),
             ("max_total_time", "max total time [min]", "{:.6f}"),
             ("mean_rests", "mean rests / episode", "{:.6f}"),
             ("mean_steps_above_threshold", "mean steps with Λ >= Λ* / episode", "{:.6f}"),
             ("share_steps_above_threshold", "share of steps with Λ >= Λ*", "{:.6f}"),
             ("mean_steps_per_episode", "mean decisions / episode", "{:.6f}"),
             ("mean_return", "mean return", "{:.6f}"),
             ("reward_sum", "sum of all rewards", "{:.6f}"))
DETERMINISTIC = tuple(k for k, _, _ in STAT_ROWS)


def report(r: dict) -> None:
    print(f"env steps {r['env_steps']:,} ({r['batched_steps']:,} batched) in {r['seconds']:.1f} s"
          f" = {r['env_steps_per_s']:,.0f} env steps/s")
    print(f"RSS start {r['rss_start_mib']:.1f} MiB, end {r['rss_end_mib']:.1f} MiB "
          f"(growth {r['rss_end_mib'] - r['rss_start_mib']:+.1f} MiB), peak "
          f"{r['rss_peak_mib']:.1f} MiB")
    for key, label, fmt in STAT_ROWS:
        print(f"  {label:<36} {fmt.format(r[key])}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=10_000_000, help="env steps (default 10M)")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--scenario", default="stress", choices=SCENARIOS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--repeat", type=int, default=1,
                   help="run this many times with the same seed; all statistics must be equal")
    args = p.parse_args(argv)
    if args.steps < 1 or args.num_envs < 1 or args.threads < 1 or args.repeat < 1:
        p.error("--steps, --num-envs, --threads and --repeat must be positive")
    torch.set_num_threads(args.threads)
    print(f"hrc_torchrl soak | scenario={args.scenario} num_envs={args.num_envs} "
          f"steps={args.steps:,} seed={args.seed} device={args.device} "
          f"threads={torch.get_num_threads()} | torch {torch.__version__}", flush=True)
    results = []
    for k in range(args.repeat):
        print(f"run {k + 1}/{args.repeat}:", flush=True)
        try:
            r = soak(args.scenario, args.num_envs, args.steps, args.seed, args.device)
        except SoakFailure as exc:
            print(f"FAILED: {exc}", flush=True)
            return 1
        report(r)
        results.append(r)
    if len(results) > 1:
        def same(a: float, b: float) -> bool:
            return a == b or (a != a and b != b)  # bit-identical, NaN (no episodes) included

        diff = [k for k in DETERMINISTIC if not all(same(r[k], results[0][k]) for r in results)]
        if diff:
            print(f"NOT REPRODUCIBLE: {diff} differ between runs with seed {args.seed}")
            return 1
        print(f"reproducible: all {len(DETERMINISTIC)} statistics bit-identical across "
              f"{len(results)} runs with seed {args.seed}")
    print("all batches passed the checks (finite obs/reward/episode stats, Λ in [0, 1], a valid "
          "action everywhere, returns = sum of rewards)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
