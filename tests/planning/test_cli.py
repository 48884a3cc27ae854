"""`flexcell poles detect` and `flexcell plan` through typer's CliRunner (and the lead's registration)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from services.planning.cli import app, plan_app
from services.planning.pole_demos import LAB_PATHS, generate_demo
from services.planning.trajfile import write_trajectory_csv

runner = CliRunner()


@pytest.fixture
def demo_csv(tmp_path):
    d = generate_demo(LAB_PATHS[1], np.random.default_rng(5))
    p = tmp_path / "traj.csv"
    write_trajectory_csv(p, d.t, d.xy)
    return p, list(d.sequence)


def test_detect_prints_poles_as_json(demo_csv):
    path, seq = demo_csv
    r = runner.invoke(app, ["detect", str(path), "--grid", "5x5", "--pitch", "0.06"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout) == seq
    r = runner.invoke(app, ["detect", str(path), "--grid", "5x5", "--pitch", "0.06", "--method", "circling"])
    assert json.loads(r.stdout) == seq


def test_detect_with_origin(tmp_path, demo_csv):
    path, seq = demo_csv
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    shifted = tmp_path / "shifted.csv"
    write_trajectory_csv(shifted, data[:, 0], data[:, 1:] + [0.5, -0.52])
    r = runner.invoke(app, ["detect", str(shifted), "--grid", "5x5", "--pitch", "0.06", "--origin", "0.5,-0.52"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout) == seq


@pytest.mark.parametrize("content, message", [
    ("", "empty"),
    ("t,x\n0,1\n", "missing column(s) y"),
    ("t,x,y\n", "no samples"),
    ("t,x,y\n0,0.1,nan\n", "finite"),
    ("t,x,y\n0,0.1,abc\n", "expected numbers"),
    ("t,x,y\n1,0,0\n0,0,0\n", "backwards"),
])
def test_bad_files(tmp_path, content, message):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    r = runner.invoke(app, ["detect", str(p), "--grid", "5x5", "--pitch", "0.06"])
    assert r.exit_code == 2
    assert message in r.output
    assert "Traceback" not in r.output


@pytest.mark.parametrize("args, message", [
    (["--grid", "5y5", "--pitch", "0.06"], "ROWSxCOLS"),
    (["--grid", "0x5", "--pitch", "0.06"], "ROWSxCOLS"),
    (["--grid", "5x5", "--pitch", "-1"], "--pitch"),
    (["--grid", "5x5", "--pitch", "0.06", "--origin", "1"], "--origin"),
    (["--grid", "5x5", "--pitch", "0.06", "--method", "magic"], "--method"),
])
def test_bad_arguments(demo_csv, args, message):
    r = runner.invoke(app, ["detect", str(demo_csv[0]), *args])
    assert r.exit_code == 2
    assert message in r.output and "Traceback" not in r.output


def test_missing_file(tmp_path):
    r = runner.invoke(app, ["detect", str(tmp_path / "nope.csv"), "--pitch", "0.06"])
    assert r.exit_code == 2 and "no such file" in r.output


def test_registered_under_flexcell_poles(demo_csv):
    from shared.cli.registry import subcommands

    assert subcommands()["poles"].target == "services.planning.cli:app"
    assert subcommands()["plan"].target == "services.planning.cli:plan_app"


def test_plan_fk_ik_roundtrip():
    q = [0.1, -1.4, 1.6, -1.8, -1.57, 0.3]
    r = runner.invoke(plan_app, ["fk", "--", *map(str, q)])
    assert r.exit_code == 0, r.output
    T = np.array(json.loads(r.stdout)["world_T_flange"])
    from scipy.spatial.transform import Rotation

    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    r = runner.invoke(plan_app, ["ik", *map(str, T[:3, 3]), "--rpy", ",".join(map(str, rpy)), "--seed", ",".join(map(str, q))])
    assert r.exit_code == 0, r.output
    assert np.allclose(json.loads(r.stdout)["q"], q, atol=1e-4)
    r = runner.invoke(plan_app, ["ik", "3", "0", "1"])
    assert r.exit_code == 2 and "reach" in r.output


def test_detect_defaults_to_circling_and_method_paper_keeps_the_printed_algorithm(tmp_path):
    """A held-out demonstration (seed 1, the 25th) where the tool passes slowly over pole 13: Fig. 14's count
    threshold takes it for a wound pole, the circling selection does not; the CLI's default is circling."""
    from services.planning.pole_demos import LAB_GRID, lab_protocol
    from services.planning.poles import select_poles, select_poles_circling

    d = lab_protocol(25, seed=1)[24]
    paper, circling = select_poles(d.xy, LAB_GRID), select_poles_circling(d.xy, LAB_GRID)
    assert tuple(circling) == d.sequence and paper != circling, "the demo must tell the two apart"
    p = tmp_path / "held_out.csv"
    write_trajectory_csv(p, d.t, d.xy)
    default = runner.invoke(app, ["detect", str(p), "--grid", "5x5", "--pitch", "0.06"])
    assert default.exit_code == 0, default.output
    assert json.loads(default.stdout) == circling
    printed = runner.invoke(app, ["detect", str(p), "--grid", "5x5", "--pitch", "0.06", "--method", "paper"])
    assert json.loads(printed.stdout) == paper
