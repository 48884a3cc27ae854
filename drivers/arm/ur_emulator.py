"""A loopback emulator of a UR10 controller speaking RTDE, the script interface and the Dashboard server.

``UrEmulator()`` binds three TCP servers on 127.0.0.1 (port 0 = a free port; the chosen ones are in
``emulator.ports`` and ``emulator.address`` gives the matching ``rtde://`` address), and ``start()`` runs:

- **RTDE** (30004): protocol v2 negotiation, controller version, output/input recipe setup (unknown names
  -> ``NOT_FOUND``, inputs held by another client -> ``IN_USE``), start/pause, DATA_PACKAGEs streamed at
  the requested frequency from the control thread, input DATA_PACKAGEs written into the registers.
- **Script interface** (30002): URScript programs (``def name(): ... end``) and single-line commands.
  Like a real controller, a new program replaces the running one. The parser understands only what
  :mod:`drivers.arm.arm_rtde` sends: assignments, ``while True:`` loops, ``if/elif/else`` on register
  values, the register functions (``read_input_integer_register``, ``read_input_float_register``,
  ``write_output_integer_register``) and ``servoj``, ``movej``, ``stopj``, ``freedrive_mode``,
  ``end_freedrive_mode``, ``protective_stop``, ``sync``, ``sleep``, ``textmsg``. Anything else makes the
  program fail to compile (reported as an RTDE text message and in ``script_errors``), as on the robot.
- **Dashboard** (29999): ``unlock protective stop`` (refused until ``unlock_delay_s`` after the stop, like
  the real 5 s rule), ``close safety popup``, ``close popup``, ``safetymode``, ``safetystatus``,
  ``robotmode``, ``programState``, ``running``, ``stop``, ``quit``.

Inside is a kinematic UR10 stepped at the controller rate: joints track servoj targets under velocity
limits, movej follows a trapezoidal profile of the leading axis, stopj decelerates, freedrive follows
:meth:`UrEmulator.push`, :meth:`UrEmulator.trigger_protective_stop` brakes and refuses motion until the
dashboard unlock. The TCP pose is the UR10's nominal DH forward kinematics in the controller's base frame;
joint moments come from Pinocchio's RNEA on example-robot-data's UR10 (gravity and inertia).

Test hooks: :meth:`inject_rtde` (raw bytes to every streaming client, e.g. malformed packets),
:meth:`drop_clients` (a dropped link). Command line (loopback only)::

    python -m drivers.arm.ur_emulator --port-base 30000     # RTDE 30004, script 30002, dashboard 29999
"""

from __future__ import annotations

import argparse
import ast
import logging
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.arm import rtde_protocol as rp
from shared.errors import ConfigError, DecodeError

log = logging.getLogger(__name__)

LOOPBACK = ("127.0.0.1", "localhost")
UR10_VEL = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])  # rad/s
UR10_LOWER = np.full(6, -2 * np.pi)
UR10_LOWER[2] = -np.pi
UR10_UPPER = -UR10_LOWER
# nominal UR10 (CB3) DH parameters, controller base frame
DH_D = np.array([0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922])
DH_A = np.array([0.0, -0.612, -0.5723, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
PROTECTIVE_DECEL = 15.0  # rad/s^2 on the leading axis
HOME_Q = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
TORQUE_CONSTANT = np.array([13.2, 13.2, 9.3, 4.6, 4.6, 4.6])  # N m per A at the output (rough, for actual_current)


def ur10_fk(q: np.ndarray) -> np.ndarray:
    """Flange pose in the controller's base frame (4x4) from the nominal DH parameters."""
    T = np.eye(4)
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        T = T @ np.array([[ct, -st * ca, st * sa, DH_A[i] * ct], [st, ct * ca, -ct * sa, DH_A[i] * st],
                          [0.0, sa, ca, DH_D[i]], [0.0, 0.0, 0.0, 1.0]])
    return T


def pose_vector(T: np.ndarray) -> list[float]:
    """A UR pose [x, y, z, rx, ry, rz] (axis-angle) from a 4x4 transform."""
    return [*T[:3, 3].tolist(), *Rotation.from_matrix(T[:3, :3]).as_rotvec().tolist()]


class _Dynamics:
    """Joint moments by Pinocchio RNEA on example-robot-data's UR10 (loaded once per process)."""

    _lock = threading.Lock()
    _model: Any = None

    def __init__(self) -> None:
        import pinocchio as pin  # imported here: the emulator is a test/dev tool

        with _Dynamics._lock:
            if _Dynamics._model is None:
                import example_robot_data as erd

                _Dynamics._model = erd.load("ur10").model
        self.pin = pin
        self.model = _Dynamics._model
        self.data = self.model.createData()

    def moments(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        return np.array(self.pin.rnea(self.model, self.data, q, qd, qdd))


# ------------------------------------------------------------------------------------ kinematic UR10


class Ur10Model:
    """The joints of the emulated arm; ``step(dt)`` advances the active motion by one controller period."""

    def __init__(self, q0: np.ndarray) -> None:
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(6)
        self.qdd = np.zeros(6)
        self.mode = "idle"  # idle | servo | movej | stopping | freedrive
        self.speed_fraction = 1.0
        self._servo_q = self.q.copy()
        self._servo_t = 0.002
        self._mj: tuple[np.ndarray, np.ndarray, float, float, float] | None = None  # q0, dq, D, a, v
        self._mj_target: np.ndarray | None = None
        self._mj_s = 0.0
        self._mj_v = 0.0
        self._stop_a = 4.0
        self._pushed: np.ndarray | None = None

    # commands (idempotent: a control loop re-issues them every cycle)
    def servo(self, q: np.ndarray, t: float) -> None:
        self._servo_q = np.clip(np.asarray(q, dtype=float), UR10_LOWER, UR10_UPPER)
        self._servo_t = max(float(t), 1e-4)
        self.mode = "servo"

    def movej(self, q: np.ndarray, a: float, v: float) -> None:
        q = np.clip(np.asarray(q, dtype=float), UR10_LOWER, UR10_UPPER)
        if self.mode == "movej" and self._mj_target is not None and np.allclose(q, self._mj_target, atol=1e-9):
            return
        dq = q - self.q
        D = float(np.abs(dq).max())
        if D < 1e-9:
            return
        # the leading axis moves at v; no joint may exceed its own limit
        v = min(float(v), float(np.min(UR10_VEL * D / np.maximum(np.abs(dq), 1e-12))))
        self._mj = (self.q.copy(), dq, D, max(float(a), 1e-3), max(v, 1e-3))
        self._mj_target, self._mj_s, self._mj_v = q, 0.0, 0.0
        self.mode = "movej"

    def movej_done(self, q: np.ndarray) -> bool:
        return self.mode != "movej" and bool(np.allclose(self.q, q, atol=1e-6))

    def stop(self, a: float) -> None:
        if self.mode in ("servo", "movej"):
            self._stop_a = max(float(a), 1e-3)
            self.mode = "stopping"
        elif self.mode == "stopping":
            self._stop_a = max(self._stop_a, float(a))

    def brake(self, a: float) -> None:
        """Stop whatever motion is under way with deceleration ``a`` (a protective stop)."""
        if self.mode in ("servo", "movej", "stopping"):
            self._stop_a = max(float(a), 1e-3)
            self.mode = "stopping"

    def freedrive(self, on: bool) -> None:
        if on and self.mode != "freedrive":
            self.qd[:] = 0.0
            self.mode = "freedrive"
        elif not on and self.mode == "freedrive":
            self.mode = "idle"
            self.qd[:] = 0.0

    def push(self, q: np.ndarray) -> None:
        self._pushed = np.asarray(q, dtype=float).copy()

    # integration
    def step(self, dt: float) -> None:
        qd_prev = self.qd.copy()
        vmax = UR10_VEL * self.speed_fraction
        if self.mode == "servo":
            v = np.clip((self._servo_q - self.q) / max(self._servo_t, dt), -vmax, vmax)
            self.q = self.q + v * dt
            self.qd = v
        elif self.mode == "movej":
            assert self._mj is not None
            q0, dq, D, a, v = self._mj
            a, v = a * self.speed_fraction ** 2, v * self.speed_fraction
            remaining = D - self._mj_s
            # brake when the remaining distance is what decelerating from the current speed needs
            if self._mj_v * self._mj_v / (2 * a) >= remaining - 1e-12:
                self._mj_v = max(self._mj_v - a * dt, 0.0)
            else:
                self._mj_v = min(self._mj_v + a * dt, v)
            self._mj_s = min(self._mj_s + self._mj_v * dt, D)
            if self._mj_v <= 0.0 and D - self._mj_s < 1e-4 or self._mj_s >= D:
                self._mj_s = D
                self.mode = "idle"
            q_new = q0 + dq * (self._mj_s / D)
            self.qd = (q_new - self.q) / dt if self.mode == "movej" else np.zeros(6)
            self.q = q_new
        elif self.mode == "stopping":
            lead = float(np.abs(self.qd).max())
            if lead <= self._stop_a * dt:
                self.qd = np.zeros(6)
                self.mode = "idle"
            else:
                self.qd = self.qd * (1.0 - self._stop_a * dt / lead)  # all joints stop together
                self.q = self.q + self.qd * dt
        elif self.mode == "freedrive":
            if self._pushed is not None:
                q_new = np.clip(self._pushed, UR10_LOWER, UR10_UPPER)
                self._pushed = None
                self.qd = (q_new - self.q) / dt
                self.q = q_new
            else:
                self.qd = np.zeros(6)
        else:
            self.qd = np.zeros(6)
        self.qdd = (self.qd - qd_prev) / dt


# ------------------------------------------------------------------------------------- URScript subset


class ScriptError(Exception):
    """The program does not compile on this (emulated) controller."""


@dataclass
class Stmt:
    kind: str  # assign | call | if | while
    line: int
    target: str = ""
    expr: ast.expr | None = None
    branches: list[tuple[ast.expr | None, list[Stmt]]] = field(default_factory=list)
    body: list[Stmt] = field(default_factory=list)


MOTION_FUNCS = {"servoj", "movej", "stopj", "freedrive_mode", "end_freedrive_mode", "protective_stop", "sync",
                "sleep", "textmsg", "write_output_integer_register", "write_output_float_register"}
READ_FUNCS = {"read_input_integer_register", "read_input_float_register"}


def _check_expr(node: ast.AST, lineno: int) -> None:
    """Only literals, names, lists, unary minus, == comparisons and register reads are allowed."""
    for n in ast.walk(node):
        if isinstance(n, (ast.Expression, ast.Constant, ast.Name, ast.Load, ast.List, ast.UnaryOp, ast.USub,
                          ast.Compare, ast.Eq, ast.NotEq, ast.keyword)):
            continue
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id in READ_FUNCS | MOTION_FUNCS:
            continue
        raise ScriptError(f"line {lineno}: unsupported URScript construct {ast.dump(n)[:60]}")


def _parse_expr(text: str, lineno: int) -> ast.expr:
    try:
        node = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ScriptError(f"line {lineno}: syntax error in {text.strip()!r}") from exc
    _check_expr(node, lineno)
    return node.body


def parse_program(text: str) -> tuple[str, list[Stmt]]:
    """Parse one program (``def name(): ... end`` or a single statement) -> (name, statements)."""
    lines = [(i + 1, ln.split("#", 1)[0].rstrip()) for i, ln in enumerate(text.splitlines())]
    lines = [(i, ln.strip()) for i, ln in lines if ln.strip()]
    if not lines:
        raise ScriptError("empty program")
    name = "<command>"
    if lines[0][1].startswith("def "):
        head = lines[0][1]
        if not (head.endswith("():") and head[4:-3].isidentifier()):
            raise ScriptError(f"line {lines[0][0]}: expected 'def name():', got {head!r}")
        name = head[4:-3]
        if lines[-1][1] != "end":
            raise ScriptError(f"program {name}: missing 'end'")
        lines = lines[1:-1]
    pos = 0

    def block(stop: tuple[str, ...]) -> list[Stmt]:
        nonlocal pos
        out: list[Stmt] = []
        while pos < len(lines):
            ln, s = lines[pos]
            if s in stop or any(s.startswith(w) for w in stop if w != "end"):
                return out
            pos += 1
            if s.startswith("while ") and s.endswith(":"):
                cond = _parse_expr(s[6:-1], ln)
                if not (isinstance(cond, ast.Constant) and cond.value is True):
                    raise ScriptError(f"line {ln}: only 'while True:' loops are supported")
                body = block(("end",))
                _expect_end(ln)
                out.append(Stmt("while", ln, body=body))
            elif s.startswith("if ") and s.endswith(":"):
                st = Stmt("if", ln)
                cond: ast.expr | None = _parse_expr(s[3:-1], ln)
                while True:
                    body = block(("elif ", "else:", "end"))
                    st.branches.append((cond, body))
                    if pos >= len(lines):
                        raise ScriptError(f"line {ln}: 'if' without 'end'")
                    nxt = lines[pos][1]
                    pos += 1
                    if nxt.startswith("elif ") and nxt.endswith(":"):
                        cond = _parse_expr(nxt[5:-1], lines[pos - 1][0])
                    elif nxt == "else:":
                        cond = None
                    elif nxt == "end":
                        break
                    else:
                        raise ScriptError(f"line {lines[pos - 1][0]}: unexpected {nxt!r}")
                out.append(st)
            elif "=" in s and s.split("=", 1)[0].strip().isidentifier() and not s.split("=", 1)[1].startswith("="):
                tgt, ex = s.split("=", 1)
                out.append(Stmt("assign", ln, target=tgt.strip(), expr=_parse_expr(ex, ln)))
            else:
                ex = _parse_expr(s, ln)
                if not (isinstance(ex, ast.Call) and isinstance(ex.func, ast.Name)):
                    raise ScriptError(f"line {ln}: expected a statement, got {s!r}")
                if ex.func.id not in MOTION_FUNCS:
                    raise ScriptError(f"line {ln}: {ex.func.id}() is not a statement this controller knows")
                out.append(Stmt("call", ln, expr=ex))
        if "end" in stop:
            raise ScriptError("block without 'end'")
        return out

    def _expect_end(ln: int) -> None:
        nonlocal pos
        if pos >= len(lines) or lines[pos][1] != "end":
            raise ScriptError(f"line {ln}: block without 'end'")
        pos += 1

    stmts = block(())
    return name, stmts


def program_complete(text: str) -> bool:
    """Whether ``text`` holds a whole top-level unit (a ``def`` closed by its ``end``, or one statement)."""
    depth = 0
    seen = False
    for raw in text.splitlines():
        s = raw.split("#", 1)[0].strip()
        if not s:
            continue
        seen = True
        if s.startswith(("def ", "if ", "while ", "thread ")) and s.endswith(":"):
            depth += 1
        elif s == "end":
            depth -= 1
    return seen and depth <= 0


class _Program:
    """A running program: statements, variables, and a program counter for blocking one-shot calls."""

    def __init__(self, name: str, stmts: list[Stmt]) -> None:
        self.name = name
        self.stmts = stmts
        self.vars: dict[str, Any] = {}
        self.pc = 0
        self.wait_until: float | None = None
        self.done = False
        self.blocking: tuple[str, Any] | None = None


# ------------------------------------------------------------------------------------------ emulator


class _RtdeClient:
    def __init__(self, sock: socket.socket, peer: tuple[str, int]) -> None:
        self.sock = sock
        self.peer = peer
        self.send_lock = threading.Lock()
        self.version = 1
        self.output: rp.Recipe | None = None
        self.period = 0.0
        self.next_due = 0.0
        self.inputs: dict[int, rp.Recipe] = {}
        self.started = False
        self.alive = True
        self.sent = 0

    def send(self, data: bytes) -> None:
        with self.send_lock:
            self.sock.sendall(data)


class UrEmulator:
    """A UR10 controller on loopback: RTDE, script interface and Dashboard server (see module doc)."""

    def __init__(self, host: str = "127.0.0.1", rtde_port: int = 0, script_port: int = 0, dashboard_port: int = 0,
                 rate_hz: float = 500.0, unlock_delay_s: float = 5.0, q0: np.ndarray | None = None) -> None:
        if host not in LOOPBACK:
            raise ConfigError(f"UrEmulator serves loopback only: expected host 127.0.0.1, got {host!r}")
        if rate_hz not in (125.0, 500.0):
            raise ConfigError(f"UrEmulator rate_hz: expected 125 (CB3) or 500 (e-Series), got {rate_hz}")
        self.host = "127.0.0.1"
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.unlock_delay_s = float(unlock_delay_s)
        self.model = Ur10Model(HOME_Q if q0 is None else q0)
        self._dyn = _Dynamics()
        self.lock = threading.RLock()
        self.int_in = np.zeros(48, dtype=np.int64)
        self.double_in = np.zeros(48)
        self.int_out = np.zeros(48, dtype=np.int64)
        self.double_out = np.zeros(48)
        self.safety_mode = rp.SafetyMode.NORMAL
        self.robot_mode = rp.RobotMode.RUNNING
        self.protective_since: float | None = None
        self.popup = False
        self.program: _Program | None = None
        self.started_at = time.monotonic()
        self.scripts: list[str] = []  # names of programs received, in order
        self.script_errors: list[str] = []
        self.messages: list[str] = []  # textmsg() output
        self.dashboard_log: list[tuple[str, str]] = []
        self.decode_errors: list[str] = []
        self.inputs_received = 0  # input DATA_PACKAGEs applied to the registers
        self._inject: deque[bytes] = deque()
        self._input_owner: dict[str, _RtdeClient] = {}
        self._clients: list[_RtdeClient] = []
        self._other_socks: list[socket.socket] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers = {name: self._listen(port) for name, port in
                         (("rtde", rtde_port), ("script", script_port), ("dashboard", dashboard_port))}
        self.ports = {name: s.getsockname()[1] for name, s in self._servers.items()}

    # ---------------------------------------------------------------------------------- lifecycle
    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, port))
        except OSError:
            s.close()
            for other in getattr(self, "_servers", {}).values():
                other.close()
            raise
        s.listen(8)
        s.settimeout(0.2)
        return s

    @property
    def address(self) -> str:
        """The ``rtde://`` address that reaches this emulator."""
        p = self.ports
        return (f"rtde://{self.host}?rtde_port={p['rtde']}&script_port={p['script']}"
                f"&dashboard_port={p['dashboard']}&rate_hz={self.rate_hz:g}")

    def start(self) -> Self:
        if self._threads:
            return self
        for name, srv in self._servers.items():
            handler = {"rtde": self._serve_rtde, "script": self._serve_script, "dashboard": self._serve_dashboard}[name]
            self._spawn(self._accept_loop, srv, handler, name=f"ur-emu-accept-{name}")
        self._spawn(self._control_loop, name="ur-emu-control")
        return self

    def _spawn(self, fn: Any, *args: Any, name: str) -> None:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def close(self) -> None:
        self._stop.set()
        for s in self._servers.values():
            s.close()
        self.drop_clients()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------- test hooks
    def push(self, q: np.ndarray | list[float]) -> None:
        """Move the arm by hand (only in freedrive; otherwise refused like a real arm that holds)."""
        with self.lock:
            if self.model.mode != "freedrive":
                raise RuntimeError(f"push(): the arm is not in freedrive (mode {self.model.mode})")
            self.model.push(np.asarray(q, dtype=float))

    def trigger_protective_stop(self, reason: str = "external") -> None:
        """Enter a protective stop: brake, halt the program, refuse motion until the dashboard unlock."""
        with self.lock:
            if self.safety_mode == rp.SafetyMode.PROTECTIVE_STOP:
                return
            self.safety_mode = rp.SafetyMode.PROTECTIVE_STOP
            self.protective_since = time.monotonic()
            self.popup = True
            self.model.freedrive(False)
            self.model.brake(PROTECTIVE_DECEL)
            self.program = None
            self._broadcast_text(f"C153A1: Protective stop ({reason})", rp.MessageLevel.ERROR)

    def inject_rtde(self, data: bytes) -> None:
        """Send raw bytes to every streaming RTDE client between two data packages."""
        self._inject.append(bytes(data))

    def drop_clients(self) -> None:
        """Close every client connection (a dropped link)."""
        with self.lock:
            socks = [c.sock for c in self._clients] + self._other_socks
            for c in self._clients:
                c.alive = False
            self._clients.clear()
            self._other_socks.clear()
            self._input_owner.clear()
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    @property
    def runtime_state(self) -> rp.RuntimeState:
        return rp.RuntimeState.PLAYING if self.program is not None else rp.RuntimeState.STOPPED

    def packages_sent(self) -> int:
        with self.lock:
            return sum(c.sent for c in self._clients)

    # ----------------------------------------------------------------------------------- servers
    def _accept_loop(self, srv: socket.socket, handler: Any) -> None:
        while not self._stop.is_set():
            try:
                sock, peer = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if peer[0] != "127.0.0.1":  # loopback only, even if bound otherwise
                sock.close()
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            # a client that stops reading is dropped after 1 s instead of stalling the control loop
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, struct.pack("ll", 1, 0))
            self._spawn(handler, sock, peer, name=f"ur-emu-{handler.__name__}-{peer[1]}")

    def _serve_rtde(self, sock: socket.socket, peer: tuple[str, int]) -> None:
        c = _RtdeClient(sock, peer)
        with self.lock:
            self._clients.append(c)
        try:
            while not self._stop.is_set() and c.alive:
                try:
                    ptype, payload = rp.read_packet(sock)
                except DecodeError as exc:
                    self._client_error(c, str(exc))
                    continue
                try:
                    self._rtde_request(c, ptype, payload)
                except (DecodeError, ValueError, struct.error) as exc:
                    self._client_error(c, str(exc))
        except OSError:
            pass
        finally:
            c.alive = False
            with self.lock:
                if c in self._clients:
                    self._clients.remove(c)
                for k in [k for k, v in self._input_owner.items() if v is c]:
                    del self._input_owner[k]
            sock.close()

    def _client_error(self, c: _RtdeClient, msg: str) -> None:
        self.decode_errors.append(msg)
        log.warning("emulator: bad RTDE packet from %s: %s", c.peer, msg)
        try:
            c.send(rp.pack(rp.PacketType.TEXT_MESSAGE, rp.encode_text_message(msg, "RTDE", rp.MessageLevel.ERROR)))
        except OSError:
            pass

    def _rtde_request(self, c: _RtdeClient, ptype: int, payload: bytes) -> None:
        T = rp.PacketType
        if ptype == T.REQUEST_PROTOCOL_VERSION:
            v = rp.decode_protocol_version(payload)
            ok = v == 2
            if ok:
                c.version = v
            c.send(rp.pack(T.REQUEST_PROTOCOL_VERSION, rp.encode_u8(int(ok))))
        elif ptype == T.GET_URCONTROL_VERSION:
            ver = (5, 11, 0, 108249) if self.rate_hz == 500.0 else (3, 15, 7, 106331)
            c.send(rp.pack(T.GET_URCONTROL_VERSION, rp.encode_urcontrol_version(*ver)))
        elif ptype == T.CONTROL_PACKAGE_SETUP_OUTPUTS:
            if c.version != 2:
                raise DecodeError("CONTROL_PACKAGE_SETUP_OUTPUTS before protocol version 2 was negotiated")
            freq, names = rp.decode_setup_outputs(payload)
            types = [rp.OUTPUT_VARIABLES.get(n, "NOT_FOUND") for n in names]
            ok = "NOT_FOUND" not in types and 0.0 < freq <= self.rate_hz
            if not 0.0 < freq <= self.rate_hz:
                c.send(rp.pack(T.TEXT_MESSAGE, rp.encode_text_message(
                    f"output frequency {freq:g} Hz: expected 0 < f <= {self.rate_hz:g}", "RTDE",
                    rp.MessageLevel.ERROR)))
            if ok:
                c.output, c.period = rp.Recipe(1, tuple(names), tuple(types)), 1.0 / freq
            c.send(rp.pack(T.CONTROL_PACKAGE_SETUP_OUTPUTS, rp.encode_setup_reply(1 if ok else 0, types)))
        elif ptype == T.CONTROL_PACKAGE_SETUP_INPUTS:
            names = rp.decode_setup_inputs(payload)
            with self.lock:
                types = []
                for n in names:
                    owner = self._input_owner.get(n)
                    types.append("NOT_FOUND" if n not in rp.INPUT_VARIABLES else
                                 "IN_USE" if owner is not None and owner is not c else rp.INPUT_VARIABLES[n])
                ok = all(t in rp.TYPE_FORMATS for t in types)
                rid = 0
                if ok:
                    rid = len(c.inputs) + 1
                    c.inputs[rid] = rp.Recipe(rid, tuple(names), tuple(types))
                    for n in names:
                        self._input_owner[n] = c
            c.send(rp.pack(T.CONTROL_PACKAGE_SETUP_INPUTS, rp.encode_setup_reply(rid, types)))
        elif ptype == T.CONTROL_PACKAGE_START:
            ok = c.output is not None
            if ok:
                c.next_due = time.monotonic()
                c.started = True
            c.send(rp.pack(T.CONTROL_PACKAGE_START, rp.encode_u8(int(ok))))
        elif ptype == T.CONTROL_PACKAGE_PAUSE:
            c.started = False
            c.send(rp.pack(T.CONTROL_PACKAGE_PAUSE, rp.encode_u8(1)))
        elif ptype == T.DATA_PACKAGE:
            if not payload:
                raise DecodeError("DATA_PACKAGE: expected an input recipe id, got an empty payload")
            recipe = c.inputs.get(payload[0])
            if recipe is None:
                raise DecodeError(f"DATA_PACKAGE of recipe {payload[0]}: expected one of the input recipes "
                                  f"{sorted(c.inputs)} set up on this connection")
            self._apply_inputs(recipe.decode(payload))
        elif ptype == T.TEXT_MESSAGE:
            pass  # clients may send messages; the controller logs them
        else:
            raise DecodeError(f"{rp.type_name(ptype)} is not a request a client sends")

    def _apply_inputs(self, values: dict[str, Any]) -> None:
        with self.lock:
            self.inputs_received += 1
            mask = values.get("speed_slider_mask")
            for n, v in values.items():
                if n.startswith("input_int_register_"):
                    self.int_in[int(n.rsplit("_", 1)[1])] = v
                elif n.startswith("input_double_register_"):
                    self.double_in[int(n.rsplit("_", 1)[1])] = v
            if mask == 1 and "speed_slider_fraction" in values:
                self.model.speed_fraction = float(np.clip(values["speed_slider_fraction"], 0.0, 1.0))

    def _serve_script(self, sock: socket.socket, peer: tuple[str, int]) -> None:
        with self.lock:
            self._other_socks.append(sock)
        buf = ""
        try:
            while not self._stop.is_set():
                data = sock.recv(65536)
                if not data:
                    break
                buf += data.decode("utf-8", errors="replace")
                while "\n" in buf:
                    # take the shortest prefix of whole lines that forms a complete unit
                    lines = buf.split("\n")
                    for k in range(1, len(lines)):
                        unit = "\n".join(lines[:k])
                        if program_complete(unit):
                            buf = "\n".join(lines[k:])
                            self._load_program(unit)
                            break
                    else:
                        break
        except OSError:
            pass
        finally:
            with self.lock:
                if sock in self._other_socks:
                    self._other_socks.remove(sock)
            sock.close()

    def _load_program(self, text: str) -> None:
        try:
            name, stmts = parse_program(text)
        except ScriptError as exc:
            self.script_errors.append(str(exc))
            self._broadcast_text(f"URScript compile error: {exc}", rp.MessageLevel.ERROR)
            return
        with self.lock:
            self.scripts.append(name)
            if self.safety_mode != rp.SafetyMode.NORMAL:
                msg = f"program {name} refused: robot is in {self.safety_mode.name}"
                self.script_errors.append(msg)
                self._broadcast_text(msg, rp.MessageLevel.ERROR)
                return
            self.program = _Program(name, stmts)  # a new program replaces the running one

    def _serve_dashboard(self, sock: socket.socket, peer: tuple[str, int]) -> None:
        with self.lock:
            self._other_socks.append(sock)
        f = sock.makefile("rwb", buffering=0)
        try:
            f.write(b"Connected: Universal Robots Dashboard Server\n")
            for raw in f:
                cmd = raw.decode("utf-8", errors="replace").strip()
                if not cmd:
                    continue
                reply = self._dashboard(cmd)
                self.dashboard_log.append((cmd, reply))
                f.write(reply.encode() + b"\n")
                if cmd == "quit":
                    break
        except OSError:
            pass
        finally:
            f.close()
            sock.close()

    def _dashboard(self, cmd: str) -> str:
        with self.lock:
            c = cmd.lower()
            if c == "unlock protective stop":
                if self.safety_mode != rp.SafetyMode.PROTECTIVE_STOP:
                    return "Protective stop releasing"
                assert self.protective_since is not None
                if time.monotonic() - self.protective_since < self.unlock_delay_s:
                    return ("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of "
                            "protective stop before unlocking")
                self.safety_mode = rp.SafetyMode.NORMAL
                self.protective_since = None
                return "Protective stop releasing"
            if c == "close safety popup":
                self.popup = False
                return "closing safety popup"
            if c == "close popup":
                return "closing popup"
            if c == "safetymode":
                return f"Safetymode: {self.safety_mode.name}"
            if c == "safetystatus":
                return f"Safetystatus: {self.safety_mode.name}"
            if c == "robotmode":
                return f"Robotmode: {self.robot_mode.name}"
            if c == "programstate":
                return f"{self.runtime_state.name} {self.program.name if self.program else '<unnamed>'}"
            if c == "running":
                return f"Program running: {str(self.program is not None).lower()}"
            if c == "stop":
                self.program = None
                self.model.stop(4.0)
                return "Stopped"
            if c == "quit":
                return "Disconnected"
            return f"could not understand: '{cmd}'"

    def _broadcast_text(self, msg: str, level: rp.MessageLevel) -> None:
        log.info("emulator: %s", msg)
        self._inject.append(rp.pack(rp.PacketType.TEXT_MESSAGE, rp.encode_text_message(msg[:255], "Controller", level)))

    # ------------------------------------------------------------------------------ control loop
    def _control_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            # catch up after a stall of the host machine (so rates hold on average), unless it was long
            if now - next_t > 0.5:
                next_t = now
            while next_t <= now:
                self._cycle(next_t)
                next_t += self.dt
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _cycle(self, t: float) -> None:
        with self.lock:
            if self.program is not None:
                try:
                    self._run_program(self.program)
                except (ScriptError, ValueError, TypeError, IndexError, OverflowError) as exc:
                    self.script_errors.append(f"{self.program.name}: {exc}")
                    self._broadcast_text(f"runtime error in {self.program.name}: {exc}", rp.MessageLevel.ERROR)
                    self.program = None
                    self.model.stop(4.0)
            self.model.step(self.dt)
            clients = [c for c in self._clients if c.started and c.output is not None]
            due = [c for c in clients if t >= c.next_due - 1e-9]
            values = self._outputs(t, {n for c in due for n in c.output.names}) if due else {}  # type: ignore[union-attr]
        out = []
        while self._inject:
            out.append(self._inject.popleft())
        for c in clients:
            try:
                for raw in out:
                    c.send(raw)
                if t >= c.next_due - 1e-9:
                    assert c.output is not None
                    c.send(rp.pack(rp.PacketType.DATA_PACKAGE, c.output.encode(values)))
                    c.sent += 1
                    c.next_due += c.period
                    if t - c.next_due > 0.5:
                        c.next_due = t
            except OSError:  # it stopped reading or went away: drop it (its handler cleans up)
                c.alive = c.started = False
                try:
                    c.sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def _outputs(self, t: float, names: set[str]) -> dict[str, Any]:
        """The values of the output variables ``names`` at this cycle."""
        m = self.model
        out: dict[str, Any] = {
            "timestamp": t - self.started_at, "target_q": tuple(m.q), "target_qd": tuple(m.qd),
            "actual_q": tuple(m.q), "actual_qd": tuple(m.qd), "actual_TCP_speed": (0.0,) * 6,
            "target_speed_fraction": m.speed_fraction, "speed_scaling": m.speed_fraction,
            "robot_mode": int(self.robot_mode), "safety_mode": int(self.safety_mode),
            "runtime_state": int(self.runtime_state),
        }
        if names & {"target_moment", "actual_current"}:
            tau = self._dyn.moments(m.q, m.qd, m.qdd)
            out["target_moment"], out["actual_current"] = tuple(tau), tuple(tau / TORQUE_CONSTANT)
        if "actual_TCP_pose" in names:
            out["actual_TCP_pose"] = tuple(pose_vector(ur10_fk(m.q)))
        banks = {"output_int_register_": self.int_out, "output_double_register_": self.double_out,
                 "input_int_register_": self.int_in, "input_double_register_": self.double_in}
        for n in names:
            if n.endswith(tuple("0123456789")) and "_register_" in n:
                prefix, _, idx = n.rpartition("_")
                bank = banks[prefix + "_"]
                out[n] = int(bank[int(idx)]) if "int" in prefix else float(bank[int(idx)])
        return out

    # ------------------------------------------------------------------------- program execution
    def _run_program(self, p: _Program) -> None:
        """Execute one controller cycle of ``p``.

        A ``while True:`` loop runs its body once per cycle; its motion calls are idempotent (servoj sets
        the target, movej starts a move unless already under way, stopj brakes). Straight-line programs
        run statement by statement, waiting on blocking calls (movej, stopj, sleep) across cycles.
        """
        while p.pc < len(p.stmts):
            st = p.stmts[p.pc]
            if st.kind == "while":
                self._exec_block(p, st.body, loop=True)
                return
            if p.blocking is not None:
                if not self._blocking_done(p):
                    return
                p.blocking = None
                p.pc += 1
                continue
            blocked = self._exec(p, st, loop=False)
            if blocked:
                return
            p.pc += 1
        self.program = None  # finished

    def _exec_block(self, p: _Program, stmts: list[Stmt], loop: bool) -> None:
        for st in stmts:
            self._exec(p, st, loop)
            if self.program is not p:
                return

    def _exec(self, p: _Program, st: Stmt, loop: bool) -> bool:
        """Run one statement; True when a straight-line program must wait on it."""
        if st.kind == "assign":
            p.vars[st.target] = self._eval(p, st.expr, st.line)
            return False
        if st.kind == "if":
            for cond, body in st.branches:
                if cond is None or self._eval(p, cond, st.line):
                    self._exec_block(p, body, loop=True)  # calls inside a branch never block
                    break
            return False
        if st.kind == "while":
            raise ScriptError(f"line {st.line}: nested loops are not supported")
        return self._call(p, st, loop)

    def _call(self, p: _Program, st: Stmt, loop: bool) -> bool:
        call = st.expr
        assert isinstance(call, ast.Call) and isinstance(call.func, ast.Name)
        fn = call.func.id
        args = [self._eval(p, a, st.line) for a in call.args]
        kw = {k.arg: self._eval(p, k.value, st.line) for k in call.keywords}

        def arg(i: int, name: str, default: Any = None) -> Any:
            if name in kw:
                return kw[name]
            if i < len(args):
                return args[i]
            if default is None:
                raise ScriptError(f"line {st.line}: {fn}() needs its argument {name!r}")
            return default

        motion_ok = self.safety_mode == rp.SafetyMode.NORMAL
        m = self.model
        if fn == "write_output_integer_register":
            self.int_out[int(arg(0, "address"))] = int(arg(1, "value"))
        elif fn == "write_output_float_register":
            self.double_out[int(arg(0, "address"))] = float(arg(1, "value"))
        elif fn in ("sync", "textmsg"):
            if fn == "textmsg":
                self.messages.append(" ".join(str(a) for a in args))
        elif fn == "sleep":
            if not loop:
                p.blocking = ("sleep", time.monotonic() + float(arg(0, "t")))
                return True
        elif fn == "servoj":
            q = self._joint_vector(arg(0, "q"), st.line)
            t = float(arg(3, "t", 0.002))
            if motion_ok and m.mode != "freedrive":
                m.servo(q, t)
        elif fn == "movej":
            q = self._joint_vector(arg(0, "q"), st.line)
            if motion_ok and m.mode != "freedrive":
                m.movej(q, float(arg(1, "a", 1.4)), float(arg(2, "v", 1.05)))
                if not loop:
                    p.blocking = ("movej", q)
                    return True
        elif fn == "stopj":
            m.stop(float(arg(0, "a")))
            if not loop:
                p.blocking = ("stopj", None)
                return True
        elif fn == "freedrive_mode":
            if motion_ok:
                m.freedrive(True)
        elif fn == "end_freedrive_mode":
            m.freedrive(False)
        elif fn == "protective_stop":
            self.trigger_protective_stop("protective_stop() called by the program")
        else:  # parse_program only lets known functions through
            raise ScriptError(f"line {st.line}: unknown function {fn}()")
        return False

    def _blocking_done(self, p: _Program) -> bool:
        assert p.blocking is not None
        what, arg = p.blocking
        if what == "sleep":
            return time.monotonic() >= arg
        if what == "movej":
            return self.model.movej_done(arg) or self.model.mode not in ("movej",)
        return self.model.mode not in ("stopping", "servo", "movej")

    @staticmethod
    def _joint_vector(v: Any, line: int) -> np.ndarray:
        q = np.asarray(v, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ScriptError(f"line {line}: expected 6 finite joint positions, got {v!r}")
        return q

    def _eval(self, p: _Program, node: ast.expr | None, line: int) -> Any:
        if node is None:
            raise ScriptError(f"line {line}: missing expression")
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.Name):
            if node.id in ("True", "False"):
                return node.id == "True"
            if node.id not in p.vars:
                raise ScriptError(f"line {line}: variable {node.id!r} is used before it is assigned")
            return p.vars[node.id]
        if isinstance(node, ast.List):
            return [self._eval(p, e, line) for e in node.elts]
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            return -self._eval(p, node.operand, line)
        if isinstance(node, ast.Compare) and len(node.ops) == 1:
            a, b = self._eval(p, node.left, line), self._eval(p, node.comparators[0], line)
            return (a == b) if isinstance(node.ops[0], ast.Eq) else (a != b)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in READ_FUNCS:
            if len(node.args) != 1:
                raise ScriptError(f"line {line}: {node.func.id}() takes one register address")
            i = int(self._eval(p, node.args[0], line))
            if not 0 <= i < 48:
                raise ScriptError(f"line {line}: register {i} out of range 0-47")
            return int(self.int_in[i]) if node.func.id == "read_input_integer_register" else float(self.double_in[i])
        raise ScriptError(f"line {line}: cannot evaluate {ast.dump(node)[:60]}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m drivers.arm.ur_emulator",
                                 description="A UR10 controller emulator on 127.0.0.1 (RTDE, script, dashboard).")
    ap.add_argument("--port-base", type=int, default=0,
                    help="RTDE on BASE+4, script on BASE+2, dashboard on BASE-1 (30000 gives the UR ports); "
                         "0 picks free ports")
    ap.add_argument("--rate-hz", type=float, default=500.0, help="controller rate: 500 (e-Series) or 125 (CB3)")
    ap.add_argument("--unlock-delay-s", type=float, default=5.0, help="time before a protective stop can be unlocked")
    a = ap.parse_args(argv)
    if a.port_base and not (1 <= a.port_base - 1 and a.port_base + 4 <= 65535):
        ap.error("--port-base must leave BASE-1 .. BASE+4 within 1-65535")
    ports = (a.port_base + 4, a.port_base + 2, a.port_base - 1) if a.port_base else (0, 0, 0)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    emu = UrEmulator(rtde_port=ports[0], script_port=ports[1], dashboard_port=ports[2], rate_hz=a.rate_hz,
                     unlock_delay_s=a.unlock_delay_s)
    with emu:
        print(f"UR10 emulator on 127.0.0.1: RTDE {emu.ports['rtde']}, script {emu.ports['script']}, "
              f"dashboard {emu.ports['dashboard']}\n  address: {emu.address}\n  Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
