"""stiffbayes: Bayesian joint-stiffness identification for serial robots.

Importing the package enables float64 in JAX (deflections of 1e-5 m on 1 m poses).
The public API is re-exported here explicitly.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from .errors import (  # noqa: E402
    ConfigurationError,
    DataError,
    HardwareError,
    RobotDefinitionError,
    SafetyError,
    StiffbayesError,
    UnreachableError,
)
from .kinematics import fk, jacobian_base, jacobian_tool, joint_frames  # noqa: E402
from .robot import Robot  # noqa: E402
from .robots import list_robots, load_robot  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "Robot",
    "load_robot",
    "list_robots",
    "fk",
    "joint_frames",
    "jacobian_base",
    "jacobian_tool",
    "StiffbayesError",
    "RobotDefinitionError",
    "ConfigurationError",
    "DataError",
    "UnreachableError",
    "SafetyError",
    "HardwareError",
]
