"""`flexcell poles` (pole selection on tracked trajectories) and `flexcell plan` (kinematics utilities).

    flexcell poles detect TRAJ.csv --grid 5x5 --pitch 0.06 [--origin X,Y] [--method circling|paper]
    flexcell poles demo OUT.csv --path 3 [--seed 0]        # a generated lab-protocol demonstration
    flexcell plan fk 0 -1.57 1.57 -1.57 -1.57 0           # flange pose in the cell's world frame
    flexcell plan ik X Y Z [--rpy R,P,Y] [--tool NAME]     # nearest analytic IK solution

``detect`` prints the selected poles in visiting order as JSON (poles numbered 1..rows*cols row by
row from the grid origin). Bad files or arguments print one ``error:`` line and exit with code 2.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.console import Console

from shared.cli.errors import clean_errors

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="Pole selection (Fig. 14) on tracked tool trajectories.")
plan_app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                       help="Kinematics and motion planning utilities.")
err_console = Console(stderr=True)

_clean_errors = clean_errors


def _fail(msg: str) -> None:
    err_console.print(f"[red]error:[/red] {msg}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def parse_grid(text: str) -> tuple[int, int]:
    parts = text.lower().replace(" ", "").split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts) or min(int(p) for p in parts) < 1:
        _fail(f"--grid expects ROWSxCOLS with positive integers, e.g. 5x5, got {text!r}")
    return int(parts[0]), int(parts[1])


def parse_floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        _fail(f"{what} expects {n} comma-separated numbers, got {text!r}")
    return vals


@app.command()
@_clean_errors
def detect(
    traj: Path = typer.Argument(..., help="CSV file with a header and columns t,x,y (metres)"),  # noqa: B008
    grid: str = typer.Option("5x5", "--grid", help="ROWSxCOLS of the peg grid"),
    pitch: float = typer.Option(..., "--pitch", help="distance between neighbouring pegs [m]"),
    origin: str = typer.Option("0,0", "--origin", help="X,Y of pole 1 in the trajectory's frame [m]"),
    method: str = typer.Option("circling", "--method", help="circling (default: robust to slow passes over a "
                               "pole, pauses and tracker outliers) or paper (Fig. 14's count threshold as printed)"),
) -> None:
    """Print the poles the operator selected, in visiting order, as JSON."""
    from services.planning.poles import Grid, select_poles, select_poles_circling
    from services.planning.trajfile import read_trajectory_csv

    rows, cols = parse_grid(grid)
    ox, oy = parse_floats(origin, 2, "--origin")
    if not (math.isfinite(pitch) and pitch > 0):
        _fail(f"--pitch expects a positive distance in metres, got {pitch}")
    if method not in ("paper", "circling"):
        _fail(f"--method expects 'paper' or 'circling', got {method!r}")
    g = Grid(rows, cols, pitch, (ox, oy))
    _, xy = read_trajectory_csv(traj)
    fn = select_poles if method == "paper" else select_poles_circling
    print(json.dumps(fn(xy, g)))


@app.command()
@_clean_errors
def demo(
    out: Path = typer.Argument(..., help="CSV file to write (t,x,y)"),  # noqa: B008
    path: int = typer.Option(1, "--path", help="which of the five lab paths (1-5)"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Write a generated noisy lab-protocol demonstration (5x5 grid, pitch 0.06 m, origin 0,0)."""
    import numpy as np

    from services.planning.pole_demos import LAB_PATHS, generate_demo
    from services.planning.trajfile import write_trajectory_csv

    if not 1 <= path <= len(LAB_PATHS):
        _fail(f"--path expects 1..{len(LAB_PATHS)}, got {path}")
    d = generate_demo(LAB_PATHS[path - 1], np.random.default_rng(seed))
    write_trajectory_csv(out, d.t, d.xy)
    print(json.dumps({"file": str(out), "samples": len(d.t), "poles": list(d.sequence)}))


@plan_app.command()
@_clean_errors
def fk(q: list[float] = typer.Argument(..., help="six joint positions [rad]")) -> None:  # noqa: B008
    """Flange pose (4x4, world frame of the cell) for a joint configuration, as JSON."""
    from services.planning.kinematics import Kinematics
    from shared.cell import load_cell

    if len(q) != 6:
        _fail(f"expected 6 joint positions, got {len(q)}")
    kin = Kinematics(world_T_base=load_cell().robot_base)
    print(json.dumps({"world_T_flange": kin.fk_world(kin.check_q(q)).round(6).tolist()}))


@plan_app.command()
@_clean_errors
def ik(
    x: float, y: float, z: float,
    rpy: str = typer.Option("180,0,0", "--rpy", help="roll,pitch,yaw in degrees (fixed axes)"),
    tool: str = typer.Option("", "--tool", help="tool whose TCP is placed at the pose (default: flange)"),
    seed: str = typer.Option("", "--seed", help="six comma-separated joints to stay near (default: home)"),
) -> None:
    """Nearest analytic IK solution placing the flange (or a tool's TCP) at a world pose, as JSON."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from services.planning.ik_ur import UrAnalyticIK
    from services.planning.kinematics import Kinematics
    from shared.cell import load_cell

    cell = load_cell()
    r = parse_floats(rpy, 3, "--rpy")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", r, degrees=True).as_matrix()
    T[:3, 3] = (x, y, z)
    if tool and tool not in cell.tools:
        _fail(f"unknown tool {tool!r}: expected one of {sorted(cell.tools)}")
    tcp = cell.tools[tool].flange_T_tcp if tool else None
    q0 = np.array(parse_floats(seed, 6, "--seed")) if seed else cell.home_q
    solver = UrAnalyticIK(Kinematics(world_T_base=cell.robot_base))
    print(json.dumps({"q": solver.solve_world(T, q0, tcp).round(6).tolist()}))
