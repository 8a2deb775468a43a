"""Where does a trained residual policy (``network.prior=makespan``) depart from its rule?

    python benchmarks/policy_vs_rule.py <run dir or .pt> [--checkpoint final.pt] [--episodes 256]

The rule is the residual's own prior (its argmax over the valid actions is the untrained greedy
policy: ``dispatch`` on ``planning``, ``dispatch_adaptive`` on ``adaptive``, ``dispatch_hedged``
on ``hedged``). The checkpoint's env (its config: scenario, observation, reward) steps
``--episodes`` episodes with the *rule's* actions, so both are asked on the same states, and
at every decision the trained network's greedy action is compared with the rule's. Printed: the
decisions, the share where they differ, and for those the estimate's regret of the network's
choice beyond the rule's (``candidate_regret``, minutes: 0 where the estimate cannot tell the
two apart, e.g. the order of an agent's own tasks), by deciding agent, and the tasks the network
takes instead. A run directory reads ``checkpoints/<--checkpoint>`` (default ``final.pt``: the
trained network; ``best.pt`` may be the untrained one).

``--margins 0 0.02 0.1 ...`` (minutes) then asks whether the network's *confident* departures
are better: for each margin δ, the greedy policy that keeps the rule's action unless the
network values another valid one more than δ above it (``Q(s, a) - Q(s, rule) > δ``; δ = 0:
the trained network's own greedy policy) runs on ``--episodes`` folders of the scenario
(``--folder-seed``) against the rule on the same folders: the mean and p95 total time, the paired
mean difference with its 95 % bootstrap interval (the evaluation's ``paired_difference``) and
the share of decisions that depart from the rule.
"""

from __future__ import annotations

import argparse
import collections
import math
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from hrc_torchrl.config import make_env_from_cfg
from hrc_torchrl.evaluation.metrics import paired_difference
from hrc_torchrl.learn.checkpoint import checkpoint_assembly, load_policy, read_checkpoint
from hrc_torchrl.learn.dqn import ResidualQNet
from hrc_torchrl.learn.validator import folder_bank, greedy_episodes

TIE = 1e-6  # minutes: regrets closer than this are the estimate's ties


def _residual(actor) -> ResidualQNet:
    net = actor.module[0].module
    if not isinstance(net, ResidualQNet):
        raise SystemExit("error: the checkpoint's network has no rule to compare with: it needs "
                         "network.prior=makespan")
    return net


class MarginPolicy:
    """The rule's action unless ``net`` values another valid action more than ``margin``
    minutes above it: reads ``observation`` ``[N, D]`` and ``action_mask`` ``[N, A]``, writes
    ``action`` ``[N]``; counts ``decisions`` (live rows asked) and ``departures``.
    ``margin=inf``: the rule itself."""

    def __init__(self, net: ResidualQNet, margin: float):
        self.net, self.margin = net, float(margin)
        self.decisions = self.departures = 0

    def __call__(self, td):
        obs, mask = td["observation"], td["action_mask"]
        lowest = torch.finfo(obs.dtype).min
        prior = self.net.prior(obs)
        rule = torch.where(mask, prior, lowest).argmax(-1)
        q = torch.where(mask, self.net(obs), lowest)
        gain = q.max(-1).values - q.gather(-1, rule.unsqueeze(-1)).squeeze(-1)
        action = torch.where(gain > self.margin, q.argmax(-1), rule)
        live = ~td["done"].squeeze(-1)
        self.decisions += int(live.sum())
        self.departures += int(((action != rule) & live).sum())
        return td.set("action", action)


def margin_table(actor, env_factory, times: torch.Tensor, margins) -> list[dict]:
    """Each margin's :class:`MarginPolicy` and the rule (``margin=inf``) on the folders
    ``times`` ``[E, iterations, T]``, each on a fresh env from ``env_factory()``: one row per
    margin with ``margin``, ``mean``, ``p95`` (minutes), ``diff`` (the paired difference to
    the rule: ``paired_difference``'s dict) and ``departures`` (share of decisions)."""
    net = _residual(actor)

    def run(margin):
        pol = MarginPolicy(net, margin)
        total = greedy_episodes(pol, env_factory(), times)["total_time"].double().numpy()
        return total, pol.departures / max(pol.decisions, 1)

    rule, _ = run(math.inf)
    rows = []
    for margin in margins:
        total, share = run(margin)
        rows.append({"margin": float(margin), "mean": float(total.mean()),
                     "p95": float(np.percentile(total, 95)),
                     "diff": paired_difference(total, rule), "departures": share})
    rows.append({"margin": math.inf, "mean": float(rule.mean()),
                 "p95": float(np.percentile(rule, 95)), "diff": None, "departures": 0.0})
    return rows


def compare(actor, env) -> dict:
    """Step ``env`` with the rule's actions (the prior's masked argmax of ``actor``'s
    :class:`ResidualQNet`) to the end of every episode. Returns ``decisions``, ``differ``,
    ``margin`` (the estimate's regret of the network's choice minus the rule's, one per
    differing decision, minutes), ``agent`` (the deciding agent's index there) and ``task``
    (the network's action there)."""
    net = _residual(actor)
    regret_slice, agent_slice = env.obs_layout["candidate_regret"], env.obs_layout["agent"]
    td = env.reset()
    out = {"decisions": 0, "differ": 0, "margin": [], "agent": [], "task": []}
    while not bool(td["done"].all()):
        live = ~td["done"].squeeze(-1)
        obs, mask = td["observation"], td["action_mask"]
        with torch.no_grad():
            prior = net.prior(obs)
            rule = torch.where(mask, prior, torch.finfo(prior.dtype).min).argmax(-1)
            got = actor(td.clone())["action"]
        d = (got != rule) & live
        if bool(d.any()):
            regret = torch.nn.functional.pad(obs[..., regret_slice], (1, 0))
            margin = regret.gather(1, got.view(-1, 1)) - regret.gather(1, rule.view(-1, 1))
            out["margin"] += margin.squeeze(1)[d].tolist()
            out["agent"] += obs[..., agent_slice].argmax(-1)[d].tolist()
            out["task"] += got[d].tolist()
        out["decisions"] += int(live.sum())
        out["differ"] += int(d.sum())
        td = env.step(td.set("action", rule))["next"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a run directory or a checkpoint (.pt)")
    ap.add_argument("--checkpoint", default="final.pt",
                    help="the file under <run>/checkpoints/ (for a run directory)")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--margins", type=float, nargs="*", default=[],
                    help="minutes (>= 0): also run the policy that departs from the rule only "
                         "where the network's gain exceeds each margin, against the rule")
    ap.add_argument("--folder-seed", type=int, default=10000,
                    help="seeds the folders of the --margins comparison")
    args = ap.parse_args()
    bad = [m for m in args.margins if not m >= 0]
    if bad:
        raise SystemExit(f"error: --margins: expected minutes >= 0, got {bad[0]!r}")
    path = Path(args.run)
    if path.is_dir():
        path = path / "checkpoints" / args.checkpoint
    if not path.is_file():
        raise SystemExit(f"error: {path}: no such checkpoint")
    actor, cfg = load_policy(path)
    cfg = cfg.copy()
    OmegaConf.set_struct(cfg, False)
    cfg.assembly = checkpoint_assembly(read_checkpoint(path)).to_dict()
    env = make_env_from_cfg(cfg, num_envs=args.episodes, seed=args.seed)
    r = compare(actor, env)
    n, k = r["decisions"], r["differ"]
    print(f"{path}: scenario {cfg.scenario.name}, obs_mode {cfg.env.obs_mode}; {args.episodes} "
          f"episodes (seed {args.seed}) on the rule's actions")
    print(f"decisions {n}; the network's greedy action differs from the rule's at {k} "
          f"({100 * k / max(n, 1):.1f} %)")
    if k:
        _print_departures(r, env)
    if args.margins:
        times = folder_bank(env, args.episodes, args.folder_seed)
        rows = margin_table(actor, lambda: make_env_from_cfg(cfg, num_envs=args.episodes, seed=0),
                            times, args.margins)
        print(f"departing only above a margin, on {args.episodes} episodes (folder seed "
              f"{args.folder_seed}), against the rule on the same folders:")
        print("  margin (min) | mean | p95 | vs the rule: mean [95 % CI] | decisions departing")
        for row in rows:
            d = row["diff"]
            vs = ("—" if d is None else
                  f"{d['mean']:+.4f} [{d['ci_low']:+.4f}, {d['ci_high']:+.4f}]")
            name = "the rule" if math.isinf(row["margin"]) else f"{row['margin']:g}"
            print(f"  {name} | {row['mean']:.4f} | {row['p95']:.4f} | {vs} | "
                  f"{100 * row['departures']:.1f} %")


def _print_departures(r: dict, env) -> None:
    k = r["differ"]
    m = np.asarray(r["margin"])
    ties = int((np.abs(m) <= TIE).sum())
    print(f"  at the estimate's ties (regret within {TIE:g} min of the rule's choice): {ties} "
          f"({100 * ties / k:.1f} % of them)")
    print(f"  the estimate's regret of the network's choice beyond the rule's (min): median "
          f"{np.median(m):.4f}, p90 {np.percentile(m, 90):.4f}, max {m.max():.4f}")
    names = {0: "cobot", 1: "operator"}
    agents = collections.Counter(r["agent"])
    print("  by deciding agent: " + ", ".join(f"{names.get(a, a)} {c}"
                                             for a, c in sorted(agents.items())))
    ids = [0] + [t.id for t in env.problem.assembly.tasks]  # action 0 is the rest action
    top = collections.Counter(r["task"]).most_common(8)
    print("  the network takes instead (task id: decisions): "
          + ", ".join(f"{'rest' if a == 0 else ids[a]}: {c}" for a, c in top))


if __name__ == "__main__":
    main()
