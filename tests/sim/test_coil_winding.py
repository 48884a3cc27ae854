"""Industrial winding in the sim: the nozzle circles a coil frame on the stage; the wire wraps round it."""

from __future__ import annotations

import math

import numpy as np

from drivers.sim.motion import go_linear, go_to


def _frame_on_stage(rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The M3 coil frame set on the stage and the nozzle mounted: (flange_T_tcp, frame centre, half size)."""
    w = rig.world
    size = w.cell.winding.motors["M3"].coil_size
    T = w.cell.winding.stage_pose.copy()
    T[2, 3] += size[2]
    w.set_object_pose("coil_frame_M3", T)
    w.advance(0.2)
    rig.mount("winding_nozzle")
    return w.cell.tools["winding_nozzle"].flange_T_tcp, w.object_pose("coil_frame_M3")[:3, 3], size


def test_nozzle_winds_wire_round_a_coil_frame_on_the_stage(rig) -> None:
    w = rig.world
    tcp, c, size = _frame_on_stage(rig)
    half = size[2]
    z = c[2] + 0.3 * half  # below the frame's top: the wire catches on it
    r = 0.04

    def flange(a: float, dz: float = 0.0) -> np.ndarray:
        tip = np.eye(4)
        tip[:3, :3] = np.diag([1.0, -1.0, -1.0])
        tip[:3, 3] = [c[0] + r * math.cos(a), c[1] + r * math.sin(a), z + dz]
        return tip @ np.linalg.inv(tcp)

    go_to(w, rig.arm, flange(0.0, 0.06), 2.5, kin=rig.kin)
    go_linear(w, rig.arm, flange(0.0), 1.0, kin=rig.kin)
    w.wire_clamp(np.array([c[0] + 0.06, c[1], z]))  # the free end is clamped beside the frame
    q = rig.arm.read_state().q
    ts, qs = [], []
    n = 48
    for i in range(1, n + 1):
        q = rig.kin.ik(flange(2 * 2 * math.pi * i / n), q)
        qs.append(q)
        ts.append(8.0 * i / n)
    rig.arm.move_joints(ts, qs)
    states = []
    for _ in range(80):
        w.advance(0.1)
        states.append(rig.tension.read().state)
    wraps = dict(w.wire.status().wraps)
    assert "coil_frame_M3" in wraps, wraps
    # the wire from the clamp (beside the frame, at angle 0) only catches the frame once the nozzle is
    # round the far side (~half a turn), so two nozzle turns wind about one and a half wire turns
    assert 1.35 < abs(wraps["coil_frame_M3"]) < 1.75, wraps
    assert w.wire.max_tension < w.cell.wire.breaking_load_n and not w.wire.broken
    assert states[-20:].count("in_range") >= 10, states[-20:]  # winding keeps the wire in its range


def _rectangle_turns(c: np.ndarray, a: float, b: float, z0: float, pitch: float, turns: int, n: int = 48) -> np.ndarray:
    """Nozzle tip points going ``turns`` times round an a x b (half extents) rectangle centred on ``c``,
    rising ``pitch`` per turn (the industrial path hugs the core like planning.coil_layout's)."""
    pts = []
    for i in range(turns * n + 1):
        u = (i % n) / n * 4.0  # perimeter parameter: 0..4, one side per unit
        side, f = int(u), u - int(u)
        x, y = [(a, -b + 2 * b * f), (a - 2 * a * f, b), (-a, b - 2 * b * f), (-a + 2 * a * f, -b)][side]
        pts.append([c[0] + x, c[1] + y, z0 + pitch * i / n])
    return np.array(pts)


def test_nozzle_close_round_the_core_tensions_the_wire_and_leaves_the_frame_in_place(rig) -> None:
    """The industrial path runs ~1 mm from the core: the nozzle must not shove the frame off the stage
    (it runs in the winding window), and wrapping round the core pays wire off the braked spool."""
    w = rig.world
    stage = w.cell.winding.stage_pose
    tcp, c, (hx, hy, hz) = _frame_on_stage(rig)
    pts = _rectangle_turns(c, hx + 0.001, hy + 0.001, stage[2, 3] + 0.006, 0.001, 4)

    def flange(x: np.ndarray) -> np.ndarray:
        tip = np.eye(4)
        tip[:3, :3] = np.diag([1.0, -1.0, -1.0])
        tip[:3, 3] = x
        return tip @ np.linalg.inv(tcp)

    go_to(w, rig.arm, flange(pts[0] + [0.0, 0.0, 0.06]), 6.0, kin=rig.kin)
    go_to(w, rig.arm, flange(pts[0]), 1.5, kin=rig.kin)
    assert np.linalg.norm(w.nozzle_tip() - pts[0]) < 0.002, "the nozzle reaches the core's side"
    w.wire_clamp()
    seg = np.r_[0.0, np.linalg.norm(np.diff(pts, axis=0), axis=1)]
    t = np.cumsum(seg) / 0.06 + 0.05
    q = rig.arm.read_state().q
    qs = []
    for x in pts[1:]:
        q = rig.kin.ik(flange(x), q)
        qs.append(q)
    assert np.max(np.abs(np.diff(qs, axis=0))) < 0.01, "one IK branch along the path"
    rig.arm.move_joints(list(t[1:]), qs)
    tensions = []
    for _ in range(int(t[-1] / 0.05)):
        w.advance(0.05)
        tensions.append(w.wire.tension)
    moved = np.linalg.norm(w.object_pose("coil_frame_M3")[:3, 3] - (stage[:3, 3] + [0.0, 0.0, hz]))  # where it was set
    assert moved < 0.001, f"the frame was pushed {moved * 1000:.1f} mm"
    wraps = dict(w.wire.status().wraps)
    assert 3.0 < abs(wraps.get("coil_frame_M3", 0.0)) < 4.2, wraps
    lo = w.cell.wire.default_range_n[0]
    late = np.array(tensions[len(tensions) // 4:])
    assert np.mean(late >= lo) > 0.9, f"the wire stayed slack: mean {late.mean():.2f} N"
    assert w.wire.max_tension < w.cell.wire.breaking_load_n
