"""Stepping a batched env until every episode of the batch has terminated
(:func:`run_to_termination`), or until each has ended the folder it is on
(:func:`run_to_folder_end`).

Each env of the batch runs exactly one episode (build it with ``num_envs = episodes`` and an
:class:`~hrc_torchrl.problem.operator_models.OperatorTimeBank` for common random numbers). Envs
whose episode has ended take the placeholder action 0, a no-op (reward 0, state frozen), until
every episode has ended. Evaluation (:mod:`hrc_torchrl.evaluation.runner`) and training's greedy
validation (:mod:`hrc_torchrl.learn.validator`) run episodes through the first; the look-ahead
scheduler's simulated continuations (:mod:`hrc_torchrl.schedulers.lookahead`) through the
second, which in setup 1 ends where the first does. Both sit with the simulator, below their
callers.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


def run_to_termination(env,
                       policy: Callable[[TensorDictBase], TensorDictBase],
                       max_steps: int | None = None,
                       td: TensorDictBase | None = None) -> TensorDictBase:
    """Step ``policy`` greedily until every episode of ``env`` has terminated.

    ``policy`` reads the observation tensordict and writes ``"action"`` ``[N]``. ``td`` is the
    output of an ``env.reset()`` the caller already did (else the env is reset here). Returns the
    final ``episode`` statistics ``[N]`` (see :class:`~hrc_torchrl.sim.HRCSchedulingEnv`).
    """
    # an iteration needs at most T assignments, T idles and the rests at its boundary
    limit = max_steps or env.iterations * (2 * env.T + env.stress_cfg.max_consecutive_rests + 2) + 10
    td = env.reset() if td is None else td
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(limit + 1):
            done = td["done"].squeeze(-1)
            if bool(done.all()):
                return td["episode"]
            td = policy(td)
            # terminated episodes take the placeholder action 0 (a no-op) until the batch ends
            td.set("action", torch.where(done, torch.zeros_like(td["action"]), td["action"]))
            td = env.step(td)["next"]
    raise RuntimeError(f"run_to_termination: {int((~done).sum())} episodes did not terminate "
                       f"within {limit} steps")


def run_to_folder_end(env,
                      policy: Callable[[TensorDictBase], TensorDictBase],
                      td: TensorDictBase, folder: torch.Tensor | None = None) -> torch.Tensor:
    """Step ``policy`` greedily from ``td`` (the env's current observation) until every env of
    ``env`` has ended folder ``folder [N]`` (int64; None: the one it is on now), i.e. its
    ``iter_index`` moved past it, or it terminated.

    Returns the clock ``[N]`` (float32, minutes) at the moment each env ended that folder: with
    no rest between folders (this function refuses the stress setup's rests) that is the end of
    the folder's last task. In setup 1 it is the episode's ``total_time``. Envs that ended their
    folder before the others go on into their next folder (the policy's actions; their values
    are already taken) until the last one ends its own.
    """
    if env.stress_cfg.rest_enabled:
        raise ValueError("run_to_folder_end: rests between folders are not supported (the "
                         "env's stress setup allows them)")
    limit = 2 * env.T + 10  # one folder: at most T assignments and T idles
    start = env.state["iter_index"].clone() if folder is None else folder
    ended = env.state["terminated"].clone()
    clock = env.state["clock"].clone()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(limit + 1):
            now = env.state["terminated"] | (env.state["iter_index"] > start)
            torch.where(now & ~ended, env.state["clock"], clock, out=clock)
            ended |= now
            if bool(ended.all()):
                return clock
            td = policy(td)
            done = td["done"].squeeze(-1)
            td.set("action", torch.where(done, torch.zeros_like(td["action"]), td["action"]))
            td = env.step(td)["next"]
    raise RuntimeError(f"run_to_folder_end: {int((~ended).sum())} envs did not end their "
                       f"folder within {limit} steps")
