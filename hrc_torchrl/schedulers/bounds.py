"""The clairvoyant bound: the per-folder optimum with the sampled operator times known."""

from __future__ import annotations

import numpy as np
import torch

from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.schedulers.solver import (
    clairvoyant_makespans,
)


# ---- clairvoyant bound ------------------------------------------------------------------------
class Clairvoyant:
    """Per-folder exact optimum with the sampled operator times known in advance (setup 1).

    Not an env policy (``is_policy = False``): :meth:`solve` takes the times ``[E, 1, T]`` and
    returns ``(makespans [E] float64, optimal [E] bool)``; ``optimal`` is False where the CP-SAT
    time limit stopped the solver (only possible with precedence or many common tasks).
    """

    name = "clairvoyant"
    is_policy = False
    obs_mode = None

    def __init__(self, time_limit_s: float = 10.0):
        self.time_limit_s = float(time_limit_s)

    def solve(self, assembly: Assembly, op_times: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        if op_times.dim() != 3 or op_times.shape[1] != 1:
            raise ValueError("clairvoyant: setup 1 only (one folder per episode); got op_times of "
                             f"shape {tuple(op_times.shape)}")
        return clairvoyant_makespans(assembly, op_times[:, 0].cpu().double().numpy(),
                                     time_limit_s=self.time_limit_s)
