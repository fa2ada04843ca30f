"""CLI commands of the data area: ``stiffbayes simulate``.

``stiffbayes simulate ROBOT --stiffness k1,...,kn [options] --out data.csv`` runs a
simulated campaign on :class:`stiffbayes.hardware.sim.SimulatedRobot` (the exact
elastostatic model with the links' weight, seeded sensor noise) and writes the
measurement table ``data.csv`` (or ``.parquet``) and its sidecar ``data.toml``
atomically (:func:`stiffbayes.data.table.write_table`).

Load syntax (``--load``, repeatable; every pose is measured under every load)::

    thesis                       the thesis's 1.904 kg on a 0.5 m cantilever along tool x (default)
    mass:M@x,y,z                 a mass of M kg hanging at (x, y, z) m in the tool frame
    mass:M                       ... at the TCP
    pull:F@dx,dy,dz              a pull of F N along the base-frame direction (dx, dy, dz), at the TCP
    pull:F@dx,dy,dz@x,y,z        ... attached at (x, y, z) m in the tool frame

e.g. ``--load mass:1.904@0.5,0,0 --load pull:50@1,0,0``. A hanging mass has no
moment about a vertical joint axis (UR5 joint 1): add a horizontal pull to identify it.

A real robot is not an ideal spring (:mod:`stiffbayes.hardware.sim_effects`):
``--realistic`` switches on every non-ideal effect at its documented realistic size,
``--effects hd,hysteresis,links,fixture,loads,drift,outliers`` a subset of them, and
``--simulation FILE.toml`` sets effects by value (the effect keys of a campaign's
``[simulation]`` table, e.g. ``[simulation.harmonic_drive] k1 = [...]``), over the others.

Bad input ends in one line on stderr, exit status 2, and nothing is written.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import numpy as np
import typer

from stiffbayes.cli._common import OneLineCommand, parse_vector
from stiffbayes.errors import ConfigurationError

__all__ = ["register", "parse_load", "SENSOR_CHOICES"]

SENSOR_CHOICES = ("point", "pose", "wire", "dial", "encoders")
_SENSOR_NAMES = {"point": "tracker", "pose": "pose", "wire": "wire", "dial": "dial", "encoders": "encoders"}


def parse_load(spec: str):
    """Parse one ``--load`` value (module docstring) into a load case."""
    from stiffbayes.mechanics.loads import THESIS_LOAD, ForcePull, HangingMass

    text = spec.strip()
    if text == "thesis":
        return THESIS_LOAD
    kind, _, rest = text.partition(":")
    parts = rest.split("@") if rest else []
    opt = f"--load {spec!r}"
    try:
        if kind == "mass" and len(parts) in (1, 2):
            mass = float(parts[0])
            offset = parse_vector(parts[1], opt, n=3) if len(parts) == 2 else np.zeros(3)
            return HangingMass(mass, offset)
        if kind == "pull" and len(parts) in (2, 3):
            force = float(parts[0])
            direction = parse_vector(parts[1], opt, n=3)
            offset = parse_vector(parts[2], opt, n=3) if len(parts) == 3 else np.zeros(3)
            return ForcePull(force, direction, offset)
    except ValueError:
        raise ConfigurationError(f"option {opt}: cannot parse the magnitude as a number") from None
    except ConfigurationError as exc:
        raise ConfigurationError(f"option {opt}: {str(exc).split(': ', 1)[-1]}") from None
    raise ConfigurationError(
        f"option {opt}: expected 'thesis', 'mass:M[@x,y,z]' or 'pull:F@dx,dy,dz[@x,y,z]'"
    )


def _number(text: str, name: str, *, positive=False, integer=False):
    try:
        v = int(text) if integer else float(text)
    except ValueError:
        raise ConfigurationError(f"option {name}: expected {'an integer' if integer else 'a number'}, got {text!r}") from None
    if not integer and not np.isfinite(v):
        raise ConfigurationError(f"option {name}: must be finite, got {text!r}")
    if positive and v <= 0:
        raise ConfigurationError(f"option {name}: must be > 0, got {text!r}")
    if not positive and v < 0:
        raise ConfigurationError(f"option {name}: must be >= 0, got {text!r}")
    return v


#: ``--effects`` names -> the effect keys of the realistic set they switch on
EFFECT_CHOICES = {"hd": ("harmonic_drive",), "hysteresis": ("hysteresis",), "links": ("links",), "fixture": ("fixture",),
                  "loads": ("load_error_sd", "pull_bias"), "drift": ("drift_per_s",), "outliers": ("outlier_rate", "outlier_sd")}


def _effects(rob, k, realistic: bool, names, path):
    """The simulator's effects from ``--realistic``, ``--effects`` and ``--simulation``."""
    from stiffbayes._io import read_toml
    from stiffbayes.hardware.sim_effects import EFFECT_KEYS, effects_from_dict, merge_effects, realistic_effects

    real = realistic_effects(rob, k) if realistic or names else {}
    fx = dict(real) if realistic else {}
    for nm in [x.strip() for x in (names or "").split(",") if x.strip()]:
        if nm not in EFFECT_CHOICES:
            raise ConfigurationError(f"option --effects: unknown effect {nm!r} (known: {', '.join(EFFECT_CHOICES)})")
        fx.update({key: real[key] for key in EFFECT_CHOICES[nm]})
    if path is not None:
        p, doc = read_toml(path, "simulation effects")
        table = doc.get("simulation", doc)
        if not isinstance(table, dict):
            raise ConfigurationError(f"{p}: [simulation] must be a table")
        extra = sorted(set(table) - set(EFFECT_KEYS))
        if extra:
            raise ConfigurationError(f"{p} [simulation]: unknown effect key {extra[0]!r} (known: {', '.join(EFFECT_KEYS)})")
        fx = merge_effects(fx, effects_from_dict(table, rob, k, f"{p} [simulation]"))
    return fx


def _sensor(kind, robot, sigma, offset, anchor, axis, design_sensor):
    from stiffbayes.mechanics import sensors as s

    off = np.zeros(3) if offset is None else parse_vector(offset, "--offset", n=3)
    if kind == "point":
        return s.PointTracker(np.array([0.1, 0.0, 0.0]) if offset is None else off, sigma)
    if kind == "pose":
        return s.PoseTracker(off, sigma)
    if kind == "wire":
        if anchor is not None:
            a = parse_vector(anchor, "--anchor", n=3)
        elif design_sensor is not None:
            a = np.asarray(design_sensor.anchor_base)
        else:
            a = np.array([0.6, 0.6, 0.0])
        return s.WirePotentiometer(a, off, sigma)
    if kind == "dial":
        ax = np.array([0.0, 0.0, 1.0]) if axis is None else parse_vector(axis, "--axis", n=3)
        if np.linalg.norm(ax) < 1e-12:
            raise ConfigurationError("option --axis: must not be a zero vector")
        return s.DialGauge(ax, off, sigma)
    return s.JointEncoders(robot.n_joints, sigma)


def simulate(
    robot: str = typer.Argument(..., help="Built-in robot name (stiffbayes robots) or a robot TOML file."),
    stiffness: str = typer.Option(..., "--stiffness", help="True joint stiffness k1,...,kn [Nm/rad] (hidden from the estimator)."),
    sensor: Optional[str] = typer.Option(None, "--sensor", help="point | pose | wire | dial | encoders (default: point; wire for --design thesis)."),
    sigma: str = typer.Option("1e-5", "--sigma", help="σ of one differential reading, SI (m or rad)."),
    offset: Optional[str] = typer.Option(None, "--offset", help="Tracked point / wire or gauge contact x,y,z [m, tool frame]."),
    anchor: Optional[str] = typer.Option(None, "--anchor", help="Wire anchor x,y,z [m, base frame]."),
    axis: Optional[str] = typer.Option(None, "--axis", help="Dial-gauge axis x,y,z (base frame)."),
    load: Optional[List[str]] = typer.Option(None, "--load", help="Load case, repeatable: thesis | mass:M[@x,y,z] | pull:F@dx,dy,dz[@x,y,z]."),
    design: str = typer.Option("random", "--design", help="random (uniform poses inside the safety envelope) | thesis (seed 000 §5.2)."),
    zone: str = typer.Option("inside", "--zone", help="thesis design: inside | outside the dexterity zones."),
    n: str = typer.Option("12", "--n", help="Number of poses."),
    seed: str = typer.Option("0", "--seed", help="Seed of the poses and of the sensor noise."),
    gravity: bool = typer.Option(True, "--gravity/--no-gravity", help="Include the links' weight in the physics."),
    out: str = typer.Option("data.csv", "--out", help="Output table (.csv or .parquet); the sidecar .toml goes beside it."),
    realistic: bool = typer.Option(False, "--realistic", help="Every non-ideal effect at its realistic size (harmonic drives, "
                                   "lost motion, compliant links, fixture and load errors, drift, outliers)."),
    effects: Optional[str] = typer.Option(None, "--effects", help="Some realistic effects: a comma list of "
                                          "hd,hysteresis,links,fixture,loads,drift,outliers."),
    simulation: Optional[str] = typer.Option(None, "--simulation", help="A TOML file whose [simulation] effect keys set effects by value."),
) -> None:
    """Simulate a stiffness campaign and write data.csv + data.toml (atomically)."""
    from stiffbayes.data.table import make_dataset, write_table
    from stiffbayes.design.protocols import random_design, thesis_design
    from stiffbayes.hardware.envelope import default_envelope
    from stiffbayes.hardware.sim import SimulatedRobot
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import wrench_base
    from stiffbayes.mechanics.sensors import differential

    rob = load_robot(robot)
    k = parse_vector(stiffness, "--stiffness", n=rob.n_joints)
    if np.any(k <= 0):
        raise ConfigurationError("option --stiffness: every joint stiffness must be > 0")
    sig = _number(sigma, "--sigma")
    n_poses = int(_number(n, "--n", positive=True, integer=True))
    seed_v = int(_number(seed, "--seed", integer=True))
    if design not in ("random", "thesis"):
        raise ConfigurationError(f"option --design: must be 'random' or 'thesis', got {design!r}")
    if zone not in ("inside", "outside"):
        raise ConfigurationError(f"option --zone: must be 'inside' or 'outside', got {zone!r}")
    kind = sensor if sensor is not None else ("wire" if design == "thesis" else "point")
    if kind not in SENSOR_CHOICES:
        raise ConfigurationError(f"option --sensor: must be one of {' | '.join(SENSOR_CHOICES)}, got {kind!r}")
    loads = [parse_load(spec) for spec in (load or ["thesis"])]
    out_path = Path(out)
    if out_path.suffix.lower() not in (".csv", ".parquet", ".pq"):
        raise ConfigurationError(f"option --out: must end in .csv or .parquet, got {out!r}")
    if not out_path.parent.exists():
        raise ConfigurationError(f"option --out: folder {out_path.parent} does not exist")
    design_sensor = None
    if design == "thesis":
        d = thesis_design(rob, n_poses, zone=zone, seed=seed_v, sigma=sig)
        q_design, design_sensor = d.q, d.sensor
    else:
        q_design = random_design(rob, n_poses, seed=seed_v, envelope=default_envelope(rob))
    sensor_model = _sensor(kind, rob, sig, offset, anchor, axis, design_sensor)
    name = _SENSOR_NAMES[kind]

    fx = _effects(rob, k, realistic, effects, simulation)
    sim = SimulatedRobot(rob, k, seed=seed_v, gravity=gravity, effects=fx or None)
    backend = sim.sensor(sensor_model, sigma=sig, name=name)
    q_rows, w_rows, values = [], [], []
    for q in q_design:  # one experiment per pose and load, as on a real rig
        for ld in loads:
            unloaded, loaded = sim.measure(q, ld, backend)
            q_act = sim.actual_q()
            q_rows.append(q_act)
            w_rows.append(np.asarray(wrench_base(rob, ld, q_act)))
            values.append(np.asarray(differential(sensor_model, unloaded, loaded)))
    labels = {}
    for i, ld in enumerate(loads):
        labels[f"load{i + 1}"] = ld
    ds = make_dataset(
        robot,
        {name: sensor_model},
        np.array(q_rows),
        np.array(w_rows),
        {name: np.array(values)},
        loads=labels,
    )
    table, side = write_table(ds, out_path)
    typer.echo(f"wrote {table} ({len(ds.frame)} readings, {len(q_rows)} experiments) and {side}"
               + (f"; simulated effects: {', '.join(sorted(fx))}" if fx else ""))


def register(app: typer.Typer) -> None:
    """Add this area's commands to ``app``."""
    app.command("simulate", cls=OneLineCommand)(simulate)
