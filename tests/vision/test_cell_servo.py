"""PBVS in the simulated cell, end to end over real processes (router, drivers node with the MuJoCo cell,
planning, vision): the eye-in-hand pair on the flange is trained on the door at a known arm pose (Sec. 3.2.2
training phase), the door is displaced by a few cm and degrees, servo_to_object moves the arm through
planning/move_camera until the residual is within 1 mm / 0.2 deg, and the TRUE camera-to-door pose (sim
ground truth + the arm's kinematics) must then be within 1 mm / 0.2 deg of the trained one."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from drivers.api import GetGroundTruthRequest, GroundTruthReply, SetArmQRequest, SetObjectPoseRequest
from services.planning.ik_ur import UrAnalyticIK
from services.planning.kinematics import Kinematics
from services.vision import api, se3
from services.vision.stereo_model import roi_of_points
from shared import testing_bus
from shared.bus import Bus
from shared.cell import load_cell, make_pose
from shared.errors import NotFound, ValidationFailed
from shared.messages import Ack, ArmState, keys
from shared.settings import load_deployment

CELL = "servocell"
DEVICES = {"arm": "sim://ur10", "camera_hand_left": "sim://camera/hand_left",
           "camera_hand_right": "sim://camera/hand_right"}
PROCESSES = [
    {"name": "sim", "kind": "drivers", "devices": list(DEVICES), "seed": 2, "camera_fps": 10,
     "safety_timeout_s": 0.0},  # vision's safety monitor is off: its stream is no heartbeat
    {"name": "planning", "kind": "planning"},
    # no depth camera here: the safety monitor is off ("depth" names no camera) and never stops the arm
    {"name": "vision", "kind": "vision", "depth": "off", "safety_hz": 0.2,
     "servo_stereo": ["hand_left", "hand_right"], "servo_move_rpc": "planning/move_camera"},
]
# object -> (camera height over it at training [m], displacements (dx, dy, yaw_deg, tilt_deg) from where it
# was trained; the module is a free body on its tray: no tilt)
OBJECTS = {"door": (0.45, [(0.025, -0.02, 4.0, 1.0), (-0.03, 0.015, -5.0, -1.5)]),
           "module": (0.30, [(0.02, 0.015, -6.0, 0.0), (-0.015, -0.02, 7.0, 0.0)])}


def _mat(v: list[float]) -> np.ndarray:
    return np.asarray(v, dtype=float).reshape(4, 4)


def _train_and_servo(call, truth, states, kin, mount, cell, name, height, displacements) -> list[tuple]:
    """Training phase at a known arm pose (the hand pair ``height`` over the object, looking down), then
    for each displacement: move the object, servo back, compare the TRUE camera-object pose."""

    def camera_T_obj() -> np.ndarray:
        time.sleep(0.3)
        q = np.asarray(states[-1].q)
        return np.linalg.inv(kin.fk_world(q) @ mount) @ truth()[name]

    obj0 = truth()[name]
    F = make_pose(obj0[:3, 3] + [0.0, 0.11, height], [180.0, 0.0, 0.0])
    q_train = UrAnalyticIK(kin).solve_world(F, np.asarray(states[-1].q), np.eye(4))
    call("sim", "set_arm_q", SetArmQRequest(q=q_train.tolist()), Ack)
    assert testing_bus.wait_until(lambda: np.abs(np.asarray(states[-1].q) - q_train).max() < 1e-4, 10)
    posed = cell.cameras["hand_left"].posed(kin.fk_world(q_train))
    hx, hy, _ = cell.door.door_size if name == "door" else cell.door.module_size
    corners = np.array([(obj0 @ [sx * hx, sy * hy, 0.0, 1.0])[:3] for sx in (-1, 1) for sy in (-1, 1)])
    roi = roi_of_points(posed, corners, margin_px=10)
    model = f"{name}.hand"
    tr = call("vision", "train_object", api.TrainObjectRequest(name=model, roi=list(roi)), api.TrainObjectReply,
              timeout=120)
    assert tr.n_points > 50, tr
    trained = camera_T_obj()
    rows = []
    for dx, dy, yaw, tilt in displacements:
        d = make_pose([dx, dy, 0.0], [tilt, -tilt / 2, yaw])
        moved = obj0.copy()
        moved[:3, 3] += d[:3, 3]
        moved[:3, :3] = d[:3, :3] @ obj0[:3, :3]
        call("sim", "set_object_pose", SetObjectPoseRequest(name=name, pose=moved.reshape(16).tolist()), Ack)
        before = se3.pose_error(camera_T_obj(), trained)
        t0 = time.monotonic()
        rep = call("vision", "servo_to_object", api.ServoToObjectRequest(name=model), api.ServoToObjectReply,
                   timeout=300)
        after_m, after_deg = se3.pose_error(camera_T_obj(), trained)
        rows.append((name, before, rep.iterations, rep.residuals_mm, after_m * 1e3, after_deg, time.monotonic() - t0))
        assert rep.converged
        assert after_m < 1e-3 and after_deg < 0.2, (name, after_m, after_deg, rep)
    return rows


@pytest.mark.slow
def test_servo_to_door_and_module_with_the_hand_pair(tmp_path: Path) -> None:
    cell = load_cell()
    kin = Kinematics(world_T_base=cell.robot_base)
    mount = cell.cameras["hand_left"].flange_T_camera
    port = testing_bus.free_port()
    path = testing_bus.write_deployment(tmp_path / "deploy.toml", port, PROCESSES, cell=CELL, devices=DEVICES,
                            data_dir=tmp_path / "data")
    with testing_bus.router_process(port):
        dep = load_deployment(path)
        procs = [testing_bus.start_process(path, p["name"], env={"OMP_NUM_THREADS": "1"}) for p in PROCESSES]
        try:
            with Bus.open(dep.zenoh, cell=CELL, process="tester", alive=False) as bus:
                states: list[ArmState] = []
                bus.subscribe(keys.arm_state(CELL), ArmState, lambda m: (states.append(m), states[:-50].clear()))
                assert testing_bus.wait_until(lambda: len(states) > 5, 90, 0.2), "no arm state from the sim"

                def call(service: str, method: str, req, reply, timeout: float = 30.0):
                    return bus.call(keys.rpc(CELL, service, method), req, reply, timeout=timeout)

                def truth() -> dict[str, np.ndarray]:
                    return {k: _mat(v) for k, v in call("sim", "get_ground_truth", GetGroundTruthRequest(),
                                                          GroundTruthReply).poses.items()}

                # the planning process serves move_camera; a fixed camera cannot be moved
                def planning_up() -> bool:
                    try:
                        call("planning", "move_camera", api.MoveCameraRequest(camera="left", c_T_target=np.eye(4)
                                                                              .reshape(16).tolist()), Ack, timeout=2.0)
                    except ValidationFailed:
                        return True
                    except Exception:  # noqa: BLE001 - not up yet
                        return False
                    return False

                def vision_up() -> bool:
                    try:
                        call("vision", "locate_object", api.LocateObjectRequest(name="nothing"), api.LocateObjectReply,
                             timeout=2.0)
                    except NotFound:  # up: no such model
                        return True
                    except Exception:  # noqa: BLE001 - not up yet
                        return False
                    return False

                assert testing_bus.wait_until(planning_up, 90, 0.5), "planning did not come up (or moved a fixed camera)"
                assert testing_bus.wait_until(vision_up, 90, 0.5), "vision did not come up"

                report = []
                for name, (height, displacements) in OBJECTS.items():
                    report += _train_and_servo(call, truth, states, kin, mount, cell, name, height, displacements)
                print("\nPBVS in the cell (object: displacement -> iterations, measured residuals mm, true error, time):")
                for row in report:
                    print(f"  {row[0]}: {row[1][0] * 1e3:.1f} mm / {row[1][1]:.2f} deg -> {row[2]} it, "
                          f"{[round(r, 2) for r in row[3]]}, true {row[4]:.3f} mm / {row[5]:.3f} deg, {row[6]:.1f} s")
        finally:
            for p in reversed(procs):
                testing_bus.stop_process(p, timeout=8.0)
