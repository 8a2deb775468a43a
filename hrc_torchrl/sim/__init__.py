"""The batched simulator and its settings."""

from hrc_torchrl.sim.batched_env import HRCSchedulingEnv
from hrc_torchrl.sim.settings import RewardConfig, StressConfig

__all__ = ["HRCSchedulingEnv", "RewardConfig", "StressConfig"]
