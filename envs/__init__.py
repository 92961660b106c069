"""The environment side of navrl: the flow (`envs.flow`: solver, stored snapshots, sampling) and the navigation
task (`envs.navigation`: swimmers, sensors, TorchRL and gymnasium envs)."""

import gymnasium as _gym

from .flow import FlowField, FlowFieldError, default_dataset_path

# `import envs` makes the single-swimmer gymnasium envs available without importing TorchRL
if "navrl/CylinderWake-v0" not in _gym.registry:
    _gym.register(id="navrl/CylinderWake-v0", entry_point="envs.navigation.gym_env:NavigationGymEnv")
if "navrl/DoubleGyre-v0" not in _gym.registry:
    _gym.register(id="navrl/DoubleGyre-v0", entry_point="envs.navigation.gym_env:NavigationGymEnv",
                  kwargs={"task": "double_gyre"})

__all__ = ["FlowField", "FlowFieldError", "default_dataset_path"]
