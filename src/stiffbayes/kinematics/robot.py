"""The robot description: one kinematic-chain representation for every serial arm.

A chain of n revolute joints. Joint i is a fixed placement ``P_i`` (SE3, relative to
the previous joint frame) followed by a rotation by ``q_i + o_i`` about the unit axis
``a_i`` of the local frame; a fixed ``tool`` transform follows the last joint and a
fixed ``base`` transform precedes the first (DESIGN §4):

    T(q) = B · P_1 R(a_1, q_1 + o_1) · P_2 R(a_2, q_2 + o_2) ··· P_n R(a_n, q_n + o_n) · T_tool

"Joint frame i" is the frame right after the rotation of joint i; link i (the body
moved by joint i) is rigidly attached to it, and its centre of mass ``coms[i]`` is
expressed in it. The base frame is the frame in which ``B`` is the identity (for the
built-in robots: the manufacturer's base frame, z up, see each TOML file).

Standard DH (A_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)) and modified/Craig DH
(A_i = Rx(α_{i-1}) Tx(a_{i-1}) Rz(θ_i) Tz(d_i)) both convert to it exactly, with
θ_i = q_i + offset_i; see :meth:`Robot.from_dh`.

A :class:`Robot` is an immutable pytree (``equinox.Module``): it can be passed
through ``jax.jit``/``vmap``/``grad``; it never stores a joint configuration.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stiffbayes._validate import device_array
from stiffbayes.errors import RobotDefinitionError
from stiffbayes.kinematics.transforms import rot_x, translation

__all__ = ["Robot", "GRAVITY"]

#: standard gravity [m/s^2]
GRAVITY = 9.80665


def _arr(x, name, shape, *, where):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise RobotDefinitionError(f"{where}: {name!r} is not numeric") from None
    if a.shape != shape:
        raise RobotDefinitionError(f"{where}: {name!r} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        idx = int(np.argwhere(~np.isfinite(a.reshape(-1)))[0][0])
        raise RobotDefinitionError(f"{where}: {name!r} has a non-finite value at index {idx}")
    return a


class Robot(eqx.Module):
    """A serial revolute arm as arrays (SI units: m, rad, kg).

    Attributes
    ----------
    placements : (n, 4, 4) fixed transform before each joint, in the previous joint frame
    axes : (n, 3) unit rotation axis of each joint in its local frame
    offsets : (n,) θ_i = q_i + offsets_i [rad]
    base, tool : (4, 4) base-frame placement of the chain and TCP in the last joint frame
    lower, upper : (n,) joint limits [rad]
    velocity_max : (n,) joint speed limits [rad/s]
    masses : (n,) link masses [kg] (zero where unknown)
    coms : (n, 3) link centres of mass in joint frame i [m]
    gravity : (3,) gravity acceleration in the base frame [m/s^2]
    payload_max : rated payload [kg]
    nominal_stiffness : (n,) a plausible joint stiffness [Nm/rad] (prior centre)
    name, source : descriptive strings (static)
    """

    placements: jnp.ndarray
    axes: jnp.ndarray
    offsets: jnp.ndarray
    base: jnp.ndarray
    tool: jnp.ndarray
    lower: jnp.ndarray
    upper: jnp.ndarray
    velocity_max: jnp.ndarray
    masses: jnp.ndarray
    coms: jnp.ndarray
    gravity: jnp.ndarray
    payload_max: float
    nominal_stiffness: jnp.ndarray
    name: str = eqx.field(static=True, default="robot")
    source: str = eqx.field(static=True, default="")

    @property
    def n_joints(self) -> int:
        """Number of joints n."""
        return int(self.axes.shape[0])

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_chain(
        cls,
        placements,
        axes,
        *,
        offsets=None,
        base=None,
        tool=None,
        lower=None,
        upper=None,
        velocity_max=None,
        masses=None,
        coms=None,
        gravity=(0.0, 0.0, -GRAVITY),
        payload_max=0.0,
        nominal_stiffness=None,
        name="robot",
        source="",
    ) -> "Robot":
        """Build a robot directly from placements and axes (validated, SI units)."""
        where = f"robot {name!r}"
        placements = np.asarray(placements, dtype=np.float64)
        if placements.ndim != 3 or placements.shape[1:] != (4, 4):
            raise RobotDefinitionError(f"{where}: 'placements' must have shape (n, 4, 4), got {placements.shape}")
        n = placements.shape[0]
        if n < 1:
            raise RobotDefinitionError(f"{where}: a robot needs at least one joint")
        placements = _arr(placements, "placements", (n, 4, 4), where=where)
        axes = _arr(axes, "axes", (n, 3), where=where)
        norms = np.linalg.norm(axes, axis=1)
        if np.any(norms < 1e-12):
            raise RobotDefinitionError(f"{where}: joint {int(np.argmin(norms)) + 1} has a zero axis")
        axes = axes / norms[:, None]
        full = lambda v, default, nm: _arr(np.full(n, default) if v is None else v, nm, (n,), where=where)
        offsets = full(offsets, 0.0, "offset")
        lower = full(lower, -2 * np.pi, "lower")
        upper = full(upper, 2 * np.pi, "upper")
        if np.any(lower >= upper):
            j = int(np.argmax(lower >= upper)) + 1
            raise RobotDefinitionError(f"{where}: joint {j} has lower limit >= upper limit")
        velocity_max = full(velocity_max, np.pi, "velocity_max")
        masses = full(masses, 0.0, "mass")
        if np.any(masses < 0):
            raise RobotDefinitionError(f"{where}: negative link mass at joint {int(np.argmax(masses < 0)) + 1}")
        nominal_stiffness = full(nominal_stiffness, 1.0e4, "nominal_stiffness")
        if np.any(nominal_stiffness <= 0):
            raise RobotDefinitionError(f"{where}: nominal stiffness must be positive")
        coms = _arr(np.zeros((n, 3)) if coms is None else coms, "com", (n, 3), where=where)
        base = _arr(np.eye(4) if base is None else base, "base", (4, 4), where=where)
        tool = _arr(np.eye(4) if tool is None else tool, "tool", (4, 4), where=where)
        for nm, t in (("base", base), ("tool", tool)):
            r = t[:3, :3]
            if not np.allclose(r.T @ r, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
                raise RobotDefinitionError(f"{where}: {nm!r} is not a rigid transform (rotation part not orthonormal)")
        gravity = _arr(gravity, "gravity", (3,), where=where)
        return cls(
            placements=device_array(placements),
            axes=device_array(axes),
            offsets=device_array(offsets),
            base=device_array(base),
            tool=device_array(tool),
            lower=device_array(lower),
            upper=device_array(upper),
            velocity_max=device_array(velocity_max),
            masses=device_array(masses),
            coms=device_array(coms),
            gravity=device_array(gravity),
            payload_max=float(payload_max),
            nominal_stiffness=device_array(nominal_stiffness),
            name=str(name),
            source=str(source),
        )

    @classmethod
    def from_dh(
        cls,
        d,
        a,
        alpha,
        *,
        offset=None,
        convention: str = "standard",
        lower=None,
        upper=None,
        tool=None,
        name=None,
        base=None,
        masses=None,
        coms=None,
        com_frame: str = "dh",
        **kwargs,
    ) -> "Robot":
        """Build a robot from a Denavit-Hartenberg table (SI units).

        Row i holds (d_i, a_i, α_i, offset_i) for ``convention="standard"``
        (A_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i), seed 000 eq. 10) and (d_i, a_{i-1},
        α_{i-1}, offset_i) for ``convention="modified"`` (Craig, A_i = Rx(α_{i-1})
        Tx(a_{i-1}) Rz(θ_i) Tz(d_i), seed 001 eq. 2.7), with θ_i = q_i + offset_i.
        Without ``tool`` the TCP is DH frame n, so ``fk`` is the product of the A_i.

        Parameters
        ----------
        coms : (n, 3), optional
            Link centres of mass. With ``com_frame="dh"`` (default) they are in DH
            frame i (the frame after A_i, as UR publishes them); with ``"joint"`` in the
            joint frame of this representation.
        """
        name = name or "dh-robot"
        where = f"robot {name!r}"
        d = np.atleast_1d(np.asarray(d, dtype=np.float64))
        n = d.shape[0]
        if d.ndim != 1 or n < 1:
            raise RobotDefinitionError(f"{where}: 'd' must be a 1-D array of length n >= 1")
        d = _arr(d, "d", (n,), where=where)
        a = _arr(a, "a", (n,), where=where)
        alpha = _arr(alpha, "alpha", (n,), where=where)
        offset = _arr(np.zeros(n) if offset is None else offset, "offset", (n,), where=where)
        rx = lambda t: np.asarray(_pad(np.asarray(rot_x(t))))
        placements = np.zeros((n, 4, 4))
        post = []  # fixed part after joint i's rotation, to reach DH frame i
        if convention == "standard":
            # A_i = Tz(d_i) Rz(θ_i) Tx(a_i) Rx(α_i) (Rz and Tz commute)
            prev = np.eye(4)
            for i in range(n):
                placements[i] = prev @ translation(z=d[i])
                f = translation(x=a[i]) @ rx(alpha[i])
                post.append(f)
                prev = f
            tool_eff = prev @ (np.eye(4) if tool is None else np.asarray(tool, dtype=np.float64))
        elif convention == "modified":
            for i in range(n):
                placements[i] = rx(alpha[i]) @ translation(x=a[i]) @ translation(z=d[i])
                post.append(np.eye(4))
            tool_eff = np.eye(4) if tool is None else np.asarray(tool, dtype=np.float64)
        else:
            raise RobotDefinitionError(f"{where}: convention must be 'standard' or 'modified', got {convention!r}")
        if coms is not None:
            coms = _arr(coms, "com", (n, 3), where=where)
            if com_frame == "dh":
                coms = np.stack([post[i][:3, :3] @ coms[i] + post[i][:3, 3] for i in range(n)])
            elif com_frame != "joint":
                raise RobotDefinitionError(f"{where}: com_frame must be 'dh' or 'joint', got {com_frame!r}")
        axes = np.tile([0.0, 0.0, 1.0], (n, 1))
        return cls.from_chain(
            placements,
            axes,
            offsets=offset,
            base=base,
            tool=tool_eff,
            lower=lower,
            upper=upper,
            masses=masses,
            coms=coms,
            name=name,
            **kwargs,
        )

    def replace(self, **changes) -> "Robot":
        """A copy with some fields replaced (the robot itself is immutable)."""
        import dataclasses

        return dataclasses.replace(self, **changes)

    def with_tool(self, tool) -> "Robot":
        """A copy whose TCP is ``tool`` (4x4, in the current TCP frame) further out."""
        tool = _arr(tool, "tool", (4, 4), where=f"robot {self.name!r}")
        return self.replace(tool=self.tool @ jnp.asarray(tool))


def _pad(r3):
    t = np.eye(4)
    t[:3, :3] = r3
    return t
