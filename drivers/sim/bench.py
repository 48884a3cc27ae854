"""``flexcell bench sim``: real-time factor of the simulated cell and offscreen render times.

Figures (BLAS threads pinned to 1 by the CLI):

* ``realtime_factor_physics`` -- simulated seconds per wall second of the World stepping flat out with the
  arm servo active (a joint trajectory running), no rendering, no bus.
* ``realtime_factor_all_devices`` -- the same World inside the driver node with every device streaming
  to a subscriber over a real zenoh router on loopback: ArmState at 500 Hz, Wrench and TensionReading at
  100 Hz, ToolChangerState at 20 Hz and three cameras (left/right RGB, depth camera RGB + depth) at
  15 fps, 640x480. The runner is paced at real time, so the figure is the simulated seconds per wall
  second it achieved (1.0 = kept up); ``notes.by_camera_fps`` has the stream rates the subscriber saw,
  ``notes.max_camera_fps_keeping_rt`` the highest camera rate tried at which the sim kept >= 0.98 and every
  stream >= 90 % of its rate, ``notes.rtf_flat_out`` how fast the node runs unpaced with every stream on.
* ``render_rgb_ms`` / ``render_depth_ms`` -- median time of one 640x480 frame (left camera RGB, depth
  camera depth); the anchor is MuJoCo's renderer with its default shadows on, on the same scene.
  ``notes.rgb_and_depth_one_pass_ms``: both images of the depth camera from one pass
  (``World.render_rgbd``, what the node streams). Wall-clock figures: the load average is noted, since
  other processes on a 2-core machine inflate them.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

from shared.benchmark import Figure


def _physics_rtf(seconds: float) -> float:
    from drivers.arm.arm_sim import SimArm
    from drivers.sim.world import World

    w = World(seed=0)
    arm = SimArm("sim://ur10", world=w).connect()
    q0 = w.arm_q()
    arm.move_joints([seconds / 2, seconds], [q0 + [0.3, -0.1, 0.2, 0.2, 0.3, 0.4], q0])
    t0 = time.perf_counter()
    w.advance(seconds)
    wall = time.perf_counter() - t0
    arm.close()
    w.close()
    return seconds / wall


def _rgbd_ms(n: int) -> float:
    from drivers.sim.world import World

    w = World(seed=0)
    ts = []
    for i in range(n + 2):
        t0 = time.perf_counter()
        w.render_rgbd("depth")
        if i >= 2:
            ts.append(time.perf_counter() - t0)
        w.step(5)
    w.close()
    return 1000 * statistics.median(ts)


def _render_ms(n: int, shadows: bool) -> tuple[float, float]:
    from drivers.sim.world import World

    w = World(seed=0)
    if shadows:  # MuJoCo's defaults: lights cast shadows with a 4096 shadow map
        w.model.vis.quality.shadowsize = 4096
        w.model.light_castshadow[:] = 1
    rgb, dep = [], []
    for i in range(n + 2):
        t0 = time.perf_counter()
        w.render("left")
        t1 = time.perf_counter()
        w.render("depth", depth=True)
        t2 = time.perf_counter()
        if i >= 2:  # the first frames pay for context and texture upload
            rgb.append(t1 - t0)
            dep.append(t2 - t1)
        w.step(5)
    w.close()
    return 1000 * statistics.median(rgb), 1000 * statistics.median(dep)


def _all_devices_rtf(seconds: float, fps: float, target: float = 1.0) -> tuple[float, dict[str, float]]:
    """RTF the driver node reaches serving every sim device (runner paced at ``target``; 0 = flat out),
    plus the stream rates a subscriber saw."""
    from drivers.node import DriverNode
    from shared.bus import Bus
    from shared.messages import ArmState, CameraFrame, TensionReading, Wrench, keys
    from shared.settings import ZenohConfig, load_deployment
    from shared.testing_bus import free_port, router_process

    devices = {"arm": "sim://ur10", "ft": "sim://ft", "tension": "sim://tension", "toolchanger": "sim://toolchanger",
               "camera_left": "sim://camera/left", "camera_right": "sim://camera/right",
               "camera_depth": "sim://camera/depth"}
    port = free_port()
    with router_process(port) as ep:
        cfg = ZenohConfig(mode="client", connect=[ep], multicast_scouting=False)
        dep = load_deployment(None, cell={"name": "bench"}, zenoh=cfg.model_dump(), devices=devices)
        with Bus.open(cfg, cell="bench", process="drivers") as bus, \
                Bus.open(cfg, cell="bench", process="listener") as lis:
            node = DriverNode(bus, dep, {"devices": list(devices), "realtime_factor": target, "camera_fps": fps})
            counts: dict[str, int] = {"arm": 0, "ft": 0, "tension": 0, "camera_left": 0, "camera_right": 0,
                                      "camera_depth_rgb": 0, "camera_depth_depth": 0}

            def counter(k: str) -> Any:
                def cb(_msg: Any) -> None:
                    counts[k] += 1
                return cb

            lis.subscribe(keys.arm_state("bench"), ArmState, counter("arm"))
            lis.subscribe(keys.wrench("bench"), Wrench, counter("ft"))
            lis.subscribe(keys.tension("bench"), TensionReading, counter("tension"))
            lis.subscribe(keys.camera("bench", "left", "rgb"), CameraFrame, counter("camera_left"))
            lis.subscribe(keys.camera("bench", "right", "rgb"), CameraFrame, counter("camera_right"))
            lis.subscribe(keys.camera("bench", "depth", "rgb"), CameraFrame, counter("camera_depth_rgb"))
            lis.subscribe(keys.camera("bench", "depth", "depth"), CameraFrame, counter("camera_depth_depth"))
            node.start()
            try:
                time.sleep(1.0)  # warm-up: renderer contexts, first frames
                for k in counts:
                    counts[k] = 0
                assert node.world is not None
                t0, s0 = time.perf_counter(), node.world.time
                time.sleep(seconds)
                wall, sim = time.perf_counter() - t0, node.world.time - s0
                rates = {f"{k}_hz": round(v / wall, 1) for k, v in counts.items()}
            finally:
                node.close()
    return sim / wall, rates


def _keeps_up(rtf: float, rates: dict[str, float], fps: float) -> bool:
    """Real time kept: the sim at >= 0.98 x wall clock and every stream at >= 90 % of its rate."""
    want = {"arm_hz": 500.0, "ft_hz": 100.0, "tension_hz": 100.0, "camera_left_hz": fps, "camera_right_hz": fps,
            "camera_depth_rgb_hz": fps, "camera_depth_depth_hz": fps}
    return rtf >= 0.98 and all(rates.get(k, 0.0) >= 0.9 * v for k, v in want.items())


def run(quick: bool = False) -> dict[str, Figure]:
    secs = 2.0 if quick else 6.0
    phys = _physics_rtf(secs)
    rgb, dep = _render_ms(10 if quick else 40, shadows=False)
    rgb_s, dep_s = _render_ms(5 if quick else 15, shadows=True)
    rgbd = _rgbd_ms(10 if quick else 40)
    window = 3.0 if quick else 8.0
    rtf15, rates15 = _all_devices_rtf(window, 15.0, target=1.0)
    tried = {15.0: {"rtf": round(rtf15, 3), "rates": rates15}}
    best = 15.0 if _keeps_up(rtf15, rates15, 15.0) else None
    if not quick:
        for fps in ((20.0, 30.0) if best else (10.0, 5.0)):
            r, rates = _all_devices_rtf(5.0, fps, target=1.0)
            tried[fps] = {"rtf": round(r, 3), "rates": rates}
            if _keeps_up(r, rates, fps):
                best = max(best or 0.0, fps)
            elif best:
                break
        flat, flat_rates = _all_devices_rtf(5.0, 15.0, target=0.0)
        headroom = {"rtf_flat_out": round(flat, 2), "rates_flat_out": flat_rates}
    else:
        headroom = {}
    return {
        "realtime_factor_all_devices": Figure(
            round(rtf15, 3), "x real time", goal=">= 1.0",
            notes={"load": "arm 500 Hz, FT/tension 100 Hz, 3 cameras 15 fps 640x480 (depth cam RGB + depth)",
                   "by_camera_fps": tried, "max_camera_fps_keeping_rt": best, **headroom}),
        "realtime_factor_physics": Figure(round(phys, 2), "x real time", goal=">= 1.0",
                                          notes={"timestep_s": 0.002, "arm": "trajectory running, no rendering"}),
        "render_rgb_ms": Figure(round(rgb, 2), "ms", anchor="MuJoCo Renderer, default shadows on",
                                anchor_value=round(rgb_s, 2), goal="< 15 ms",
                                notes={"load_average_1min": round(os.getloadavg()[0], 2)}),
        "render_depth_ms": Figure(round(dep, 2), "ms", anchor="MuJoCo Renderer, default shadows on",
                                  anchor_value=round(dep_s, 2), goal="< 15 ms",
                                  notes={"rgb_and_depth_one_pass_ms": round(rgbd, 2),
                                         "load_average_1min": round(os.getloadavg()[0], 2)}),
    }


if __name__ == "__main__":
    import json

    print(json.dumps({k: v.as_dict() for k, v in run(quick=True).items()}, indent=2, default=float))

