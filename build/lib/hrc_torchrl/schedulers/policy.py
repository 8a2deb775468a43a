"""``rl``: any TorchRL policy module (a trained Q-network) as a scheduler."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from hrc_torchrl.schedulers.base import Scheduler


# ---- learned policy ---------------------------------------------------------------------------
class PolicyScheduler(Scheduler):
    """Wraps a TorchRL policy module (reads ``observation`` and ``action_mask``, writes
    ``action``: an index ``[N]`` or a one-hot ``[N, A]``), run under
    ``set_exploration_type(DETERMINISTIC)`` and ``torch.no_grad()``.

    ``obs_mode`` is the observation layout it was trained on; the runner builds its env with it.
    """

    def __init__(self, policy: Callable[[TensorDictBase], TensorDictBase], *,
                 obs_mode: str = "paper", name: str = "rl"):
        self.policy = policy
        self.obs_mode = obs_mode
        self.name = name

    def act(self, td: TensorDictBase) -> torch.Tensor:
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        if hasattr(self.policy, "eval"):
            self.policy.eval()
        inp = td.select("observation", "action_mask", "agent", strict=False).clone(False)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.policy(inp)
        action = out["action"]
        if action.dim() == 2 and action.shape[-1] == td["action_mask"].shape[-1]:
            action = action.long().argmax(-1)  # one-hot action spec
        return action.reshape(td.batch_size).long()
