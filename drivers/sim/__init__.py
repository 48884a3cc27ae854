"""The simulated cell: one MuJoCo world per cell (world.py) that every sim backend attaches to.

MuJoCo picks its GL backend when first imported; offscreen rendering on CPU-only machines needs EGL, so
the package sets ``MUJOCO_GL=egl`` (unless the user chose another) before any submodule imports mujoco.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
