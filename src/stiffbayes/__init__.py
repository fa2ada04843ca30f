"""stiffbayes: Bayesian joint-stiffness identification for serial robots.

Importing the package enables float64 in JAX (deflections of 1e-5 m on 1 m poses).
The public API is listed explicitly in ``__all__``; the robot and kinematics names
are imported eagerly, the rest on first use (so that ``import stiffbayes`` and the
CLI start fast without importing numpyro, arviz or SQLite machinery they may not need).
"""

import importlib as _importlib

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
from .kinematics import (  # noqa: E402
    IKResult,
    dls_inverse,
    dls_inverse_variable,
    fk,
    ik,
    jacobian_base,
    jacobian_tool,
    joint_frames,
    manipulability,
    singular_values,
    variable_damping,
)
from .robot import Robot  # noqa: E402
from .robots import list_robots, load_robot  # noqa: E402

__version__ = "0.1.0"

# public name -> module that defines it (imported on first access)
_LAZY = {
    "robot_from_urdf": "urdf",
    # dexterity (seed 000 §3.2.1)
    "normalized_jacobian": "dexterity",
    "condition_number_frobenius": "dexterity",
    "inverse_condition": "dexterity",
    "dexterity_map": "dexterity",
    "high_dexterity_zones": "dexterity",
    # loads, elastostatics, sensors
    "HangingMass": "loads",
    "ForcePull": "loads",
    "wrench_base": "loads",
    "THESIS_LOAD": "loads",
    "joint_torques": "elastostatics",
    "deflection_linear": "elastostatics",
    "deflection_exact": "elastostatics",
    "compliance_cartesian": "elastostatics",
    "stiffness_cartesian": "elastostatics",
    "complementary_stiffness": "elastostatics",
    "gravity_torques": "elastostatics",
    "principal_compliance": "elastostatics",
    "PoseTracker": "sensors",
    "PointTracker": "sensors",
    "WirePotentiometer": "sensors",
    "DialGauge": "sensors",
    "JointEncoders": "sensors",
    "reading": "sensors",
    "predict_exact": "sensors",
    "predict_linear": "sensors",
    "sensor_jacobian": "sensors",
    "design_matrix": "sensors",
    "blind_joints": "sensors",
    # data and the thesis's methods
    "Dataset": "data",
    "Meta": "data",
    "read_table": "data",
    "write_table": "data",
    "make_dataset": "data",
    "fit_classical": "classical",
    "ClassicalResult": "classical",
    "random_design": "protocols",
    "thesis_design": "protocols",
    # simulated rig and safety
    "SimulatedRobot": "backends.sim",
    "SimulatedSensor": "backends.sim",
    "Envelope": "safety",
    "default_envelope": "safety",
    "pose_ok": "safety",
    "check_motion": "safety",
    "SafeRobot": "safety",
    # design, rig, store
    "Rig": "rig",
    "load_rig": "rig",
    "next_experiment": "design",
    "offline_design": "design",
    "candidate_poses": "design",
    "unexcitable_joints": "design",
    "CRITERIA": "design",
    "CampaignStore": "store",
    "export_table": "store",
    # inference and posteriors
    "fit": "inference",
    "laplace_start": "inference",
    "laplace_update": "inference",
    "Posterior": "posterior",
    "Prior": "priors",
    "default_prior": "priors",
    "stiffness_model": "model",
    # campaigns, report, real rigs
    "run_campaign": "campaign",
    "resume_campaign": "campaign",
    "CampaignResult": "campaign",
    "write_report": "report",
    "URRobot": "backends.ur",
    "SerialSensor": "backends.serial_sensor",
}

__all__ = [
    "Robot",
    "load_robot",
    "list_robots",
    "fk",
    "joint_frames",
    "jacobian_base",
    "jacobian_tool",
    "ik",
    "IKResult",
    "dls_inverse",
    "dls_inverse_variable",
    "variable_damping",
    "singular_values",
    "manipulability",
    "StiffbayesError",
    "RobotDefinitionError",
    "ConfigurationError",
    "DataError",
    "UnreachableError",
    "SafetyError",
    "HardwareError",
    *_LAZY,
]


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'stiffbayes' has no attribute {name!r}")
    value = getattr(_importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
