"""The batched simulator and its settings."""

from hrc_torchrl.env.config import RewardConfig, StressConfig
from hrc_torchrl.env.scheduling_env import HRCSchedulingEnv

__all__ = ["HRCSchedulingEnv", "RewardConfig", "StressConfig"]
