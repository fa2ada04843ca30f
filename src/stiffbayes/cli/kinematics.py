"""CLI commands of the kinematics area: robots, fk, jacobian, dexterity.

``ROBOT`` is a built-in name (``stiffbayes robots``), a robot TOML file or a URDF
file. Joint values are given as ``--q "0.1,0.2,..."`` in rad (``--deg``: degrees).
Errors a user can cause are :class:`~stiffbayes.errors.StiffbayesError` and end in
one line on stderr with exit status 2 (``cli.main``).
"""

from __future__ import annotations

import json
from typing import Optional

import numpy as np
import typer

from stiffbayes.cli._common import parse_vector, print_json, to_jsonable
from stiffbayes.errors import ConfigurationError

__all__ = ["register", "resolve_robot"]


def resolve_robot(ref: str, *, tool_length: float = 0.0):
    """A Robot from a built-in name, a robot TOML path or a URDF path."""
    if ref.lower().endswith(".urdf"):
        from stiffbayes.kinematics.urdf import robot_from_urdf

        robot = robot_from_urdf(ref)
        if tool_length:
            extra = np.eye(4)
            extra[2, 3] = tool_length
            robot = robot.with_tool(extra)
        return robot
    from stiffbayes.kinematics.robots import load_robot

    return load_robot(ref, tool_length=tool_length)


def _q(robot, q: Optional[str], deg: bool) -> np.ndarray:
    if q is None:
        raise ConfigurationError(f"option --q: required ({robot.n_joints} joint values, comma separated)")
    return parse_vector(q, "--q", n=robot.n_joints, deg=deg)


def robots() -> None:
    """List the built-in robots with their joint count and source."""
    from stiffbayes.kinematics.robots import list_robots, load_robot

    for name in list_robots():
        r = load_robot(name)
        typer.echo(f"{name:10s} {r.n_joints} joints  payload {r.payload_max:g} kg  {r.source.split(';')[0][:70]}")


def _fmt_rows(m: np.ndarray) -> str:
    return "\n".join("  ".join(f"{v: .9f}" for v in row) for row in m)


def fk_cmd(
    robot: str = typer.Argument(..., help="built-in robot name, robot TOML or URDF file"),
    q: Optional[str] = typer.Option(None, "--q", help="joint values, comma separated (rad, or deg with --deg)"),
    deg: bool = typer.Option(False, "--deg", help="--q is in degrees"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    tool_length: float = typer.Option(0.0, "--tool-length", help="extra tool length along TCP z [m]"),
) -> None:
    """TCP pose in the base frame (4x4, m) at the joint values --q."""
    from stiffbayes.kinematics.chain import fk

    r = resolve_robot(robot, tool_length=tool_length)
    qq = _q(r, q, deg)
    t = np.asarray(fk(r, qq))
    if as_json:
        print_json({"robot": r.name, "q_rad": qq, "T_base_tcp": t, "position_m": t[:3, 3]})
    else:
        typer.echo(f"{r.name}: TCP pose in the base frame (m)")
        typer.echo(_fmt_rows(t))


def jacobian_cmd(
    robot: str = typer.Argument(..., help="built-in robot name, robot TOML or URDF file"),
    q: Optional[str] = typer.Option(None, "--q", help="joint values, comma separated (rad, or deg with --deg)"),
    deg: bool = typer.Option(False, "--deg", help="--q is in degrees"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    frame: str = typer.Option("base", "--frame", help="'base' (jacobian_base) or 'tool' (jacobian_tool)"),
    tool_length: float = typer.Option(0.0, "--tool-length", help="extra tool length along TCP z [m]"),
) -> None:
    """Geometric Jacobian of the TCP (6 x n): linear rows v (m/rad) over angular rows w."""
    from stiffbayes.kinematics.chain import jacobian_base, jacobian_tool
    from stiffbayes.kinematics.inverse import manipulability, singular_values

    if frame not in ("base", "tool"):
        raise ConfigurationError(f"option --frame: must be 'base' or 'tool', got {frame!r}")
    r = resolve_robot(robot, tool_length=tool_length)
    qq = _q(r, q, deg)
    j = np.asarray(jacobian_base(r, qq) if frame == "base" else jacobian_tool(r, qq))
    if as_json:
        print_json({"robot": r.name, "q_rad": qq, "frame": frame, "rows": ["vx", "vy", "vz", "wx", "wy", "wz"],
                    f"J_{frame}": j, "singular_values": np.asarray(singular_values(j)),
                    "manipulability": float(manipulability(j))})
    else:
        typer.echo(f"{r.name}: geometric Jacobian of the TCP in the {frame} frame, rows [v; w]")
        typer.echo(_fmt_rows(j))


def dexterity_cmd(
    robot: str = typer.Argument(..., help="built-in robot name, robot TOML or URDF file"),
    out: Optional[str] = typer.Option(None, "--out", help="PNG file to write"),
    json_path: Optional[str] = typer.Option(None, "--json", help="write the zones as JSON to this file"),
    joints: str = typer.Option("2,3", "--joints", help="the two scanned joints, 1-based"),
    q: Optional[str] = typer.Option(None, "--q", help="fixed joint values (default: q1 = 0, q4.. = 45 deg)"),
    deg: bool = typer.Option(False, "--deg", help="--q is in degrees"),
    n: int = typer.Option(121, "--n", help="grid points per joint"),
    threshold: Optional[float] = typer.Option(None, "--threshold", help="zone threshold on 1/k_F (default 0.8 x max)"),
    length: Optional[float] = typer.Option(None, "--length", help="normalising length L [m] (default: the reach)"),
) -> None:
    """Inverse-condition-number map of the normalised Jacobian over two joints (seed 000 §5.2.1)."""
    from stiffbayes.kinematics.dexterity import (
        atomic_write_bytes,
        dexterity_map,
        high_dexterity_zones,
        plot_dexterity_map,
    )

    if out is None:
        raise ConfigurationError("option --out: required (PNG file to write)")
    r = resolve_robot(robot)
    pair = parse_vector(joints, "--joints", n=2)
    if np.any(pair != np.round(pair)) or np.any(pair < 1) or np.any(pair > r.n_joints) or pair[0] == pair[1]:
        raise ConfigurationError(f"option --joints: two different joint numbers in 1..{r.n_joints} expected, got {joints!r}")
    fixed = None if q is None else _q(r, q, deg)
    dmap = dexterity_map(r, joint_pair=tuple(int(p) - 1 for p in pair), fixed_q=fixed, n=n, length=length)
    thr = 0.8 * float(np.max(dmap.inverse_condition)) if threshold is None else threshold
    zones = high_dexterity_zones(dmap, thr)
    png = plot_dexterity_map(dmap, zones=zones)
    payload = None
    if json_path is not None:
        payload = json.dumps(
            to_jsonable({
                "robot": r.name, "joints": [int(p) for p in pair], "fixed_q_rad": dmap.fixed_q,
                "length_m": dmap.length, "threshold": thr, "max_inverse_condition": float(np.max(dmap.inverse_condition)),
                "zones": [dict(z._asdict(), range_a_deg=np.rad2deg(z.range_a), range_b_deg=np.rad2deg(z.range_b))
                          for z in zones],
            }),
            indent=2,
        ).encode()
    atomic_write_bytes(out, png)
    if payload is not None:
        atomic_write_bytes(json_path, payload)
    typer.echo(f"{r.name}: {len(zones)} zone(s) with 1/k_F >= {thr:.3g}; wrote {out}" + (f" and {json_path}" if json_path else ""))
    for z in zones[:10]:
        (a0, a1), (b0, b1) = np.rad2deg(z.range_a), np.rad2deg(z.range_b)
        typer.echo(f"  q{int(pair[0])} {a0:8.1f} .. {a1:8.1f} deg   q{int(pair[1])} {b0:8.1f} .. {b1:8.1f} deg   peak {z.peak:.3f}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to ``app``."""
    app.command("robots")(robots)
    app.command("fk")(fk_cmd)
    app.command("jacobian")(jacobian_cmd)
    app.command("dexterity")(dexterity_cmd)
