"""Build the MuJoCo model of the cell (MJCF text) from the cell description and example-robot-data's UR10.

The UR10 comes from the URDF shipped with example-robot-data (the same file Pinocchio loads for planning):
its ``package://`` mesh paths are resolved by injecting a ``<mujoco><compiler meshdir strippath/>`` block,
the collision STL meshes are used for both collision and rendering (the .dae visuals are discarded), and
the imported model gets what URDF lacks: position actuators, joint damping and armature. Every other
body comes from :class:`shared.cell.Cell`, so the sim and the planner see the same geometry.

Fixed names (used by the World, the backends and other engineers' tests):
bodies ``door`` (mocap), ``module``, ``screw_1..3``, ``coil_frame_<motor>``, ``stator`` (mocap),
``person`` (mocap), ``tool_<tool name>``; sites ``flange`` (UR tool0) and ``tcp_<tool>``;
equalities ``rack_<tool>``/``mount_<tool>`` (tool changer), ``grip_module``, ``grip_coil_frame_<m>``, ``hold_screw_i``,
``bit_screw_i``, ``fasten_screw_i``, ``mount_module``; actuators ``act_<joint>``, ``vacuum``.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from drivers.sim.textures import texture_path
from shared.cell import Cell, Primitive

JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint")
# Servo gains (N m / rad), armature (kg m^2, reflected rotor inertia of the harmonic drives), damping (N m s).
KP = (30000.0, 30000.0, 15000.0, 4000.0, 4000.0, 4000.0)
KV = (1200.0, 1200.0, 500.0, 80.0, 80.0, 80.0)
ARMATURE = (1.0, 1.0, 0.5, 0.1, 0.1, 0.1)
DAMPING = (2.0, 2.0, 1.0, 0.3, 0.3, 0.3)
CUP_MARGIN = 0.002  # m, see _add_tools
HIDDEN_GROUP = "3"  # geoms that collide but are not drawn (MuJoCo draws groups 0-2 by default)
TIMESTEP = 0.002  # 500 Hz: one physics step per e-Series controller cycle


def ur10_urdf_path() -> Path:
    """The UR10 URDF of example-robot-data (share/example-robot-data/robots/ur_description/urdf/)."""
    import example_robot_data  # noqa: F401  (ensures the package and its data are installed)
    from example_robot_data.robots_loader import getModelPath

    robots = Path(getModelPath("ur_description/urdf/ur10_robot.urdf"))  # .../share/example-robot-data/robots
    return (robots / "ur_description" / "urdf" / "ur10_robot.urdf").resolve()


def _robot_xml() -> ET.Element:
    """The UR10 as MJCF (root <mujoco> element) compiled from the URDF."""
    urdf = ur10_urdf_path()
    meshdir = urdf.parent.parent / "meshes" / "ur10" / "collision"
    text = re.sub(r"(<robot[^>]*>)",
                  rf'\1<mujoco><compiler meshdir="{meshdir}" strippath="true" discardvisual="true" '
                  r'fusestatic="false"/></mujoco>', urdf.read_text(), count=1)
    spec = mujoco.MjSpec.from_string(text)
    spec.compile()
    return ET.fromstring(spec.to_xml())


def _f(v: np.ndarray | list[float] | tuple[float, ...]) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _quat(T: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return _f((w, x, y, z))


def _geom(parent: ET.Element, p: Primitive, **attrs: str) -> ET.Element:
    return ET.SubElement(parent, "geom", name=attrs.pop("name", p.name), type=p.shape, size=_f(p.size),
                         pos=_f(p.pose[:3, 3]), quat=_quat(p.pose), **attrs)


def build_mjcf(cell: Cell) -> str:
    """MJCF text of the whole cell."""
    root = ET.Element("mujoco", model=f"flexcell-{cell.name}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=str(TIMESTEP), integrator="implicitfast", cone="elliptic",
                  impratio="5")
    vis = ET.SubElement(root, "visual")
    w = max(c.width for c in cell.cameras.values())
    h = max(c.height for c in cell.cameras.values())
    ET.SubElement(vis, "global", offwidth=str(w), offheight=str(h))
    # CPU (llvmpipe) rendering: no shadows, coarse tessellation of round geoms, one quad per box face, no
    # skybox and a plain floor; measured 54 -> ~15 ms per 640x480 RGB frame (see drivers/sim/bench.py)
    ET.SubElement(vis, "quality", shadowsize="0", numslices="16", numstacks="8", numquads="1")
    ET.SubElement(vis, "map", znear="0.01", zfar="50")
    ET.SubElement(root, "size", memory="64M")

    default = ET.SubElement(root, "default")
    ET.SubElement(default, "geom", solref="0.004 1", solimp="0.95 0.99 0.001", friction="1 0.01 0.001")
    vdef = ET.SubElement(default, "default", {"class": "visual"})
    ET.SubElement(vdef, "geom", contype="0", conaffinity="0", group="2")

    robot = _robot_xml()
    asset = ET.SubElement(root, "asset")
    meshdir = robot.find("compiler").get("meshdir")  # type: ignore[union-attr]
    for mesh in robot.find("asset"):  # type: ignore[union-attr]
        mesh.set("file", str(Path(meshdir) / mesh.get("file")))  # type: ignore[arg-type]
        mesh.set("name", "ur10_" + mesh.get("name"))  # type: ignore[operator]
        mesh.attrib.pop("content_type", None)
        asset.append(mesh)
    ET.SubElement(asset, "material", name="floor", rgba="0.32 0.32 0.35 1")
    for tex in ("door", "module"):
        ET.SubElement(asset, "texture", name=tex, type="2d", file=str(texture_path(tex)))
        ET.SubElement(asset, "material", name=tex, texture=tex, texuniform="false", texrepeat="1 1",
                      specular="0.1")
    ET.SubElement(asset, "material", name="hole", rgba="0.02 0.02 0.02 1")
    ET.SubElement(asset, "material", name="metal", rgba="0.6 0.62 0.66 1", specular="0.5")
    ET.SubElement(asset, "material", name="table", rgba="0.55 0.45 0.35 1")
    ET.SubElement(asset, "material", name="fixture", rgba="0.3 0.32 0.36 1")
    ET.SubElement(asset, "material", name="robot", rgba="0.75 0.78 0.82 1")
    ET.SubElement(asset, "material", name="tool", rgba="0.2 0.25 0.3 1")
    ET.SubElement(asset, "material", name="cup", rgba="0.1 0.1 0.1 1")
    ET.SubElement(asset, "material", name="peg", rgba="0.8 0.7 0.2 1")
    ET.SubElement(asset, "material", name="copper", rgba="0.72 0.45 0.2 1")
    ET.SubElement(asset, "material", name="person", rgba="0.2 0.5 0.3 1")

    wb = ET.SubElement(root, "worldbody")
    ET.SubElement(wb, "light", name="sun", pos="0.5 0 4", dir="0 0 -1", directional="true", castshadow="false",
                  diffuse="0.7 0.7 0.7", ambient="0.3 0.3 0.3")
    ET.SubElement(wb, "light", name="fill", pos="2 1 3", dir="-0.5 -0.3 -1", castshadow="false",
                  diffuse="0.3 0.3 0.3")
    # a thin box rather than a plane: llvmpipe draws MuJoCo's plane grid ~2-3 ms slower per frame
    ET.SubElement(wb, "geom", name="floor", type="box", size="5 5 0.005", pos="0 0 -0.005", material="floor")

    body_names = {"stator"}
    pegs: list[Primitive] = []
    for p in cell.obstacles:
        if p.name in body_names:
            continue
        if p.name.startswith("peg_") and p.name[4:].isdigit():
            # every peg collides, but all are drawn as one mesh: llvmpipe pays ~0.15 ms per drawn geom
            _geom(wb, p, name=f"obs_{p.name}", material="peg", group=HIDDEN_GROUP)
            pegs.append(p)
            continue
        mat = "table" if p.name == "table" else "peg" if p.name == "peg_plate" else "fixture"
        _geom(wb, p, name=f"obs_{p.name}", material=mat)
    if pegs:
        verts, faces = _cylinders_mesh([q.pose[:3, 3] for q in pegs], float(pegs[0].size[0]), float(pegs[0].size[1]))
        ET.SubElement(asset, "mesh", name="peg_grid_visual", vertex=verts, face=faces)
        ET.SubElement(wb, "geom", {"class": "visual"}, name="peg_grid_visual", type="mesh", mesh="peg_grid_visual",
                      material="peg")

    _add_robot(wb, robot, cell)
    _add_door_station(wb, cell)
    _add_winding_station(wb, cell)
    _add_tools(wb, cell)
    _add_person(wb, cell)
    _add_cameras(wb, cell)
    # the hand-held winding tool of the operator's winding demonstrations (mocap, parked off the table)
    demo = ET.SubElement(wb, "body", name="demo_tool", mocap="true", pos="-1.5 -1.5 0.05")
    ET.SubElement(demo, "geom", {"class": "visual"}, name="demo_tool_body", type="cylinder", size="0.014 0.06",
                  pos="0 0 0.075", rgba="0.95 0.55 0.1 1")
    ET.SubElement(demo, "geom", {"class": "visual"}, name="demo_tool_tip", type="cylinder", size="0.005 0.0075",
                  pos="0 0 0.0075", rgba="0.1 0.1 0.9 1")
    ET.SubElement(demo, "site", name="demo_tool_tip", pos="0 0 0", size="0.003", group="4")
    # a calibration marker (mocap, parked under the floor): tests place it to check camera models
    marker = ET.SubElement(wb, "body", name="marker", mocap="true", pos="0 0 -1")
    ET.SubElement(marker, "geom", {"class": "visual"}, name="marker", type="sphere", size="0.015",
                  rgba="1 0 0 1", group="0")

    act = ET.SubElement(root, "actuator")
    for j, kp, kv in zip(JOINT_NAMES, KP, KV):
        ET.SubElement(act, "position", name=f"act_{j}", joint=j, kp=str(kp), kv=str(kv))
    ET.SubElement(act, "adhesion", name="vacuum", body="tool_vacuum_gripper_cups", ctrlrange="0 1", gain="60")

    eq = ET.SubElement(root, "equality")
    weld = {"solref": "0.004 1", "solimp": "0.99 0.999 0.001"}
    for tname, tool in cell.tools.items():
        # world-anchored welds put their anchor at the body (an anchor at the world origin, 1 m away, turns
        # a tiny orientation error into a centimetre of sag)
        ET.SubElement(eq, "weld", name=f"rack_{tname}", body1=f"tool_{tname}", active="true",
                      anchor=_f(tool.rack_pose[:3, 3]), **weld)
        ET.SubElement(eq, "weld", name=f"mount_{tname}", body1="tool0", body2=f"tool_{tname}", active="false",
                      relpose="0 0 0 1 0 0 0", **weld)
    ET.SubElement(eq, "weld", name="grip_module", body1="tool_vacuum_gripper", body2="module", active="false",
                  **weld)
    for name in cell.winding.motors:  # coil frames are picked with the vacuum gripper as well
        ET.SubElement(eq, "weld", name=f"grip_coil_frame_{name}", body1="tool_vacuum_gripper",
                      body2=f"coil_frame_{name}", active="false", **weld)
    ET.SubElement(eq, "weld", name="mount_module", body1="door", body2="module", active="false", **weld)
    for i in range(1, 4):
        ET.SubElement(eq, "weld", name=f"hold_screw_{i}", body1=f"screw_{i}", active="true",
                      anchor=_f(cell.door.screw_poses[i - 1][:3, 3]), **weld)
        ET.SubElement(eq, "weld", name=f"bit_screw_{i}", body1="tool_screwdriver", body2=f"screw_{i}",
                      active="false", **weld)
        ET.SubElement(eq, "weld", name=f"fasten_screw_{i}", body1="door", body2=f"screw_{i}", active="false",
                      **weld)

    sens = ET.SubElement(root, "sensor")
    ET.SubElement(sens, "force", name="ft_force", site="ft_sensor")
    ET.SubElement(sens, "torque", name="ft_torque", site="ft_sensor")

    contact = ET.SubElement(root, "contact")
    for tname in cell.tools:  # a mounted tool touches the flange by design
        for b in ("wrist_3_link", "wrist_2_link", "tool0"):
            ET.SubElement(contact, "exclude", body1=b, body2=f"tool_{tname}")
    ET.SubElement(contact, "exclude", body1="tool_vacuum_gripper_cups", body2="wrist_3_link")
    # The coil frame box is the envelope of core and flanges; the real nozzle runs in the winding window
    # between the flanges laying the wire on the core, so it must not push the frame (the wire, modelled
    # in drivers/sim/wire.py, is what touches the core).
    if "winding_nozzle" in cell.tools:
        for name in cell.winding.motors:
            ET.SubElement(contact, "exclude", body1="tool_winding_nozzle", body2=f"coil_frame_{name}")

    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def _add_robot(wb: ET.Element, robot: ET.Element, cell: Cell) -> None:
    base = robot.find("worldbody/body[@name='base_link']")
    assert base is not None, "example-robot-data's UR10 lost its base_link"
    base.set("pos", _f(cell.robot_base[:3, 3]))
    base.set("quat", _quat(cell.robot_base))
    for g in base.iter("geom"):
        if g.get("mesh"):
            g.set("mesh", "ur10_" + g.get("mesh"))  # type: ignore[operator]
            g.set("material", "robot")
    for ee in base.iter("body"):
        if ee.get("name") == "ee_link":  # a 1 cm placeholder box of the URDF; not part of the real robot
            for g in list(ee.findall("geom")):
                ee.remove(g)
    for jname, arm, dmp in zip(JOINT_NAMES, ARMATURE, DAMPING):
        j = base.find(f".//joint[@name='{jname}']")
        assert j is not None, f"UR10 URDF has no joint {jname}"
        j.set("armature", str(arm))
        j.set("damping", str(dmp))
    tool0 = base.find(".//body[@name='tool0']")
    assert tool0 is not None, "UR10 URDF has no tool0 frame"
    ET.SubElement(tool0, "site", name="flange", size="0.005", rgba="1 0 0 0.5", group="4")
    ET.SubElement(tool0, "site", name="ft_sensor", size="0.005", group="4")
    wb.append(base)


def _add_door_station(wb: ET.Element, cell: Cell) -> None:
    d = cell.door
    door = ET.SubElement(wb, "body", name="door", mocap="true", pos=_f(d.door_nominal_pose[:3, 3]),
                         quat=_quat(d.door_nominal_pose))
    hz = d.door_size[2]
    ET.SubElement(door, "geom", name="door_panel", type="box", size=_f(d.door_size), pos=f"0 0 {-hz:.6g}",
                  material="door", mass=str(d.door_mass))
    for i, (x, y, _z) in enumerate(d.screw_holes, start=1):
        ET.SubElement(door, "geom", {"class": "visual"}, name=f"door_hole_{i}", type="cylinder",
                      size=f"{d.screw_hole_radius:.6g} 0.0006", pos=f"{x:.6g} {y:.6g} 0.0001", material="hole")
    for i, (x, y) in enumerate(d.slots, start=1):
        ET.SubElement(door, "geom", {"class": "visual"}, name=f"door_slot_{i}", type="box",
                      size=f"{d.slot_half_size[0]:.6g} {d.slot_half_size[1]:.6g} 0.0006",
                      pos=f"{x:.6g} {y:.6g} 0.0001", material="hole")
    ET.SubElement(door, "site", name="door_module_mount", pos=_f(d.door_T_module_mount[:3, 3]),
                  quat=_quat(d.door_T_module_mount), size="0.004", group="4")

    m = cell.door
    mod = ET.SubElement(wb, "body", name="module", pos=_f(m.module_nominal_pose[:3, 3]),
                        quat=_quat(m.module_nominal_pose))
    ET.SubElement(mod, "freejoint", name="module_free")
    mz = m.module_size[2]
    ET.SubElement(mod, "geom", name="module_box", type="box", size=_f(m.module_size), pos=f"0 0 {-mz:.6g}",
                  material="module", mass=str(m.module_mass))
    for i, (x, y) in enumerate(m.module_pins, start=1):
        ET.SubElement(mod, "geom", {"class": "visual"}, name=f"module_pin_{i}", type="cylinder",
                      size=f"{m.pin_radius:.6g} {m.pin_length / 2:.6g}",
                      pos=f"{x:.6g} {y:.6g} {-2 * mz - m.pin_length / 2:.6g}", material="metal", mass="0")
    for i, (x, y, _z) in enumerate(m.module_screw_holes, start=1):
        ET.SubElement(mod, "geom", {"class": "visual"}, name=f"module_hole_{i}", type="cylinder",
                      size=f"{cell.door.screw_hole_radius:.6g} 0.0006", pos=f"{x:.6g} {y:.6g} 0.0001",
                      material="hole", mass="0")

    for i, T in enumerate(m.screw_poses, start=1):
        s = ET.SubElement(wb, "body", name=f"screw_{i}", pos=_f(T[:3, 3]), quat=_quat(T))
        ET.SubElement(s, "freejoint", name=f"screw_{i}_free")
        hh, hr = m.screw_head_height, m.screw_head_radius
        ET.SubElement(s, "geom", name=f"screw_{i}_head", type="cylinder", size=f"{hr:.6g} {hh / 2:.6g}",
                      pos=f"0 0 {-hh / 2:.6g}", material="metal", mass=str(m.screw_mass * 0.4))
        ET.SubElement(s, "geom", name=f"screw_{i}_shaft", type="cylinder",
                      size=f"{m.screw_shaft_radius:.6g} {m.screw_shaft_length / 2:.6g}",
                      pos=f"0 0 {-hh - m.screw_shaft_length / 2:.6g}", material="metal", mass=str(m.screw_mass * 0.6),
                      contype="0", conaffinity="0", group=HIDDEN_GROUP)


def _add_winding_station(wb: ET.Element, cell: Cell) -> None:
    w = cell.winding
    for name, T in w.coil_slots.items():
        size = w.motors[name].coil_size  # half extents (tangential, radial, axial)
        body = ET.SubElement(wb, "body", name=f"coil_frame_{name}", pos=_f(T[:3, 3] + [0, 0, size[2]]),
                             quat=_quat(T))
        ET.SubElement(body, "freejoint", name=f"coil_frame_{name}_free")
        ET.SubElement(body, "geom", name=f"coil_frame_{name}", type="box", size=_f(size), material="copper",
                      mass="0.07")
        ET.SubElement(body, "site", name=f"coil_frame_{name}_grasp", pos=f"0 0 {size[2]:.6g}", size="0.003",
                      group="4")
    stator = ET.SubElement(wb, "body", name="stator", mocap="true", pos=_f(w.stator_pose[:3, 3]),
                           quat=_quat(w.stator_pose))
    motor = w.motors[w.stator_motor]
    r_out, r_in, half = motor.ext_diam_mm / 2000, motor.inner_diam_mm / 2000, motor.act_length_mm / 2000
    ET.SubElement(stator, "geom", name="stator_core", type="cylinder", size=f"{r_out:.6g} {half:.6g}",
                  pos=f"0 0 {-half:.6g}", material="metal")
    ET.SubElement(stator, "geom", {"class": "visual"}, name="stator_bore", type="cylinder",
                  size=f"{r_in:.6g} {half + 0.0005:.6g}", pos=f"0 0 {-half:.6g}", material="hole")
    inv = np.linalg.inv(w.stator_pose)
    for k, T in enumerate(w.stator_slots, start=1):
        local = inv @ T
        ET.SubElement(stator, "site", name=f"stator_slot_{k}", pos=_f(local[:3, 3]), quat=_quat(local),
                      size="0.003", group="4")
    stage = ET.SubElement(wb, "body", name="winding_stage", mocap="true", pos=_f(w.stage_pose[:3, 3]),
                          quat=_quat(w.stage_pose))
    ET.SubElement(stage, "geom", name="winding_stage_top", type="box", size="0.05 0.05 0.005", pos="0 0 -0.005",
                  material="metal")
    ET.SubElement(wb, "site", name="spool_eyelet", pos=_f(w.spool_eyelet), size="0.004", rgba="0.8 0.5 0.2 1")


def _add_tools(wb: ET.Element, cell: Cell) -> None:
    for tname, tool in cell.tools.items():
        body = ET.SubElement(wb, "body", name=f"tool_{tname}", pos=_f(tool.rack_pose[:3, 3]),
                             quat=_quat(tool.rack_pose))
        ET.SubElement(body, "freejoint", name=f"tool_{tname}_free")
        shell = [p for p in tool.geometry if not p.name.startswith("cup_")]  # cups: own body, see below
        vol = sum(_volume(p) for p in shell)
        for p in shell:
            _geom(body, p, name=f"tool_{tname}_{p.name}", material="tool",
                  mass=f"{tool.mass * _volume(p) / vol * (0.85 if tname == 'vacuum_gripper' else 1.0):.6g}")
        ET.SubElement(body, "site", name=f"tcp_{tname}", pos=_f(tool.flange_T_tcp[:3, 3]),
                      quat=_quat(tool.flange_T_tcp), size="0.003", group="4")
        if tname == "vacuum_gripper":
            cups = ET.SubElement(body, "body", name="tool_vacuum_gripper_cups")
            r, hgt = tool.extra["cup_radius"], tool.extra["cup_height"]
            # MuJoCo 4 makes contacts active anywhere within the margin (gap is not subtracted), and
            # adhesion needs a margin to act: the cup geoms stop CUP_MARGIN short of the TCP so that the
            # active contact surface (geom + margin) is the cup rim at the TCP.
            tcp_z = tool.flange_T_tcp[2, 3] - CUP_MARGIN
            for i, (x, y) in enumerate(tool.extra["cups"], start=1):
                ET.SubElement(cups, "geom", name=f"suction_cup_{i}", type="cylinder", size=f"{r:.6g} {hgt / 2:.6g}",
                              pos=f"{x:.6g} {y:.6g} {tcp_z - hgt / 2:.6g}", material="cup",
                              mass=f"{tool.mass * 0.15 / 6:.6g}", margin=str(CUP_MARGIN), friction="1.5 0.02 0.002")


def _cylinders_mesh(centers: list[np.ndarray], radius: float, half: float, n: int = 12) -> tuple[str, str]:
    """Vertex and face lists (MJCF text) of vertical cylinders at ``centers`` merged into one mesh."""
    verts: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    for c in centers:
        base = len(verts)
        for k in range(n):
            a = 2 * math.pi * k / n
            x, y = c[0] + radius * math.cos(a), c[1] + radius * math.sin(a)
            verts += [[x, y, c[2] - half], [x, y, c[2] + half]]
        top, bot = len(verts), len(verts) + 1
        verts += [[c[0], c[1], c[2] + half], [c[0], c[1], c[2] - half]]
        for k in range(n):
            i0, i1 = base + 2 * k, base + 2 * ((k + 1) % n)
            faces += [(i0, i1, i0 + 1), (i1, i1 + 1, i0 + 1), (i0 + 1, i1 + 1, top), (i1, i0, bot)]
    return " ".join(_f(v) for v in verts), " ".join(f"{a} {b} {c}" for a, b, c in faces)


def _volume(p: Primitive) -> float:
    if p.shape == "box":
        return float(8 * np.prod(p.size))
    if p.shape == "cylinder":
        return float(math.pi * p.size[0] ** 2 * 2 * p.size[1])
    return float(4 / 3 * math.pi * p.size[0] ** 3)


def _add_person(wb: ET.Element, cell: Cell) -> None:
    p = cell.person
    body = ET.SubElement(wb, "body", name="person", mocap="true", pos=f"{p.start_xy[0]:.6g} {p.start_xy[1]:.6g} 0")
    torso = p.height - 0.25 - 0.8
    ET.SubElement(body, "geom", {"class": "visual"}, name="person_legs", type="capsule",
                  size=f"{p.radius * 0.6:.6g} 0.35", pos="0 0 0.45", material="person")
    ET.SubElement(body, "geom", {"class": "visual"}, name="person_torso", type="capsule",
                  size=f"{p.radius:.6g} {torso / 2:.6g}", pos=f"0 0 {0.8 + torso / 2 + 0.05:.6g}", material="person")
    ET.SubElement(body, "geom", {"class": "visual"}, name="person_head", type="sphere", size="0.11",
                  pos=f"0 0 {p.height - 0.11:.6g}", rgba="0.85 0.7 0.6 1")


def _add_cameras(wb: ET.Element, cell: Cell) -> None:
    """World cameras in the worldbody; flange cameras (eye-in-hand) in the UR10's ``tool0`` body, so MuJoCo
    moves them with the arm (``data.cam_xpos``/``cam_xmat`` are their poses at the current state)."""
    tool0 = wb.find(".//body[@name='tool0']")
    for name, cam in cell.cameras.items():
        T = cam.flange_T_camera if cam.mount == "flange" else cam.world_T_camera
        parent = wb
        if cam.mount == "flange":
            if tool0 is None or T is None:
                raise ValueError(f"camera {name} is flange-mounted but the model has no tool0 body")
            parent = tool0
        # MuJoCo cameras look along -z with y up: x_mj = x_cv, y_mj = -y_cv.
        xy = np.r_[T[:3, 0], -T[:3, 1]]
        ET.SubElement(parent, "camera", name=name, pos=_f(T[:3, 3]), xyaxes=_f(xy), fovy=f"{cam.fovy_deg:.6g}",
                      resolution=f"{cam.width} {cam.height}")


def build_model(cell: Cell) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf(cell))
