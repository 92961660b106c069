"""The navigation task: point swimmers crossing the cylinder wake, as TorchRL and gymnasium environments."""

from .config import ARRIVAL_RULES, TASKS, NavigationConfig, task_name, task_numbers, task_preset, task_record
from .dynamics import COLLISION, EXIT, FAILURE_NAMES, NONE, SUCCESS, TIMEOUT, Outcome
from .env import INFO_KEYS, NavigationEnv
from .gym_env import NavigationGymEnv
from .sensors import (
    FlowProbe,
    PreviousFix,
    RelativePosition,
    Sensor,
    SensorReading,
    fix_noise,
    register_sensor_set,
    sensor_set_names,
    track_flow_estimate,
)
from .swimmers import SwimmerBatch

__all__ = [
    "ARRIVAL_RULES",
    "TASKS",
    "task_name",
    "task_numbers",
    "task_preset",
    "task_record",
    "COLLISION",
    "NavigationGymEnv",
    "EXIT",
    "FAILURE_NAMES",
    "INFO_KEYS",
    "NONE",
    "Outcome",
    "SUCCESS",
    "TIMEOUT",
    "NavigationEnv",
    "FlowProbe",
    "NavigationConfig",
    "PreviousFix",
    "RelativePosition",
    "Sensor",
    "SensorReading",
    "SwimmerBatch",
    "register_sensor_set",
    "sensor_set_names",
    "track_flow_estimate",
    "fix_noise",
]
