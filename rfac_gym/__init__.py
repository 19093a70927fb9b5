"""rfac-gym: a Gymnasium two-link arm for regressor-free adaptive control research.

Importing the package registers ``RFAC-Arm2-v0`` with Gymnasium (``gymnasium.make("rfac_gym:RFAC-Arm2-v0")``
imports it for you).
"""

from gymnasium.envs.registration import register, registry

from .env import OBSERVATION_BOUNDS, OBSERVATION_LAYOUT, ResetNeededError, RFACArm2Env, make_disturbance
from .lumped import BASE_PARAMETERS, COEFFICIENTS, LumpedModel
from .model import COEFFICIENT_FORMULAS, ArmModel, ArmParams
from .sim import ArmSimulation
from .trajectories import (
    CircleTrajectory,
    FourierTrajectory,
    SumTrajectory,
    Trajectory,
    evaluate_trajectory,
    make_trajectory,
)

__version__ = "0.1.0"

__all__ = [
    "ArmParams",
    "ArmModel",
    "LumpedModel",
    "COEFFICIENTS",
    "BASE_PARAMETERS",
    "COEFFICIENT_FORMULAS",
    "ArmSimulation",
    "RFACArm2Env",
    "OBSERVATION_LAYOUT",
    "OBSERVATION_BOUNDS",
    "ResetNeededError",
    "make_disturbance",
    "Trajectory",
    "CircleTrajectory",
    "FourierTrajectory",
    "SumTrajectory",
    "evaluate_trajectory",
    "make_trajectory",
    "ENV_ID",
]

ENV_ID = "RFAC-Arm2-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="rfac_gym.env:RFACArm2Env", vector_entry_point="rfac_gym.vector:RFACArm2VectorEnv")
