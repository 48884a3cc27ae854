"""Cameras of the shared world (``sim://camera/<name>``: left, right, depth, and the eye-in-hand pair
hand_left, hand_right of ``deploy/cell.toml``), rendered offscreen.

All render RGB and depth (the stereo pair's depth is ground truth the vision tests can use); K comes from
the model exactly as rendered and world_T_camera is the camera's pose in the state each frame was rendered
from (:meth:`drivers.sim.world.World.render_posed`): for a camera on the flange it follows the arm.
"""

from __future__ import annotations

import numpy as np

from drivers.camera.base import Camera, CameraFeatures
from drivers.sim.hub import SimBacked
from shared.errors import ConfigError


class SimCamera(SimBacked, Camera):
    address_form = "sim://camera/<left|right|depth|hand_left|hand_right>[?fps=15]"

    def _features(self) -> CameraFeatures:
        seg = self.address.segments
        cell = self.sim_cell
        if len(seg) != 2 or seg[1] not in cell.cameras:
            raise ConfigError(f"{self.address}: expected {self.address_form} with a camera of the cell "
                              f"({sorted(cell.cameras)})")
        spec = cell.cameras[seg[1]]
        return CameraFeatures(spec.name, spec.width, spec.height, True, True, self.options["fps"])

    def _connect(self) -> None:
        super()._connect()
        self._spec = self.world.camera_spec(self.features.name)

    def _grab(self, depth: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        w = self.world
        assert w is not None
        t = w.time
        img, T = w.render_posed(self.features.name, depth=depth)
        return img, self._spec.K, T, t

    def _grab_both(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        w = self.world
        assert w is not None
        t = w.time
        rgb, depth, T = w.render_rgbd_posed(self.features.name)  # one render pass for both
        return rgb, depth, self._spec.K, T, t
