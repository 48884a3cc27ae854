"""Position-based visual servoing loop of Eq. 15-17 around an abstract camera "plant".

The loop only needs two things from the world: *grab a frame* from the servoing camera and *move the
camera by a displacement expressed in its current frame*. :class:`EyeInHandScenePlant` does that with the
MuJoCo test scene (the commanded displacement plus actuation noise, Eq. 16); in the cell, a plant built
from the planning service moves the arm (see ``services.vision.main``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.vision import se3
from services.vision.locate import Location, locate_object
from services.vision.stereo_model import ObjectModel
from shared.errors import NotConverged, ValidationFailed


class CameraPlant(Protocol):
    """What the servoing loop needs from a camera that can be moved."""

    def grab(self) -> np.ndarray:
        """The current image of the servoing camera (RGB uint8)."""

    def move(self, c_T_target: np.ndarray) -> None:
        """Move the camera by ``c_T_target`` (pose of the target camera frame in the current camera frame)."""


@dataclass
class ServoStep:
    trans_m: float
    rot_deg: float
    n_inliers: int
    rms_px: float


@dataclass
class ServoResult:
    converged: bool
    iterations: int  # robot movements commanded
    residual_m: float  # last measured residual (Eq. 17)
    residual_deg: float
    steps: list[ServoStep] = field(default_factory=list)
    last: Location | None = None


def clamp_step(T: np.ndarray, max_trans_m: float, max_rot_deg: float) -> np.ndarray:
    """Scale a displacement down (translation and rotation by the same factor) to the step limits."""
    t, r = se3.magnitude(T)
    s = min(1.0, max_trans_m / t if t > 0 else 1.0, max_rot_deg / r if r > 0 else 1.0)
    if s >= 1.0:
        return T
    rvec, tvec = se3.to_rvec(T)
    return se3.from_rvec(rvec * s, tvec * s)


def servo(plant: CameraPlant, model: ObjectModel, K: np.ndarray, tol_m: float = 1e-3, tol_deg: float = 0.2,
          max_iter: int = 12, max_step_m: float = 0.15, max_step_deg: float = 20.0,
          locate: Callable[..., Location] = locate_object, raise_on_failure: bool = True,
          accept_frac: float = 0.5) -> ServoResult:
    """Look, compute Eq. 15, move, until the residual satisfies Eq. 17 (``tol_m`` and ``tol_deg``).

    The measured residual carries the pose estimate's own error (about 0.3 mm / 0.04 deg here), so the
    loop accepts a measured residual within ``accept_frac`` of the tolerance; that keeps the *true*
    residual inside the tolerance at the cost of an occasional extra move.
    """
    if not 0 < accept_frac <= 1:
        raise ValidationFailed(f"expected accept_frac in (0, 1], got {accept_frac}")
    if tol_m <= 0 or tol_deg <= 0 or max_iter < 1:
        raise ValidationFailed(f"expected positive tolerances and max_iter >= 1, got {tol_m}, {tol_deg}, {max_iter}")
    steps: list[ServoStep] = []
    loc: Location | None = None
    for it in range(max_iter + 1):
        loc = locate(plant.grab(), K, model)
        t, r = loc.residual
        steps.append(ServoStep(t, r, loc.n_inliers, loc.rms_px))
        if t <= tol_m * accept_frac and r <= tol_deg * accept_frac:
            return ServoResult(True, it, t, r, steps, loc)
        if it == max_iter:
            break
        plant.move(clamp_step(loc.c_T_cd, max_step_m, max_step_deg))
    t, r = steps[-1].trans_m, steps[-1].rot_deg
    if raise_on_failure:
        raise NotConverged(f"expected the residual within {tol_m * 1e3:.1f} mm / {tol_deg:.2f} deg after {max_iter} moves, "
                           f"still {t * 1e3:.2f} mm / {r:.3f} deg", iterations=max_iter, residual_m=t, residual_deg=r)
    return ServoResult(False, max_iter, t, r, steps, loc)


class EyeInHandScenePlant:
    """The test scene's stereo rig as an eye-in-hand camera; moves carry actuation noise (Eq. 16).

    The executed displacement is the commanded one followed by a random error whose size is
    ``noise_frac`` of the commanded step plus a floor (``noise_floor_m``, ``noise_floor_deg``).
    """

    def __init__(self, scene: object, noise_frac: float = 0.03, noise_floor_m: float = 1e-4,
                 noise_floor_deg: float = 0.02, seed: int = 0, camera: str = "left") -> None:
        self.scene, self.camera = scene, camera
        self.noise_frac, self.floor_m, self.floor_deg = noise_frac, noise_floor_m, noise_floor_deg
        self.rng = np.random.default_rng(seed)
        self.moves = 0

    def grab(self) -> np.ndarray:
        return self.scene.render(self.camera)  # type: ignore[attr-defined]

    def move(self, c_T_target: np.ndarray) -> None:
        t, r = se3.magnitude(c_T_target)
        noise = se3.random_displacement(self.rng, self.noise_frac * t + self.floor_m, self.noise_frac * r + self.floor_deg)
        self.scene.set_rig_pose(self.scene.rig_pose() @ c_T_target @ noise)  # type: ignore[attr-defined]
        self.moves += 1
