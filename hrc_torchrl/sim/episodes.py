"""Stepping a batched env until every episode of the batch has terminated.

Each env of the batch runs exactly one episode (build it with ``num_envs = episodes`` and an
:class:`~hrc_torchrl.problem.operator_models.OperatorTimeBank` for common random numbers). Envs
whose episode has ended take the placeholder action 0, a no-op (reward 0, state frozen), until
every episode has ended. Evaluation (:mod:`hrc_torchrl.evaluation.runner`), training's greedy
validation (:mod:`hrc_torchrl.learn.validator`) and the look-ahead scheduler's simulated
continuations (:mod:`hrc_torchrl.schedulers.lookahead`) all run episodes through this one loop,
so it sits with the simulator, below the three of them.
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
