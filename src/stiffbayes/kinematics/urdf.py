"""Robots from URDF files, through pinocchio (``pinocchio.buildModelFromUrdf``).

Pinocchio parses the URDF, merges fixed joints into the placements and inertias of
the moving joints, and gives, for every joint, its placement in the parent joint
frame and its inertia in its own (moving) joint frame. That is exactly the chain
representation of :class:`~stiffbayes.kinematics.robot.Robot` (DESIGN §4): joint i = fixed
placement P_i, then a rotation about the unit axis a_i of the local frame; joint
frame i is pinocchio's joint frame i, so link masses and centres of mass carry over
unchanged. The tool transform is the placement of ``tip_link`` in the frame of the
last joint of the chain.

Supported joints: revolute (aligned or not) and continuous (unbounded revolute; its
limits become ±2π). Any other moving joint on the chain (prismatic, floating,
planar) is refused. Branches off the chain are ignored (their masses too).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from stiffbayes.errors import RobotDefinitionError
from stiffbayes.kinematics.robot import GRAVITY, Robot

__all__ = ["robot_from_urdf"]

_REVOLUTE = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")
_CONTINUOUS = ("JointModelRUBX", "JointModelRUBY", "JointModelRUBZ", "JointModelRevoluteUnboundedUnaligned")


def robot_from_urdf(path, *, tip_link: str | None = None, name: str | None = None,
                    nominal_stiffness=None, payload_max: float = 0.0) -> Robot:
    """Build a :class:`Robot` from a URDF file.

    Parameters
    ----------
    path : the ``.urdf`` file
    tip_link : link whose frame is the TCP; default: the only leaf link of an
        unbranched chain (a branched model needs it)
    name : robot name (default: the URDF's ``<robot name>``)
    nominal_stiffness, payload_max : passed to :meth:`Robot.from_chain`
    """
    import pinocchio as pin

    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise RobotDefinitionError(f"{where}: URDF file not found")
    try:
        model = pin.buildModelFromUrdf(str(path))
    except (ValueError, RuntimeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RobotDefinitionError(f"{where}: not a valid URDF ({first})") from None
    bodies = [f for f in model.frames if f.type == pin.FrameType.BODY]
    if tip_link is None:
        parents = {int(model.parents[j]) for j in range(1, model.njoints)}
        leaves = [j for j in range(1, model.njoints) if j not in parents]
        if len(leaves) != 1:
            raise RobotDefinitionError(
                f"{where}: the model has {len(leaves)} chain ends; pass tip_link= (one of the links: "
                f"{', '.join(f.name for f in bodies)})"
            )
        tip_joint = leaves[0]
        # deepest body frame on that joint (the last link, fixed children included)
        on_tip = [k for k, f in enumerate(model.frames) if f.type == pin.FrameType.BODY and f.parentJoint == tip_joint]
        frame_id = on_tip[-1]
    else:
        if not model.existFrame(tip_link, pin.FrameType.BODY):
            raise RobotDefinitionError(
                f"{where}: tip_link {tip_link!r} is not a link of the URDF (links: {', '.join(f.name for f in bodies)})"
            )
        frame_id = model.getFrameId(tip_link, pin.FrameType.BODY)
    frame = model.frames[frame_id]
    chain = []
    j = int(frame.parentJoint)
    while j != 0:
        chain.append(j)
        j = int(model.parents[j])
    chain.reverse()
    if not chain:
        raise RobotDefinitionError(f"{where}: no moving joint between the root and link {frame.name!r}")

    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    placements, axes, lower, upper, vmax, masses, coms = [], [], [], [], [], [], []
    for j in chain:
        jm = model.joints[j]
        kind = jm.shortname()
        jname = model.names[j]
        if kind not in _REVOLUTE + _CONTINUOUS:
            raise RobotDefinitionError(f"{where}: joint {jname!r} is {kind}; only revolute and continuous joints are supported")
        placements.append(np.asarray(model.jointPlacements[j].homogeneous))
        s = np.asarray(data.joints[j].S).reshape(6)
        if np.linalg.norm(s[:3]) > 1e-12 or abs(np.linalg.norm(s[3:]) - 1.0) > 1e-9:
            raise RobotDefinitionError(f"{where}: joint {jname!r}: motion subspace is not a pure rotation")
        axes.append(s[3:])
        if kind in _CONTINUOUS:
            lower.append(-2 * math.pi)
            upper.append(2 * math.pi)
        else:
            lo, hi = float(model.lowerPositionLimit[jm.idx_q]), float(model.upperPositionLimit[jm.idx_q])
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
                raise RobotDefinitionError(f"{where}: joint {jname!r}: invalid limits lower={lo}, upper={hi}")
            lower.append(lo)
            upper.append(hi)
        v = float(model.velocityLimit[jm.idx_v])
        vmax.append(v if math.isfinite(v) and v > 0 else math.pi)
        masses.append(float(model.inertias[j].mass))
        coms.append(np.asarray(model.inertias[j].lever))
    return Robot.from_chain(
        np.stack(placements),
        np.stack(axes),
        tool=np.asarray(frame.placement.homogeneous),
        lower=np.array(lower),
        upper=np.array(upper),
        velocity_max=np.array(vmax),
        masses=np.array(masses),
        coms=np.stack(coms),
        gravity=(0.0, 0.0, -GRAVITY),
        payload_max=payload_max,
        nominal_stiffness=nominal_stiffness,
        name=name or model.name or path.stem,
        source=f"URDF {path.name} (through pinocchio {pin.__version__}), tip link {frame.name!r}",
    )
