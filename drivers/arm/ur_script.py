"""The URScript control program the ``rtde://`` backend uploads (:mod:`drivers.arm.arm_rtde`), and its registers.

One program, in ur_rtde's design: it loops once per controller cycle, reads a command from
``input_int_register_B`` and a joint target from ``input_double_register_B..B+5`` (acceleration and velocity
in B+6 and B+7), runs ``servoj``, ``stopj``, ``movej`` (in a thread of its own), ``freedrive_mode`` or
``protective_stop``, and echoes the command in ``output_int_register_B`` and a per-session token in
``output_int_register_B+1``. :func:`send_script` delivers a program over the script interface (TCP 30002).
"""

from __future__ import annotations

from drivers.arm.ur_dashboard import open_tcp
from shared.errors import DeviceError

# command codes of the control script (input_int_register_0)
CMD_IDLE, CMD_SERVO, CMD_STOP, CMD_MOVEJ, CMD_FREEDRIVE, CMD_PROTECTIVE = 0, 1, 2, 3, 4, 5
CMD_NAMES = {CMD_IDLE: "idle", CMD_SERVO: "servo", CMD_STOP: "stop", CMD_MOVEJ: "movej", CMD_FREEDRIVE: "freedrive",
             CMD_PROTECTIVE: "protective_stop"}
# The registers of the control program, from the address's ``registers`` range (default 24-47, the upper
# range: fieldbus adapters -- EtherNet/IP, PROFINET, MODBUS -- own 0-23). With base B:
#   input_int_register_B: command; output_int_register_B: its echo; output_int_register_B+1: session token
#   input_double_register_B..B+5: joint target, B+6: acceleration (rad/s^2), B+7: velocity (rad/s)
INT_REG = 24
DBL_REG = 24
STOP_ACCEL = 4.0  # rad/s^2 on the leading axis (stopj)


def control_script(rate_hz: float, lookahead_s: float, gain: float, token: int, reg: int = INT_REG) -> str:
    """The URScript control program: one loop iteration per controller cycle, dispatching on the command.

    ``movej`` blocks the thread that runs it until the move is done (as on every UR controller), so it runs
    in its own thread: the loop goes on reading commands, and a stop (or a servo target, or a new movej
    target) kills that thread. ``last`` and ``mq`` tell a new movej command from the one already running.
    """
    q = "[" + ", ".join(f"read_input_float_register({reg + i})" for i in range(6)) + "]"
    acc, vel = f"read_input_float_register({reg + 6})", f"read_input_float_register({reg + 7})"
    echo = f"write_output_integer_register({reg}, "
    changed = " or ".join(f"q[{i}] != mq[{i}]" for i in range(6))
    return "\n".join([
        "def flexcell_control():",
        "  # flexcell rtde:// control program (drivers/arm/ur_script.py): command in",
        f"  # input_int_register_{reg}, joint target in input_double_register_{reg}..{reg + 5}",
        "  global moving = False",
        "  global move_thrd = 0",
        "  global mq = [0, 0, 0, 0, 0, 0]",
        "  global ma = 1.0",
        "  global mv = 1.0",
        "  global last = -1",
        "  thread move_thread():",
        "    movej(mq, a=ma, v=mv)",
        "    moving = False",
        "  end",
        f"  write_output_integer_register({reg + 1}, {token})",
        '  textmsg("flexcell_control started")',
        "  while True:",
        f"    cmd = read_input_integer_register({reg})",
        f"    if cmd != {CMD_MOVEJ} and moving:",
        "      kill move_thrd",
        "      moving = False",
        f"      if cmd != {CMD_SERVO}:",
        f"        stopj({STOP_ACCEL})",
        "      end",
        "    end",
        f"    if cmd == {CMD_SERVO}:",
        f"      q = {q}",
        f"      {echo}{CMD_SERVO})",
        f"      servoj(q, 0, 0, {1.0 / rate_hz:.6f}, {lookahead_s:.4f}, {gain:.1f})",
        f"    elif cmd == {CMD_STOP}:",
        f"      {echo}{CMD_STOP})",
        "      end_freedrive_mode()",
        f"      stopj({acc})",
        "      sync()",
        f"    elif cmd == {CMD_MOVEJ}:",
        f"      q = {q}",
        f"      {echo}{CMD_MOVEJ})",
        f"      if last != {CMD_MOVEJ} or {changed}:",
        "        if moving:",
        "          kill move_thrd",
        "        end",
        "        mq = q",
        f"        ma = {acc}",
        f"        mv = {vel}",
        "        moving = True",
        "        move_thrd = run move_thread()",
        "      end",
        "      sync()",
        f"    elif cmd == {CMD_FREEDRIVE}:",
        f"      {echo}{CMD_FREEDRIVE})",
        "      freedrive_mode()",
        "      sync()",
        f"    elif cmd == {CMD_PROTECTIVE}:",
        f"      {echo}{CMD_PROTECTIVE})",
        "      protective_stop()",
        "    else:",
        f"      {echo}{CMD_IDLE})",
        "      end_freedrive_mode()",
        "      sync()",
        "    end",
        "    last = cmd",
        "  end",
        "end",
        "",
    ])


def send_script(host: str, port: int, timeout_s: float, text: str, where: str) -> None:
    """Send a URScript program to the script interface; the controller runs it at once (replacing any other)."""
    s = open_tcp(host, port, timeout_s, f"{where}: script interface")
    try:
        s.sendall(text.encode())
    except OSError as exc:
        raise DeviceError(f"{where}: script {host}:{port}: could not send the program: {exc}") from exc
    finally:
        s.close()
