"""The wire-potentiometer rig that the hardware tests run against the fake UR controller.

One UR5, the thesis's LX-PA-style wire potentiometer (anchor and hook below), the
thesis's 1.904 kg mass on the 0.5 m cantilever and a test safety envelope; each test
appends the ``[hardware]`` tables it needs (host, serial port, load handler, driver).
"""

ANCHOR = [0.9, 0.0, 0.3]  # m, base frame: the wire's anchor
OFFSET = [0.5, 0.0, 0.0]  # m, tool frame: the hook (and the mass) at the cantilever's end
MASS = 1.904  # kg
L_WIRE, V_SUPPLY = 1.524, 10.0  # m stroke, V supply of the potentiometer (seed 000 eq. 112)


def wire_rig_head(name: str) -> str:
    """The rig TOML up to its ``[hardware]`` tables (robot, the wire sensor, the mass, the envelope)."""
    return f"""
name = "{name}"
robot = "ur5"
[sensors.wire]
type = "wire_potentiometer"
anchor = {ANCHOR}
offset = {OFFSET}
sigma = 2e-6
[loads.mass_1904g]
type = "hanging_mass"
mass = {MASS}
offset = {OFFSET}
[safety]
box_lo = [-1.0, -1.0, 0.0]
box_hi = [1.0, 1.0, 1.1]
sigma_min = 0.05
"""
