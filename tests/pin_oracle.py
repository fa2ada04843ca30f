"""Independent pinocchio oracle for the built-in robots (test helper, not package code).

``pinocchio_model`` reads a robot TOML with :mod:`tomllib` itself, converts its units
and builds a :class:`pinocchio.Model` from the raw DH numbers with pinocchio's own SE3
algebra -- it never calls stiffbayes' conversion (``Robot.from_dh`` /
``robot_from_toml``), so comparing the two is a real cross-check.

Joint frames (so that ``data.oMi[i + 1]`` is comparable with stiffbayes'
``joint_frames(robot, q)[i]``):

* standard DH, A_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i): joint i's frame is
  DH_{i-1} · Tz(d_i) · Rz(θ_i), so its placement in the previous joint frame is
  Tx(a_{i-1}) Rx(α_{i-1}) Tz(d_i) (Tz(d_1) for the first joint), and DH frame i is
  joint frame i · Tx(a_i) Rx(α_i);
* modified (Craig) DH, A_i = Rx(α_{i-1}) Tx(a_{i-1}) Rz(θ_i) Tz(d_i): joint i's frame
  is DH frame i, placement Rx(α_{i-1}) Tx(a_{i-1}) Tz(d_i).

θ_i = q_i + offset_i: the offset is folded into the placement (· Rz(offset_i)), so
the pinocchio model takes the raw q. The "tcp" operational frame sits on the last
joint at (DH frame n relative to joint frame n) · [tool] xyz/rpy · Tz(tool_length).
Link masses go on the joints with their centre of mass converted from DH frame i
(``com_frame = "dh"``, the UR convention) or taken as is (``"joint"``); the rotational
inertia is zero (the TOMLs give none; gravity torques need only mass and COM).
Gravity is (0, 0, -9.80665) in the base frame.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = ["pinocchio_model", "toml_path", "pin_fk", "pin_jacobian_base", "pin_joint_frames", "pin_gravity"]

GRAVITY = 9.80665
_LEN = {"m": 1.0, "mm": 1e-3}
_ANG = {"rad": 1.0, "deg": math.pi / 180.0}


def toml_path(robot_name_or_toml_path) -> Path:
    """The TOML file of a built-in robot name, or the given path."""
    s = str(robot_name_or_toml_path)
    if s.endswith(".toml"):
        return Path(s)
    return Path(str(resources.files("stiffbayes.kinematics.robots") / f"{s}.toml"))


def _rx(t):
    return pin.SE3(pin.utils.rotate("x", float(t)), np.zeros(3))


def _rz(t):
    return pin.SE3(pin.utils.rotate("z", float(t)), np.zeros(3))


def _tx(v):
    return pin.SE3(np.eye(3), np.array([float(v), 0.0, 0.0]))


def _tz(v):
    return pin.SE3(np.eye(3), np.array([0.0, 0.0, float(v)]))


def pinocchio_model(robot_name_or_toml_path, *, with_tcp: bool = True, tool_length: float = 0.0) -> pin.Model:
    """Build a pinocchio Model from the raw numbers of a robot TOML (see module doc).

    Parameters
    ----------
    robot_name_or_toml_path : built-in robot name (``"ur5"``) or path to a ``.toml``
    with_tcp : add the operational frame ``"tcp"`` at the TCP
    tool_length : extra tool length [m] along the TCP z axis (as ``load_robot``)
    """
    doc = tomllib.loads(toml_path(robot_name_or_toml_path).read_text())
    ls = _LEN[doc.get("length_unit", "m")]
    as_ = _ANG[doc.get("angle_unit", "rad")]
    dh = doc["dh"]
    d = np.asarray(dh["d"], float) * ls
    a = np.asarray(dh["a"], float) * ls
    alpha = np.asarray(dh["alpha"], float) * as_
    n = d.size
    offset = np.asarray(dh.get("offset", [0.0] * n), float) * as_
    lim = doc.get("limits", {})
    lower = np.asarray(lim.get("lower", [-2 * math.pi / as_] * n), float) * as_
    upper = np.asarray(lim.get("upper", [2 * math.pi / as_] * n), float) * as_
    vmax = np.asarray(lim.get("velocity_max", [math.pi / as_] * n), float) * as_
    links = doc.get("links", {})
    mass = np.asarray(links.get("mass", [0.0] * n), float)
    com = np.asarray(links.get("com", [[0.0] * 3] * n), float).reshape(n, 3) * ls
    com_frame = links.get("com_frame", "dh")
    tool_t = doc.get("tool", {})
    xyz = np.asarray(tool_t.get("xyz", [0.0] * 3), float) * ls
    rpy = np.asarray(tool_t.get("rpy", [0.0] * 3), float) * as_
    tool = pin.SE3(pin.rpy.rpyToMatrix(*rpy), xyz) * _tz(tool_length)
    conv = doc["convention"]

    model = pin.Model()
    model.name = str(doc["name"])
    model.gravity = pin.Motion(np.array([0.0, 0.0, -GRAVITY]), np.zeros(3))
    parent = 0
    for i in range(n):
        if conv == "standard":
            prev = pin.SE3.Identity() if i == 0 else _tx(a[i - 1]) * _rx(alpha[i - 1])
            placement = prev * _tz(d[i])
            post = _tx(a[i]) * _rx(alpha[i])  # joint frame i -> DH frame i
        elif conv == "modified":
            placement = _rx(alpha[i]) * _tx(a[i]) * _tz(d[i])
            post = pin.SE3.Identity()
        else:
            raise ValueError(f"unknown convention {conv!r}")
        placement = placement * _rz(offset[i])
        jid = model.addJoint(
            parent,
            pin.JointModelRZ(),
            placement,
            f"joint{i + 1}",
            np.array([1e3]),
            np.array([vmax[i]]),
            np.array([lower[i]]),
            np.array([upper[i]]),
        )
        c = post.act(com[i]) if com_frame == "dh" else com[i].copy()
        model.appendBodyToJoint(jid, pin.Inertia(float(mass[i]), c, np.zeros((3, 3))), pin.SE3.Identity())
        parent = jid
    if with_tcp:
        model.addFrame(pin.Frame("tcp", parent, post * tool, pin.FrameType.OP_FRAME))
    return model


def pin_fk(model, data, q) -> np.ndarray:
    """4x4 pose of the ``tcp`` frame in the base frame."""
    q = np.asarray(q, float)
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[model.getFrameId("tcp")].homogeneous.copy()


def pin_jacobian_base(model, data, q) -> np.ndarray:
    """6xn Jacobian of the ``tcp`` frame, LOCAL_WORLD_ALIGNED (rows [v; ω], base axes)."""
    q = np.asarray(q, float)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    return pin.getFrameJacobian(model, data, model.getFrameId("tcp"), pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).copy()


def pin_joint_frames(model, data, q) -> np.ndarray:
    """(n, 4, 4) base-frame poses of the joint frames (after each joint's rotation)."""
    q = np.asarray(q, float)
    pin.forwardKinematics(model, data, q)
    return np.stack([data.oMi[i].homogeneous.copy() for i in range(1, model.njoints)])


def pin_gravity(model, data, q) -> np.ndarray:
    """(n,) gravity torques g(q) (the torques that hold the arm still, RNEA at rest)."""
    return pin.computeGeneralizedGravity(model, data, np.asarray(q, float)).copy()
