"""hrc_torchrl: human-aware task scheduling for human-robot collaborative assembly, in TorchRL."""

from hrc_torchrl.config import make_env, make_folder_env
from hrc_torchrl.config import register_envs as _register_envs
from hrc_torchrl.errors import AssemblyError, ConfigError
from hrc_torchrl.problem.assembly import Assembly, load_assembly
from hrc_torchrl.sim import HRCSchedulingEnv

_register_envs()  # gymnasium.make("hrc_torchrl/FolderAssembly-v0"); idempotent

__all__ = ["Assembly", "AssemblyError", "ConfigError", "HRCSchedulingEnv", "load_assembly",
           "make_env", "make_folder_env"]
__version__ = "0.1.0"
