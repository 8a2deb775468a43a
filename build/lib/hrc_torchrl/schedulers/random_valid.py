"""``random``: uniform over the valid actions (a floor for every other scheduler)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from hrc_torchrl.schedulers.base import Scheduler


# ---- random -----------------------------------------------------------------------------------
class RandomScheduler(Scheduler):
    """Uniform over the valid actions, from its own generator (re-seeded at every ``reset``)."""

    name = "random"

    def __init__(self, seed: int = 30_000):
        self.seed = int(seed)

    def reset(self, env) -> None:
        super().reset(env)
        self.gen = torch.Generator(device=env.device).manual_seed(self.seed)

    def act(self, td: TensorDictBase) -> torch.Tensor:
        mask = td["action_mask"]
        noise = torch.rand(mask.shape, generator=self.gen, device=mask.device)
        return noise.masked_fill(~mask, -1.0).argmax(-1)
