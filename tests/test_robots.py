"""Robot library, TOML loader, DH / URDF builders and their error messages."""

import math
import tomllib
from importlib import resources

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.kinematics.robot import Robot

UR5_TOML = (resources.files("stiffbayes.kinematics.robots") / "ur5.toml").read_text()


# ----------------------------------------------------------------------------- library
@pytest.mark.parametrize("name", sb.list_robots())
def test_every_file_states_units_frames_zero_pose_and_source(name):
    doc = tomllib.loads((resources.files("stiffbayes.kinematics.robots") / f"{name}.toml").read_text())
    for key in ("length_unit", "angle_unit", "base_frame", "zero_pose", "source", "convention"):
        assert isinstance(doc.get(key), str) and doc[key], (name, key)
    r = sb.load_robot(name)
    assert r.name == name and np.all(np.asarray(r.lower) < np.asarray(r.upper))
    np.testing.assert_allclose(np.asarray(r.gravity), [0, 0, -9.80665])


def test_library_contents():
    assert {"ur5", "ur5e", "ur10", "irb1400", "panda"} <= set(sb.list_robots())
    assert sb.load_robot("panda").n_joints == 7
    ur5 = sb.load_robot("ur5")
    np.testing.assert_allclose(np.asarray(ur5.masses), [3.7, 8.393, 2.33, 1.219, 1.219, 0.1879])
    np.testing.assert_allclose(np.asarray(ur5.upper), 2 * np.pi)
    # DH numbers of the issue / seed 000 Table 3: TCP at q = 0
    t = np.asarray(sb.fk(ur5, np.zeros(6)))
    np.testing.assert_allclose(t[:3, 3], [-0.425 - 0.39225, -(0.10915 + 0.0823), 0.089159 - 0.09465], atol=1e-12)
    ur5e = sb.load_robot("ur5e")
    np.testing.assert_allclose(np.asarray(ur5e.masses), [3.761, 8.058, 2.846, 1.37, 1.3, 0.365])
    t = np.asarray(sb.fk(ur5e, np.zeros(6)))
    np.testing.assert_allclose(t[:3, 3], [-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997], atol=1e-12)
    irb = sb.load_robot("irb1400")
    np.testing.assert_allclose(np.rad2deg(np.asarray(irb.upper)), [170, 70, 70, 150, 115, 300])


def test_from_dh_standard_is_product_of_a_i():
    rng = np.random.default_rng(0)
    d, a, al, off = rng.normal(size=(4, 5))
    r = Robot.from_dh(d, a, al, offset=off, name="rand")
    q = rng.normal(size=5)

    def a_i(th, di, ai, alpha):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(alpha), np.sin(alpha)
        return np.array([[ct, -st * ca, st * sa, ai * ct], [st, ct * ca, -ct * sa, ai * st], [0, sa, ca, di], [0, 0, 0, 1]])

    t = np.eye(4)
    for i in range(5):
        t = t @ a_i(q[i] + off[i], d[i], a[i], al[i])
    np.testing.assert_allclose(np.asarray(sb.fk(r, q)), t, atol=1e-12)


# ----------------------------------------------------------------------------- bad input
def _write(tmp_path, text, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda s: s.replace("a = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]", "a = [0.0, -0.425, -0.39225, 0.0, 0.0]"),
         r"bad\.toml \[dh\]: 'a' has 5 entries, expected 6"),
        (lambda s: s.replace("d = [0.089159,", "d = [nan,"), r"bad\.toml \[dh\]: 'd' contains a non-finite value"),
        (lambda s: s.replace("alpha = [1.5707963267948966,", "alpha = [inf,"), r"\[dh\]: 'alpha' contains a non-finite"),
        (lambda s: s.replace('mass = [3.7,', 'mass = ["x",'), r"\[links\]: 'mass' must be a list of numbers"),
        (lambda s: s.replace("[0.0, -0.02561, 0.00193]", "[0.0, -0.02561]"), r"\[links\]: 'com'"),
        (lambda s: s.replace("[limits]\n", "[limits]\nupper_typo = 1\n").replace("upper = [", "upper = [-7.0, "),
         r"\[limits\]: 'upper' has 7 entries"),
        (lambda s: s.replace('convention = "standard"', 'convention = "craig"'), r"bad\.toml: .*convention must be"),
        (lambda s: s.replace('length_unit = "m"', 'length_unit = "inch"'), r"bad\.toml: length_unit must be one of"),
        (lambda s: s.replace('zero_pose = "', 'zero_posture = "'), r"bad\.toml: missing key 'zero_pose'"),
        (lambda s: s.replace("[dh]\n", "[dhx]\n"), r"bad\.toml: missing key 'dh'"),
        (lambda s: "links = 3\n" + s.replace("[links]", "[linksx]"), r"bad\.toml: \[links\] must be a table"),
        (lambda s: s.replace("d = [0.089159", "d = [0.089159,,"), r"bad\.toml: malformed TOML"),
        (lambda s: s.replace('com_frame = "dh"', 'com_frame = "world"'), r"bad\.toml: .*com_frame must be"),
    ],
)
def test_malformed_or_incomplete_toml_names_file_and_key(tmp_path, edit, pattern):
    text = edit(UR5_TOML)
    assert text != UR5_TOML
    with pytest.raises(sb.RobotDefinitionError, match=pattern):
        sb.load_robot(_write(tmp_path, text))


def test_unknown_names_and_missing_files(tmp_path):
    with pytest.raises(sb.StiffbayesError, match=r"unknown robot 'ur6'; built-in robots: .*ur5"):
        sb.load_robot("ur6")
    with pytest.raises(sb.StiffbayesError, match=r"nope\.toml: robot file not found"):
        sb.load_robot(tmp_path / "nope.toml")
    with pytest.raises(sb.StiffbayesError, match="tool_length must be finite"):
        sb.load_robot("ur5", tool_length=float("nan"))


def test_from_dh_bad_tables():
    with pytest.raises(sb.RobotDefinitionError, match=r"'a' has shape \(2,\), expected \(3,\)"):
        Robot.from_dh([0, 0, 0], [0, 0], [0, 0, 0], name="x")
    with pytest.raises(sb.RobotDefinitionError, match=r"'alpha' has a non-finite value at index 1"):
        Robot.from_dh([0, 0, 0], [0, 0, 0], [0, np.nan, 0], name="x")
    with pytest.raises(sb.RobotDefinitionError, match="lower limit >= upper limit"):
        Robot.from_dh([0, 0], [0, 0], [0, 0], lower=[0, 1], upper=[1, 1])
    with pytest.raises(sb.RobotDefinitionError, match="convention"):
        Robot.from_dh([0], [0], [0], convention="dh")


# ----------------------------------------------------------------------------- URDF
def _ur5_urdf(tmp_path, *, tool_xyz=(0.0, 0.0, 0.0)):
    """A URDF of the UR5 written from its DH numbers (standard DH -> joint origins).

    Joint i origin = Tx(a_{i-1}) Rx(α_{i-1}) Tz(d_i), axis z; link i's COM converted from
    DH frame i to joint frame i with Tx(a_i) Rx(α_i); a fixed joint to ``tool0``.
    """
    doc = tomllib.loads(UR5_TOML)
    d, a, al = ([float(v) for v in doc["dh"][k]] for k in ("d", "a", "alpha"))
    mass, com = [float(v) for v in doc["links"]["mass"]], doc["links"]["com"]
    lines = ['<robot name="ur5_from_dh">', '  <link name="base_link"/>']
    parent = "base_link"
    for i in range(6):
        pa, pal = (a[i - 1], al[i - 1]) if i else (0.0, 0.0)
        xyz = (pa, -math.sin(pal) * d[i], math.cos(pal) * d[i])
        c = com[i]
        cj = (c[0] + a[i], math.cos(al[i]) * c[1] - math.sin(al[i]) * c[2], math.sin(al[i]) * c[1] + math.cos(al[i]) * c[2])
        lines += [
            f'  <link name="link{i + 1}"><inertial><origin xyz="{cj[0]!r} {cj[1]!r} {cj[2]!r}"/><mass value="{mass[i]!r}"/>'
            '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>',
            f'  <joint name="j{i + 1}" type="revolute"><parent link="{parent}"/><child link="link{i + 1}"/>'
            f'<origin xyz="{xyz[0]!r} {xyz[1]!r} {xyz[2]!r}" rpy="{pal!r} 0 0"/><axis xyz="0 0 1"/>'
            f'<limit lower="-6.283185307179586" upper="6.283185307179586" effort="150" velocity="3.14159"/></joint>',
        ]
        parent = f"link{i + 1}"
    lines += [
        '  <link name="tool0"/>',
        f'  <joint name="flange" type="fixed"><parent link="link6"/><child link="tool0"/>'
        f'<origin xyz="{a[5] + tool_xyz[0]!r} {tool_xyz[1]!r} {tool_xyz[2]!r}" rpy="{al[5]!r} 0 0"/></joint>',
        "</robot>",
    ]
    p = tmp_path / "ur5.urdf"
    p.write_text("\n".join(lines))
    return p


def test_urdf_ur5_equals_dh_ur5(tmp_path):
    dh = sb.load_robot("ur5")
    urdf = sb.robot_from_urdf(_ur5_urdf(tmp_path))
    assert urdf.n_joints == 6 and urdf.name == "ur5_from_dh"
    rng = np.random.default_rng(1)
    q = rng.uniform(-2 * np.pi, 2 * np.pi, (1000, 6))
    assert np.abs(np.asarray(sb.fk(urdf, q)) - np.asarray(sb.fk(dh, q))).max() <= 1e-12
    assert np.abs(np.asarray(sb.jacobian_base(urdf, q)) - np.asarray(sb.jacobian_base(dh, q))).max() <= 1e-12
    np.testing.assert_allclose(np.asarray(urdf.masses), np.asarray(dh.masses), rtol=1e-15)
    # centres of mass in the base frame agree (the joint frames of both differ only along the axis)
    def com_base(r):
        f = np.asarray(sb.joint_frames(r, q[:50]))
        return np.einsum("bnij,nj->bni", f[..., :3, :3], np.asarray(r.coms)) + f[..., :3, 3]
    np.testing.assert_allclose(com_base(urdf), com_base(dh), atol=1e-12)
    np.testing.assert_allclose(np.asarray(urdf.lower), -2 * np.pi)
    np.testing.assert_allclose(np.asarray(urdf.velocity_max), 3.14159)


def test_urdf_general_axes_fixed_joints_continuous_and_errors(tmp_path):
    import pinocchio as pin

    text = """<robot name="t">
 <link name="base"/><link name="l1"/><link name="l1b"/><link name="l2"/><link name="tip"/>
 <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.3" rpy="0.1 0.2 0.3"/>
   <axis xyz="0 1 1"/><limit lower="-1" upper="1.5" effort="1" velocity="2"/></joint>
 <joint name="f1" type="fixed"><parent link="l1"/><child link="l1b"/><origin xyz="0.2 0 0" rpy="0 0.5 0"/></joint>
 <joint name="j2" type="continuous"><parent link="l1b"/><child link="l2"/><origin xyz="0.4 0 0"/><axis xyz="1 0 0"/></joint>
 <joint name="f2" type="fixed"><parent link="l2"/><child link="tip"/><origin xyz="0 0 0.1" rpy="0 0 1"/></joint>
</robot>"""
    p = _write(tmp_path, text, "t.urdf")
    r = sb.robot_from_urdf(p)
    np.testing.assert_allclose(np.asarray(r.lower), [-1.0, -2 * np.pi])
    np.testing.assert_allclose(np.asarray(r.upper), [1.5, 2 * np.pi])
    # oracle: pinocchio on the same file (continuous joint: q = (cos, sin))
    model = pin.buildModelFromUrdf(str(p))
    data = model.createData()
    fid = model.getFrameId("tip")
    for qq in np.random.default_rng(2).uniform(-1, 1, (20, 2)):
        pin.framesForwardKinematics(model, data, np.array([qq[0], np.cos(qq[1]), np.sin(qq[1])]))
        np.testing.assert_allclose(np.asarray(sb.fk(r, qq)), data.oMf[fid].homogeneous, atol=1e-12)
    # tip_link selects the TCP
    r_l1 = sb.robot_from_urdf(p, tip_link="l1b")
    assert r_l1.n_joints == 1
    with pytest.raises(sb.RobotDefinitionError, match=r"tip_link 'nope' is not a link"):
        sb.robot_from_urdf(p, tip_link="nope")
    # prismatic joint refused
    prism = text.replace('type="continuous"', 'type="prismatic"').replace(
        '<axis xyz="1 0 0"/></joint>', '<axis xyz="1 0 0"/><limit lower="0" upper="1" effort="1" velocity="1"/></joint>')
    with pytest.raises(sb.RobotDefinitionError, match=r"joint 'j2' is JointModelP.*only revolute"):
        sb.robot_from_urdf(_write(tmp_path, prism, "p.urdf"))
    # branched model needs tip_link
    branched = text.replace("</robot>", '<link name="x"/><joint name="j3" type="revolute"><parent link="l1"/>'
                            '<child link="x"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>')
    with pytest.raises(sb.RobotDefinitionError, match="2 chain ends; pass tip_link"):
        sb.robot_from_urdf(_write(tmp_path, branched, "b.urdf"))
    with pytest.raises(sb.RobotDefinitionError, match=r"m\.urdf: not a valid URDF"):
        sb.robot_from_urdf(_write(tmp_path, "<robot name='x'><link ", "m.urdf"))
    with pytest.raises(sb.RobotDefinitionError, match="URDF file not found"):
        sb.robot_from_urdf(tmp_path / "absent.urdf")
