"""`flexcell emulate ...` as its own OS process for the tests: the first line it prints (an address or a
pty path) and its output when it is stopped."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def first_line(proc: subprocess.Popen, prefix: str | tuple[str, ...]) -> str:
    """The emulator's first stdout line (its address or path); log lines on stderr (merged here) are skipped."""
    assert proc.stdout is not None
    for _ in range(100):
        line = proc.stdout.readline()
        if not line:
            return ""
        if line.strip().startswith(prefix):
            return line.strip()
    return ""


class EmulatorProcess:
    """``flexcell emulate ARGS...``; ``first`` is the line it prints first that starts with ``expect``."""

    def __init__(self, *args: str, expect: str | tuple[str, ...] = ("rtde://", "/dev/")) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "shared.cli.main", "emulate", *args], cwd=ROOT, env=ENV,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.first = first_line(self.proc, expect)
        if not self.first:
            raise AssertionError(f"emulator {args} did not start: {self.close()}")

    def close(self) -> str:
        self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out or ""
