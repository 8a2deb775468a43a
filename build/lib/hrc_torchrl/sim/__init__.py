"""The batched simulator and its settings."""

from hrc_torchrl.problem.settings import RewardConfig, StressConfig
from hrc_torchrl.sim.batched_env import HRCSchedulingEnv

__all__ = ["HRCSchedulingEnv", "RewardConfig", "StressConfig"]
