"""stiffbayes: Bayesian joint-stiffness identification for serial robots.

The public API is listed explicitly in ``__all__``. Every name but the errors is
imported on first use, so ``import stiffbayes`` and ``stiffbayes --help`` load neither
JAX nor numpyro; the first computing name you touch enables float64 in JAX
(deflections of 1e-5 m on 1 m poses) and the persistent compilation cache
(:mod:`stiffbayes._cache`).
"""

import importlib as _importlib

from stiffbayes.errors import (
    ConfigurationError,
    DataError,
    HardwareError,
    RobotDefinitionError,
    SafetyError,
    StiffbayesError,
    UnreachableError,
)

__version__ = "0.1.0"

# public name -> module that defines it (imported on first access)
_LAZY = {
    # the robot and its kinematics
    "Robot": "kinematics.robot",
    "load_robot": "kinematics.robots",
    "list_robots": "kinematics.robots",
    "fk": "kinematics.chain",
    "joint_frames": "kinematics.chain",
    "jacobian_base": "kinematics.chain",
    "jacobian_tool": "kinematics.chain",
    "ik": "kinematics.inverse",
    "IKResult": "kinematics.inverse",
    "dls_inverse": "kinematics.inverse",
    "dls_inverse_variable": "kinematics.inverse",
    "variable_damping": "kinematics.inverse",
    "singular_values": "kinematics.inverse",
    "manipulability": "kinematics.inverse",
    "robot_from_urdf": "kinematics.urdf",
    # dexterity (seed 000 §3.2.1)
    "normalized_jacobian": "kinematics.dexterity",
    "condition_number_frobenius": "kinematics.dexterity",
    "inverse_condition": "kinematics.dexterity",
    "dexterity_map": "kinematics.dexterity",
    "high_dexterity_zones": "kinematics.dexterity",
    # loads, elastostatics, sensors
    "HangingMass": "mechanics.loads",
    "ForcePull": "mechanics.loads",
    "wrench_base": "mechanics.loads",
    "THESIS_LOAD": "mechanics.loads",
    "joint_torques": "mechanics.elastostatics",
    "deflection_linear": "mechanics.elastostatics",
    "deflection_exact": "mechanics.elastostatics",
    "compliance_cartesian": "mechanics.elastostatics",
    "stiffness_cartesian": "mechanics.elastostatics",
    "complementary_stiffness": "mechanics.elastostatics",
    "gravity_torques": "mechanics.elastostatics",
    "principal_compliance": "mechanics.elastostatics",
    "PoseTracker": "mechanics.sensors",
    "PointTracker": "mechanics.sensors",
    "WirePotentiometer": "mechanics.sensors",
    "DialGauge": "mechanics.sensors",
    "JointEncoders": "mechanics.sensors",
    "reading": "mechanics.sensors",
    "predict_exact": "mechanics.sensors",
    "predict_linear": "mechanics.sensors",
    "sensor_jacobian": "mechanics.sensors",
    "design_matrix": "mechanics.sensors",
    "blind_joints": "mechanics.sensors",
    # data and the thesis's methods
    "Dataset": "data.table",
    "Meta": "data.sidecar",
    "read_table": "data.table",
    "write_table": "data.table",
    "make_dataset": "data.table",
    "fit_classical": "inference.classical",
    "ClassicalResult": "inference.classical",
    "random_design": "design.protocols",
    "thesis_design": "design.protocols",
    # simulated rig and safety
    "SimulatedRobot": "hardware.sim",
    "SimulatedSensor": "hardware.sim",
    "Envelope": "hardware.envelope",
    "default_envelope": "hardware.envelope",
    "pose_ok": "hardware.safety",
    "check_motion": "hardware.safety",
    "SafeRobot": "hardware.safe_robot",
    # design, rig, store
    "Rig": "campaign.rig",
    "load_rig": "campaign.rig",
    "next_experiment": "design.proposals",
    "offline_design": "design.proposals",
    "candidate_poses": "design.proposals",
    "unexcitable_joints": "design.proposals",
    "CRITERIA": "design.proposals",
    "CampaignStore": "campaign.store",
    "export_table": "campaign.export",
    # inference and posteriors
    "fit": "inference.fits",
    "laplace_start": "inference.laplace",
    "laplace_update": "inference.laplace",
    "Posterior": "inference.posterior",
    "Prior": "inference.priors",
    "default_prior": "inference.priors",
    "stiffness_model": "inference.model",
    # campaigns, report, real rigs
    "run_campaign": "campaign.loop",
    "resume_campaign": "campaign.loop",
    "CampaignResult": "campaign.results",
    "write_report": "campaign.report",
    "URRobot": "hardware.ur",
    "SerialSensor": "hardware.serial_sensor",
}

__all__ = [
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
