"""sb3_comtraq: budgeted active localization for trajectory tracking (ComTraQ-MPC), as a
Stable-Baselines3 / Gymnasium plug-in. Importing the package registers ``ComTraQ-v0`` and
``ComTraQFull-v0``."""

from sb3_comtraq.dynamics import VehicleParams
from sb3_comtraq.noise import NOISE_PRESETS, SlipModel
from sb3_comtraq.registration import register_envs
from sb3_comtraq.tasks import Task, meta_training_tasks, scenario
from sb3_comtraq.trajectory import Trajectory, TrajectoryError, load_trajectory

__version__ = "0.1.0"

register_envs()

__all__ = [
    "NOISE_PRESETS",
    "SlipModel",
    "Task",
    "Trajectory",
    "TrajectoryError",
    "VehicleParams",
    "load_trajectory",
    "meta_training_tasks",
    "register_envs",
    "scenario",
]
