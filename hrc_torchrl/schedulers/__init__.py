"""Schedulers compared in evaluation (docs/model.md §6), behind one batched interface
(:class:`~hrc_torchrl.schedulers.base.Scheduler`), and the exact CP-SAT schedules they build on.

- :mod:`.static` -- ``static``, ``static_rest`` (open-loop nominal optimum) and ``static_saa``;
- :mod:`.dispatch` -- ``dispatch`` (online re-planning on expected times) and ``dispatch_greedy``;
- :mod:`.lookahead` -- ``rollout`` / ``rollout_hedged``: ``dispatch`` / ``dispatch_hedged`` with a
  one-step Monte Carlo look-ahead;
- :mod:`.random_valid` -- ``random``; :mod:`.policy` -- ``rl`` (any TorchRL policy module);
- :mod:`.bounds` -- ``clairvoyant``: not a policy, the per-folder optimum with the times known;
- :mod:`.solver` -- CP-SAT / enumeration schedules of an assembly;
- :mod:`.registry` -- the one list of them: name -> builder, applicability, idling, kind.
"""

from hrc_torchrl.schedulers.base import Scheduler
from hrc_torchrl.schedulers.bounds import Clairvoyant
from hrc_torchrl.schedulers.dispatch import DispatchScheduler
from hrc_torchrl.schedulers.policy import PolicyScheduler
from hrc_torchrl.schedulers.random_valid import RandomScheduler
from hrc_torchrl.schedulers.registry import REGISTRY, SCHEDULER_NAMES, SchedulerSpec
from hrc_torchrl.schedulers.solver import nominal_schedule
from hrc_torchrl.schedulers.static import (
    ListScheduler,
    SAAResult,
    saa_allocation,
    static_saa_scheduler,
    static_scheduler,
)

__all__ = ["REGISTRY", "SCHEDULER_NAMES", "Clairvoyant", "DispatchScheduler", "ListScheduler",
           "PolicyScheduler", "RandomScheduler", "SAAResult", "Scheduler", "SchedulerSpec",
           "nominal_schedule", "saa_allocation", "static_saa_scheduler", "static_scheduler"]
