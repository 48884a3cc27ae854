"""Procedural textures for the door and the module, so that FAST/ORB find keypoints on them.

The images are deterministic (fixed seeds) and written once into ``drivers/sim/assets/``; the vision
engineer's tests can rely on the same pattern every run.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

ASSETS = Path(__file__).resolve().parent / "assets"


def _pattern(seed: int, size: tuple[int, int], base: tuple[int, int, int]) -> np.ndarray:
    """Rectangles, triangles, circles and line segments in contrasting colours on a tinted background."""
    h, w = size
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = base
    # a faint large-scale grid so there are straight edges at many places
    for x in range(0, w, w // 8):
        cv2.line(img, (x, 0), (x, h - 1), tuple(int(c * 0.8) for c in base), 2)
    for y in range(0, h, h // 8):
        cv2.line(img, (0, y), (w - 1, y), tuple(int(c * 0.8) for c in base), 2)
    for _ in range(70):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(0, 4)
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        s = int(rng.integers(w // 40, w // 10))
        if kind == 0:
            cv2.rectangle(img, (cx - s, cy - s // 2), (cx + s, cy + s // 2), color, -1)
        elif kind == 1:
            pts = np.array([[cx, cy - s], [cx - s, cy + s], [cx + s, cy + int(rng.integers(-s, s))]], np.int32)
            cv2.fillPoly(img, [pts], color)
        elif kind == 2:
            cv2.circle(img, (cx, cy), s // 2, color, -1)
        else:
            cv2.line(img, (cx, cy), (cx + int(rng.integers(-3 * s, 3 * s)), cy + int(rng.integers(-3 * s, 3 * s))),
                     color, 3)
    # a checker block in one corner: strong, repeatable corners
    cs = w // 32
    for i in range(4):
        for j in range(4):
            if (i + j) % 2 == 0:
                cv2.rectangle(img, (j * cs + cs, i * cs + cs), (j * cs + 2 * cs, i * cs + 2 * cs), (15, 15, 15), -1)
    return img


def texture_path(name: str) -> Path:
    """Path of texture ``name`` ("door" or "module"), generated on first use."""
    specs = {"door": (11, (512, 704), (170, 175, 185)), "module": (23, (256, 384), (70, 110, 160))}
    if name not in specs:
        raise KeyError(f"expected a texture name in {sorted(specs)}, got {name!r}")
    path = ASSETS / f"{name}_texture.png"
    if not path.exists():
        seed, size, base = specs[name]
        ASSETS.mkdir(parents=True, exist_ok=True)
        img = _pattern(seed, size, base)
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return path
