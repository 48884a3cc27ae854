"""The URScript functions the emulated controller provides to programs (:mod:`.urscript` runs them).

``call`` runs a statement-level function (registers, ``servoj``, ``movej``, ``stopj``, freedrive, protective
stop, TCP and payload) and returns what its thread waits on (``servoj`` blocks for its ``t``, ``movej`` until
the move is done); ``value`` evaluates a function in an expression (input registers, joint positions, TCP).
A mixin of :class:`~drivers.arm.ur_emulator.emulator.UrEmulator`, whose state they read and write.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.arm import rtde_protocol as rp
from drivers.arm.ur_emulator.plant import matrix_from_pose, pose_vector, ur10_fk
from drivers.arm.ur_emulator.urscript import ScriptError, Wait

if TYPE_CHECKING:
    from drivers.arm.ur_emulator.emulator import UrEmulator


class ScriptBuiltins:
    """URScript's built-in functions, on the emulator's registers, plant and safety state."""

    def _cycles(self: UrEmulator, seconds: float) -> Wait:
        """A wait of ``seconds`` of controller time (at least one cycle)."""
        end = self.cycle + max(1, math.ceil(float(seconds) / self.dt - 1e-9))
        return lambda: self.cycle >= end

    def call(self: UrEmulator, fn: str, args: list[Any], kw: dict[str, Any], line: int) -> Wait | None:
        def arg(i: int, name: str, default: Any = None) -> Any:
            if name in kw:
                return kw[name]
            if i < len(args):
                return args[i]
            if default is None:
                raise ScriptError(f"line {line}: {fn}() needs its argument {name!r}")
            return default

        motion_ok = self.safety_mode == rp.SafetyMode.NORMAL and self.robot_mode == rp.RobotMode.RUNNING
        m = self.model
        if fn == "write_output_integer_register":
            self.int_out[self._reg(arg(0, "address"), 48, line)] = int(arg(1, "value"))
        elif fn == "write_output_float_register":
            self.double_out[self._reg(arg(0, "address"), 48, line)] = float(arg(1, "value"))
        elif fn == "write_output_boolean_register":
            self.bit_out[self._reg(arg(0, "address"), 128, line)] = bool(arg(1, "value"))
        elif fn == "textmsg":
            self.messages.append("".join(str(a) for a in args))
        elif fn == "sleep":
            return self._cycles(float(arg(0, "t")))
        elif fn == "servoj":
            q = self._joint_vector(arg(0, "q"), line)
            t = float(arg(3, "t", 0.002))
            if motion_ok and m.mode != "freedrive":
                m.servo(q, t)
            return self._cycles(t)  # servoj blocks its thread for t
        elif fn == "movej":
            q = self._joint_vector(arg(0, "q"), line)
            if motion_ok and m.mode != "freedrive":
                m.movej(q, float(arg(1, "a", 1.4)), float(arg(2, "v", 1.05)))
                return lambda: m.mode != "movej"  # movej blocks its thread until the move is done
        elif fn == "stopj":
            m.stop(float(arg(0, "a")))
            return lambda: m.mode != "stopping"
        elif fn == "freedrive_mode":
            if motion_ok:
                m.freedrive(True)
        elif fn == "end_freedrive_mode":
            m.freedrive(False)
        elif fn == "protective_stop":
            self.trigger_protective_stop("protective_stop() called by the program")
            return lambda: False  # the program has ended
        elif fn == "set_tcp":
            self.tcp_offset = [float(x) for x in self._vector(arg(0, "pose"), 6, line)]
            self.tcp_T = matrix_from_pose(self.tcp_offset)
        elif fn == "set_payload":
            self.payload_kg = float(arg(0, "m"))
            if len(args) > 1 or "cog" in kw:
                self.payload_cog = [float(x) for x in self._vector(arg(1, "cog"), 3, line)]
        elif fn in ("enter_critical", "exit_critical"):
            pass
        else:  # the parser only lets known functions through
            raise ScriptError(f"line {line}: unknown function {fn}()")
        return None

    def value(self: UrEmulator, fn: str, args: list[Any], line: int) -> Any:
        if fn in ("read_input_integer_register", "read_input_float_register", "read_input_boolean_register"):
            if len(args) != 1:
                raise ScriptError(f"line {line}: {fn}() takes one register address")
            if fn == "read_input_boolean_register":
                return bool(self.bit_in[self._reg(args[0], 128, line)])
            i = self._reg(args[0], 48, line)
            return int(self.int_in[i]) if fn == "read_input_integer_register" else float(self.double_in[i])
        if fn == "get_actual_joint_positions":
            return [float(x) for x in self.model.actual_q]
        if fn == "get_target_joint_positions":
            return [float(x) for x in self.model.q]
        if fn == "get_actual_tcp_pose":
            return pose_vector(ur10_fk(self.model.actual_q) @ self.tcp_T)
        raise ScriptError(f"line {line}: unknown function {fn}()")

    @staticmethod
    def _reg(i: Any, n: int, line: int) -> int:
        i = int(i)
        if not 0 <= i < n:
            raise ScriptError(f"line {line}: register {i} out of range 0-{n - 1}")
        return i

    @staticmethod
    def _vector(v: Any, n: int, line: int) -> list[float]:
        if not isinstance(v, list) or len(v) != n:
            raise ScriptError(f"line {line}: expected a list of {n} numbers, got {v!r}")
        return v

    @staticmethod
    def _joint_vector(v: Any, line: int) -> np.ndarray:
        q = np.asarray(v, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ScriptError(f"line {line}: expected 6 finite joint positions, got {v!r}")
        return q
