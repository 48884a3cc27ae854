"""``python -m drivers.arm.ur_emulator``: the UR10 controller emulator on loopback."""

from drivers.arm.ur_emulator.cli import main

main()
