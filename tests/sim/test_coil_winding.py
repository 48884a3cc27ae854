"""Industrial winding in the sim: the nozzle circles a coil frame on the stage; the wire wraps round it."""

from __future__ import annotations

import math

import numpy as np

from drivers.sim.motion import go_linear, go_to


def test_nozzle_winds_wire_round_a_coil_frame_on_the_stage(rig) -> None:  # noqa: ANN001
    w = rig.world
    stage = w.cell.winding.stage_pose
    half = w.cell.winding.motors["M3"].coil_size[2]
    T = stage.copy()
    T[2, 3] += half
    w.set_object_pose("coil_frame_M3", T)
    w.advance(0.2)
    rig.mount("winding_nozzle")
    tcp = w.cell.tools["winding_nozzle"].flange_T_tcp
    c = w.object_pose("coil_frame_M3")[:3, 3]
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
