"""The compiled Jacobian kernel (stiffbayes._kinematics_cpu via _native) against the
pure-JAX core it replaces, pinocchio, and under every JAX transformation.

Tolerances: 1e-14 between the kernel and the JAX core (the same arithmetic, in another
order of rounding: a few ulp of O(1) entries); 1e-12 against pinocchio (issue 2).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pin_oracle import pin_jacobian_base, pinocchio_model

import stiffbayes as sb
from stiffbayes.kinematics import _native
from stiffbayes.kinematics import chain as kin

ROBOTS = ["ur5", "ur5e", "ur10", "irb1400", "panda"]


def jax_core(robot, q):
    """The pure-JAX Jacobian (what runs without the kernel), for any leading batch."""
    cst = kin._chain_constants(robot)
    return np.asarray(jax.jit(kin._jacobian_any_jax)(jnp.asarray(q), robot.offsets, cst.a, cst.a_rz, cst.t))


def test_kernel_is_built_and_registered():
    # the build (setup.py) must produce it on this machine: without it jacobian_base
    # silently loses its speed, which the benchmark of issue 2 depends on
    assert _native.available()


@pytest.mark.parametrize("name", ROBOTS)
def test_kernel_equals_jax_core_and_pinocchio(name):
    robot = sb.load_robot(name)
    rng = np.random.default_rng(7)
    # ±3 rad beyond the limits too: the range reduction of sin/cos is exercised
    q = rng.uniform(np.asarray(robot.lower) - 3.0, np.asarray(robot.upper) + 3.0, (1000, robot.n_joints))
    j = np.asarray(sb.jacobian_base(robot, q))
    assert np.abs(j - jax_core(robot, q)).max() <= 1e-14
    model = pinocchio_model(name)
    data = model.createData()
    expect = np.stack([pin_jacobian_base(model, data, qq) for qq in q[:200]])
    assert np.abs(j[:200] - expect).max() <= 1e-12


@pytest.mark.parametrize("batch", [(), (1,), (63,), (64,), (65,), (129,), (2049,), (3, 5), (2, 0)])
def test_batch_shapes_and_block_remainders(batch):
    robot = sb.load_robot("ur5")
    q = np.random.default_rng(sum(batch) + 1).uniform(-7.0, 7.0, batch + (6,))
    j = np.asarray(sb.jacobian_base(robot, q))
    assert j.shape == batch + (6, 6)
    flat = q.reshape(-1, 6)
    if flat.shape[0]:
        # configuration by configuration: a result does not depend on its place in a block
        one = np.stack([np.asarray(sb.jacobian_base(robot, qq)) for qq in flat[:70]])
        assert np.array_equal(j.reshape(-1, 6, 6)[:70], one)
        assert np.abs(j.reshape(-1, 6, 6) - jax_core(robot, flat)).max() <= 1e-14


def test_vmap_over_configurations_and_over_robots():
    robot = sb.load_robot("ur5")
    q = np.random.default_rng(3).uniform(-3.0, 3.0, (40, 6))
    j = np.asarray(sb.jacobian_base(robot, q))
    per_q = jax.jit(jax.vmap(lambda qq: sb.jacobian_base(robot, qq)))(jnp.asarray(q))
    assert np.array_equal(np.asarray(per_q), j)
    nested = jax.vmap(jax.vmap(lambda qq: sb.jacobian_base(robot, qq)))(jnp.asarray(q.reshape(4, 10, 6)))
    assert np.array_equal(np.asarray(nested).reshape(40, 6, 6), j)
    # a batch of robots (batched chain constants) goes to the JAX core
    offsets = jnp.stack([robot.offsets, robot.offsets + 0.3, robot.offsets - 1.0])
    per_robot = jax.vmap(lambda o: sb.jacobian_base(robot.replace(offsets=o), q[:5]))(offsets)
    for k in range(3):
        expect = jax_core(robot.replace(offsets=offsets[k]), q[:5])
        assert np.abs(np.asarray(per_robot[k]) - expect).max() <= 1e-14


def test_derivatives_come_from_the_jax_core():
    robot = sb.load_robot("panda")
    q0 = jnp.asarray(np.random.default_rng(5).uniform(-1.0, 1.0, 7))
    cst = kin._chain_constants(robot)
    core = lambda qq: kin._jacobian_any_jax(qq, robot.offsets, cst.a, cst.a_rz, cst.t)
    d_pub = jax.jacfwd(lambda qq: sb.jacobian_base(robot, qq))(q0)
    d_core = jax.jacfwd(core)(q0)
    assert np.abs(np.asarray(d_pub) - np.asarray(d_core)).max() <= 1e-13
    g_pub = jax.grad(lambda qq: jnp.sum(sb.jacobian_base(robot, qq) ** 2))(q0)
    g_core = jax.grad(lambda qq: jnp.sum(core(qq) ** 2))(q0)
    assert np.abs(np.asarray(g_pub) - np.asarray(g_core)).max() <= 1e-12
    # and they are derivatives: central differences of the Jacobian itself (h = 1e-6)
    h, e = 1e-6, np.eye(7)
    fd = np.stack([(np.asarray(sb.jacobian_base(robot, q0 + h * e[i])) - np.asarray(sb.jacobian_base(robot, q0 - h * e[i])))
                   / (2 * h) for i in range(7)], -1)
    assert np.abs(np.asarray(d_pub) - fd).max() <= 1e-7
    # with respect to the robot's parameters as well (offsets)
    d_off = jax.jacfwd(lambda o: sb.jacobian_base(robot.replace(offsets=o), q0))(robot.offsets)
    assert np.abs(np.asarray(d_off) - np.asarray(d_core)).max() <= 1e-13  # θ = q + o


def test_long_chain_uses_the_jax_core():
    n = _native.MAX_JOINTS + 1
    rng = np.random.default_rng(11)
    robot = sb.Robot.from_dh(rng.uniform(0, 0.2, n), rng.uniform(-0.2, 0.2, n), rng.choice([0.0, np.pi / 2, -np.pi / 2], n))
    q = rng.uniform(-2.0, 2.0, (30, n))
    j = np.asarray(sb.jacobian_base(robot, q))
    assert np.abs(j - jax_core(robot, q)).max() == 0.0
    pos = lambda qq: sb.fk(robot, qq)[:3, 3]
    lin = np.stack([np.asarray(jax.jacfwd(pos)(jnp.asarray(qq))) for qq in q[:3]])
    assert np.abs(j[:3, :3] - lin).max() <= 1e-12


def test_kernel_refuses_mismatched_constants():
    robot = sb.load_robot("ur5")
    cst = kin._chain_constants(robot)
    call = jax.jit(_native.jacobian_base_call)
    with pytest.raises(Exception, match="chain constants do not match"):
        jax.block_until_ready(call(jnp.zeros((4, 5)), robot.offsets, cst.a, cst.a_rz, cst.t))


def test_disabled_by_environment_gives_the_same_numbers(tmp_path):
    robot = sb.load_robot("ur10")
    q = np.random.default_rng(13).uniform(-4.0, 4.0, (500, 6))
    np.save(tmp_path / "q.npy", q)
    script = (
        "import json, sys, numpy as np, stiffbayes as sb\n"
        "from stiffbayes.kinematics import _native\n"
        f"q = np.load({str(tmp_path / 'q.npy')!r})\n"
        f"np.save({str(tmp_path / 'j.npy')!r}, np.asarray(sb.jacobian_base(sb.load_robot('ur10'), q)))\n"
        "print(json.dumps({'available': _native.available()}))\n"
    )
    env = dict(os.environ, STIFFBAYES_NATIVE="0")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).parent)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"available": False}
    j_off = np.load(tmp_path / "j.npy")
    j_on = np.asarray(sb.jacobian_base(robot, q))
    assert np.array_equal(j_off, jax_core(robot, q))
    assert np.abs(j_off - j_on).max() <= 1e-14
