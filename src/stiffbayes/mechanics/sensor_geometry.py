"""The hand-measured geometry of a sensor as a parameter vector (issue 12's ``fixture`` term).

A tracker's reflector offset, a wire's anchor, a dial gauge's axis are measured by hand to
a few mm; the ``fixture`` nuisance term of :mod:`stiffbayes.inference.models` and the
design (:mod:`stiffbayes.design.marginal`) treat them as unknowns g. Pure functions over
the sensor pytrees of :mod:`stiffbayes.mechanics.sensors`, traceable.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from stiffbayes.mechanics.sensors import DialGauge, JointEncoders, Sensor, WirePotentiometer

__all__ = ["geometry_size", "with_geometry"]


def geometry_size(sensor: Sensor) -> int:
    """Number of hand-measured geometry parameters g of a sensor (issue 12's ``fixture`` term).

    3 for the tool offset of a tracker, 6 for a wire potentiometer (offset, anchor) or a
    dial gauge (offset, axis), 0 for joint encoders (no fixture).
    """
    if isinstance(sensor, JointEncoders):
        return 0
    return 6 if isinstance(sensor, (WirePotentiometer, DialGauge)) else 3


def with_geometry(sensor: Sensor, g) -> Sensor:
    """The sensor with its geometry moved by g (:func:`geometry_size` entries; traceable).

    g[:3] is added to ``offset_tool`` [m, TCP frame], g[3:6] to ``anchor_base`` [m] of a
    wire potentiometer or to ``axis_base`` [rad, small rotation as a vector added to the
    unit axis] of a dial gauge.
    """
    if geometry_size(sensor) == 0:
        return sensor
    s = eqx.tree_at(lambda z: z.offset_tool, sensor, jnp.asarray(sensor.offset_tool) + g[:3])
    extra = "anchor_base" if isinstance(sensor, WirePotentiometer) else "axis_base" if isinstance(sensor, DialGauge) else None
    if extra is not None:
        s = eqx.tree_at(lambda z: getattr(z, extra), s, jnp.asarray(getattr(sensor, extra)) + g[3:6])
    return s
