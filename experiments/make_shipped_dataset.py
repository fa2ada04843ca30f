"""Generate the shipped, *simulated* thesis-like measurement table.

Writes ``src/stiffbayes/data/examples/thesis_like.{csv,toml,json}`` (or ``--out DIR``):

- robot: UR5 (``load_robot("ur5")``), exact elastostatic simulator with the links'
  weight (:class:`stiffbayes.hardware.sim.SimulatedRobot`), hidden true stiffness
  ``K_TRUE`` (recorded in the ``.json`` provenance, never in the table);
- sensor: a wire potentiometer (seed 000 §4.1.2) anchored on the table, its wire
  attached at the cantilever tip (0.5 m along tool x, so that joint 6 is seen),
  σ = 2e-5 m per differential reading (stated in the sidecar);
- part 1, the thesis protocol (seed 000 §5.2-5.3): 24 poses inside the dexterity zones,
  in 4 blocks of 6 similar configurations (the developed method's eq. 121 variant),
  θ1 = 0, wrist at 45°, the 1.904 kg mass on the 0.5 m cantilever;
- part 2: 16 random poses inside the default safety envelope, each under the same mass
  and under a 40 N horizontal pull at the cantilever tip (a hanging mass puts no
  torque on the vertical joint 1).

Run: ``.venv/bin/python experiments/make_shipped_dataset.py`` (deterministic).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

import stiffbayes as sb
from stiffbayes.data import table as data
from stiffbayes.design import protocols
from stiffbayes.hardware.envelope import default_envelope
from stiffbayes.hardware.sim import SimulatedRobot
from stiffbayes.mechanics import loads, sensors

K_TRUE = [1.3e5, 9.0e4, 6.0e4, 1.6e4, 1.2e4, 1.0e4]
SIGMA = 2.0e-5
SEED = 2024
TIP = (0.5, 0.0, 0.0)
OUT = Path(__file__).resolve().parents[1] / "src" / "stiffbayes" / "data" / "examples"


def build():
    robot = sb.load_robot("ur5")
    thesis = protocols.thesis_design(robot, 24, zone="inside", seed=SEED, sigma=SIGMA, similar=6)
    wire = sensors.WirePotentiometer(np.asarray(thesis.sensor.anchor_base), TIP, SIGMA)
    mass = loads.THESIS_LOAD
    pull = loads.ForcePull(40.0, (1.0, 0.0, 0.0), TIP, label="40 N horizontal pull at the cantilever tip")
    q_rand = protocols.random_design(robot, 16, seed=SEED + 1, envelope=default_envelope(robot))
    plan = [(q, mass) for q in thesis.q] + [(q, ld) for q in q_rand for ld in (mass, pull)]
    sim = SimulatedRobot(robot, np.asarray(K_TRUE), seed=SEED)
    backend = sim.sensor(wire)
    qs, ws, vals = [], [], []
    for q, ld in plan:  # one experiment per pose and load, as on a rig
        unloaded, loaded = sim.measure(q, ld, backend)
        q_act = sim.actual_q()
        qs.append(q_act)
        ws.append(np.asarray(loads.wrench_base(robot, ld, q_act)))
        vals.append(np.asarray(sensors.differential(wire, unloaded, loaded)))
    ds = data.make_dataset(
        robot,
        {"wire": wire},
        np.array(qs),
        np.array(ws),
        {"wire": np.array(vals)},
        loads={"thesis_mass": mass, "pull": pull},
    )
    info = {
        "name": "thesis_like",
        "simulated": True,
        "description": "SIMULATED thesis-like campaign (not a real robot): UR5, wire potentiometer to the tip of a 0.5 m "
        "cantilever, 1.904 kg mass at 24 poses of the thesis's dexterity zones (4 blocks of 6 similar poses) "
        "and at 16 random poses, plus a 40 N horizontal pull at the same 16 poses.",
        "generator": "experiments/make_shipped_dataset.py",
        "simulator": "stiffbayes.hardware.sim.SimulatedRobot (exact equilibrium with gravity)",
        "seed": SEED,
        "k_true_Nm_per_rad": K_TRUE,
        "sigma_true_m": SIGMA,
        "n_experiments": len(plan),
        "n_readings": int(len(ds.frame)),
    }
    return ds, info


def main(out: Path = OUT) -> int:
    ds, info = build()
    out.mkdir(parents=True, exist_ok=True)
    table, side = data.write_table(ds, out / "thesis_like.csv")
    (out / "thesis_like.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"wrote {table}, {side} and {out / 'thesis_like.json'} ({info['n_readings']} readings)")
    return 0


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=OUT, help=f"output folder (default: {OUT})")
    sys.exit(main(ap.parse_args().out))
