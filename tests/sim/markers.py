"""The red calibration marker of the sim cameras' tests, found in a rendered frame."""

from __future__ import annotations

import numpy as np


def marker_pixel(img: np.ndarray, background: np.ndarray, offset: float = 0.0) -> np.ndarray:
    """Centroid (u, v) of the red marker: the pixels that turned red against the frame without it, plus
    ``offset`` (0.5: the centroid of pixel areas; 0: of pixel indices, OpenCV's centres at integers)."""
    diff = np.abs(img.astype(int) - background.astype(int)).sum(axis=2)
    r, g, b = (img[..., i].astype(int) for i in range(3))
    mask = (diff > 60) & (r > g + 60) & (r > b + 60)
    assert mask.sum() > 3, "marker not visible"
    v, u = np.nonzero(mask)
    return np.array([u.mean() + offset, v.mean() + offset])
