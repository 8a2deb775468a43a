"""Peer comparison: sb3-contrib MaskablePPO on our Gymnasium env vs our Double DQN, same env steps,
both evaluated by our evaluator on the same folders (common random numbers).

    pip install -e '.[peer]'
    python benchmarks/maskable_ppo_peer.py --ddqn-run outputs/reproduce/train/high_variance-s0

``--ddqn-run`` is a finished training run directory (its ``best.pt`` is evaluated and its wall
time read from ``timings.csv``); without it a DDQN run with the default config is trained first.
MaskablePPO gets the same number of env steps as that run, with sb3's default hyperparameters
(``MlpPolicy``, 2×64) and ``--n-envs`` parallel copies of ``FolderAssemblyEnv`` in a DummyVecEnv.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase


class SB3Policy:
    """A MaskablePPO model as a tensordict policy (greedy, masked) for our evaluator."""

    def __init__(self, model):
        self.model = model

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        obs = td["observation"].cpu().numpy()
        masks = td["action_mask"].cpu().numpy()
        action, _ = self.model.predict(obs, action_masks=masks, deterministic=True)
        td.set("action", torch.as_tensor(action, dtype=torch.long, device=td.device))
        return td


def evaluate_policies(scenario: str, episodes: int, policies: dict) -> dict:
    from hrc_torchrl.config import compose_config, problem_from_cfg
    from hrc_torchrl.evaluation.metrics import summary
    from hrc_torchrl.evaluation.runner import run_scheduler, sample_folders
    from hrc_torchrl.schedulers import PolicyScheduler

    cfg = compose_config([f"scenario={scenario}", f"episodes={episodes}"],
                         config_name="evaluate")
    problem = problem_from_cfg(cfg)
    times = sample_folders(problem, episodes, int(cfg.eval_seed))
    out = {}
    for name, (policy, obs_mode) in policies.items():
        res = run_scheduler(problem, PolicyScheduler(policy, obs_mode=obs_mode, name=name), times)
        out[name] = summary(res.total_time)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="high_variance")
    p.add_argument("--ddqn-run", type=Path, default=None)
    p.add_argument("--n-envs", type=int, default=8)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.env_util import make_vec_env

    from hrc_torchrl.config import make_folder_env
    from hrc_torchrl.learn.checkpoint import load_policy

    run = args.ddqn_run
    if run is None:
        from hrc_torchrl.config import compose_config
        from hrc_torchrl.train import train

        run = Path(tempfile.mkdtemp(prefix="ddqn-peer-"))
        train(compose_config([f"scenario={args.scenario}", "logger=none",
                              "train.progress_bar=false", f"seed={args.seed}"]), run)
    with open(run / "timings.csv", newline="") as f:
        last = list(csv.DictReader(f))[-1]
    ddqn_frames, ddqn_wall = int(last["frames"]), float(last["wall_s"])

    venv = make_vec_env(lambda: make_folder_env(scenario=args.scenario),
                        n_envs=args.n_envs, seed=args.seed)
    model = MaskablePPO("MlpPolicy", venv, seed=args.seed, verbose=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=ddqn_frames)
    ppo_wall = time.perf_counter() - t0

    ddqn, train_cfg = load_policy(run)
    stats = evaluate_policies(args.scenario, args.episodes, {
        "ddqn (ours)": (ddqn, train_cfg.env.obs_mode),
        "maskable_ppo (sb3-contrib)": (SB3Policy(model), "paper")})
    print(f"{args.scenario}: {ddqn_frames} env steps each; evaluation on {args.episodes} folders "
          "(eval_seed of conf/evaluate.yaml), greedy")
    print("| learner | training wall s | mean total time | p95 |\n|---|---|---|---|")
    walls = {"ddqn (ours)": ddqn_wall, "maskable_ppo (sb3-contrib)": ppo_wall}
    for name, s in stats.items():
        print(f"| {name} | {walls[name]:.1f} | {s['mean']:.3f} | {s['p95']:.3f} |")
    print(f"(DDQN run: {run}; MaskablePPO: sb3 defaults, {args.n_envs} envs, "
          f"{np.round(ddqn_frames / ppo_wall):.0f} env steps/s incl. updates)")


if __name__ == "__main__":
    main()
