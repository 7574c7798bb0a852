"""Image augmentations in plain numpy, with the randomness passed in (no torchvision here).

`random_shift` moves the image content by whole pixels and returns the shift, so that the
same shift can be applied to point coordinates: a point at normalized (x, y) in the input is
at (x + dx / W, y + dy / H) in the output.
"""

from __future__ import annotations

import numpy as np


def random_shift(image: np.ndarray, pad: int, rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    """DrQ-style RandomShift: replicate-pad by `pad` px, crop back at a random offset.

    image (H, W, C) -> (shifted image (H, W, C), dx, dy) with content moved by (dx, dy) pixels
    (positive dx: to the right, positive dy: down).
    """
    if pad <= 0:
        return image, 0, 0
    H, W = image.shape[:2]
    padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    ox, oy = (int(v) for v in rng.integers(0, 2 * pad + 1, size=2))  # crop origin in the padded image
    crop = padded[oy : oy + H, ox : ox + W]
    # Input pixel (i, j) sits at padded (i + pad, j + pad) and at crop (i + pad - oy, j + pad - ox).
    return crop, pad - ox, pad - oy


def color_jitter(
    image: np.ndarray,
    rng: np.random.Generator,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.05,
) -> np.ndarray:
    """ColorJitter on a float RGB image (H, W, 3) in [0, 1]; factors drawn from `rng`."""
    out = image * rng.uniform(1 - brightness, 1 + brightness)
    mean = out.mean()
    out = (out - mean) * rng.uniform(1 - contrast, 1 + contrast) + mean
    gray = out @ np.array([0.299, 0.587, 0.114], dtype=out.dtype)
    out = (out - gray[..., None]) * rng.uniform(1 - saturation, 1 + saturation) + gray[..., None]
    if hue > 0:
        out = _rotate_hue(out, rng.uniform(-hue, hue))
    return np.clip(out, 0.0, 1.0)


def _rotate_hue(image: np.ndarray, turns: float) -> np.ndarray:
    """Rotate hue by `turns` of a full circle: a rotation about the gray axis in RGB space."""
    angle = 2 * np.pi * turns
    axis = np.ones(3) / np.sqrt(3)
    cos, sin = np.cos(angle), np.sin(angle)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = cos * np.eye(3) + sin * cross + (1 - cos) * np.outer(axis, axis)
    return image @ rotation.T.astype(image.dtype)
