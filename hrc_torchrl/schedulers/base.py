"""The scheduler interface shared by every online and open-loop scheduler.

Schedulers compared in evaluation (docs/model.md §6), behind one batched interface.

A scheduler is an object with

- ``reset(env)``: bind to a (batched) :class:`~hrc_torchrl.sim.HRCSchedulingEnv` right after
  ``env.reset()``; it may keep references to env *state* (done / in-progress tasks, the clock,
  the iteration boundary flag, the assembly and the nominal times) but never to the sampled
  operator durations (``env.op_times``, ``env.busy_end``), which a real scheduler does not know;
- ``act(td) -> LongTensor [N]``: one action per env for the observation tensordict the env just
  returned (it reads ``td["action_mask"]``, ``td["agent"]`` and ``td["observation"]``);
- ``waiting``: the env's wait switch the scheduler requires (``Problem.waiting``: action 0
  inside an iteration = wait for the next completion); True for the open-loop list schedulers,
  which idle whenever their next listed task is blocked; ``None``: the problem's (``env.waiting``);
- ``obs_mode``: the observation layout the scheduler requires (``None``: any).

Every ``act`` is vectorised over the N envs (no Python loop over episodes).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase


class Scheduler:
    """Base class: see the module docstring for the interface."""

    name: str = "scheduler"
    waiting: bool | None = None
    obs_mode: str | None = None
    is_policy: bool = True

    def reset(self, env) -> None:
        self.env = env

    def act(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    # helpers shared by the stress-aware schedulers
    def _rest_now(self, td: TensorDictBase) -> torch.Tensor:
        """[N] bool: at an iteration boundary, rest is valid, and Λ ≥ Λ* (docs/model.md §6 static_rest)."""
        env = self.env
        if not env.stress_cfg.rest_enabled:
            return torch.zeros(td.batch_size, dtype=torch.bool, device=td.device)
        stress = td["observation"][:, env.obs_layout["stress"]].squeeze(-1)
        return env.at_boundary & td["action_mask"][:, 0] & (stress >= env.stress_cfg.threshold)
