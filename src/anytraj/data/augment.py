"""Image augmentations in plain numpy, with the randomness passed in (no torchvision here).

`random_shift` moves the image content by whole pixels and returns the shift, so that the
same shift can be applied to point coordinates: a point at normalized (x, y) in the input is
at (x + dx / W, y + dy / H) in the output.
"""

from __future__ import annotations

import numpy as np


def random_shift(image: np.ndarray, pad: int, rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    """DrQ-style RandomShift: replicate-pad by `pad` px, crop back at a random offset.

    image (..., H, W, C) -> (shifted image (..., H, W, C), dx, dy) with content moved by (dx, dy) pixels
    (positive dx: to the right, positive dy: down); every leading frame moves the same way. Done by
    indexing with clamped rows and columns (what edge padding then cropping picks), in the input's dtype:
    uint8 frames shift 4x cheaper than float ones.
    """
    if pad <= 0:
        return image, 0, 0
    H, W = image.shape[-3:-1]
    ox, oy = (int(v) for v in rng.integers(0, 2 * pad + 1, size=2))  # crop origin in the padded image
    # Crop pixel (i, j) is padded (i + oy, j + ox), input (i + oy - pad, j + ox - pad) clamped to the image.
    rows = np.clip(np.arange(H) + oy - pad, 0, H - 1)
    cols = np.clip(np.arange(W) + ox - pad, 0, W - 1)
    return image.take(rows, axis=-3).take(cols, axis=-2), pad - ox, pad - oy


LUMA = np.array([0.299, 0.587, 0.114])  # the gray a saturation change pulls towards


def jitter_affine(
    image: np.ndarray,
    rng: np.random.Generator,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.05,
    input_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """ColorJitter's draw for `image` (..., 3), whose values times `input_scale` lie in [0, 1] (1/255 for
    uint8 frames): (linear (3, 3), offset (3,)) float32 such that pixel @ linear + offset, clipped to [0, 1],
    is the jittered pixel. Factors drawn from `rng` in the order brightness, contrast, saturation, hue; one
    draw for the whole array (the frames of a history change alike).

    Each factor is affine in RGB (brightness scales, contrast pulls towards the brightened image's mean,
    saturation towards each pixel's gray, hue rotates about the gray axis), so they compose to one matrix and
    offset, applied in one pass and clipped once: the sequential definition to float rounding
    (tests/test_track_windows.py), several passes over the frames fewer."""
    b = rng.uniform(1 - brightness, 1 + brightness)
    c = rng.uniform(1 - contrast, 1 + contrast)
    s = rng.uniform(1 - saturation, 1 + saturation)
    matrix = s * np.eye(3) + (1 - s) * np.outer(LUMA, np.ones(3))  # pixel (row) @ matrix: saturation
    if hue > 0:
        matrix = matrix @ _hue_rotation(rng.uniform(-hue, hue)).T
    mean = b * input_scale * float(image.mean())
    offset = (1 - c) * mean * matrix.sum(axis=0)  # the constant (1 - c) * mean of every channel, through matrix
    return ((c * b * input_scale) * matrix).astype(np.float32), offset.astype(np.float32)


def planar_float(frames: np.ndarray, affine: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """uint8 frames (..., H, W, 3) -> float32 (..., 3, H, W) in [0, 1], the networks' layout: `/ 255`, or
    with `affine` (`jitter_affine(frames, rng, input_scale=1 / 255)`) jittered on the way, in one pass."""
    *lead, H, W, C = frames.shape
    pixels = frames.reshape(-1, H * W, C).astype(np.float32)  # (N, HW, 3)
    if affine is None:
        out = np.ascontiguousarray(pixels.transpose(0, 2, 1)) / 255.0
    else:
        linear, offset = affine
        out = np.matmul(linear.T, pixels.transpose(0, 2, 1))  # (N, 3, HW): BLAS reads the transposed view
        out += offset[None, :, None]
        np.clip(out, 0.0, 1.0, out=out)
    return out.reshape(*lead, C, H, W)


def color_jitter(image: np.ndarray, rng: np.random.Generator, **factors: float) -> np.ndarray:
    """ColorJitter on RGB images (..., 3) (see `jitter_affine` for `factors`): float32 (..., 3) in [0, 1]."""
    linear, offset = jitter_affine(image, rng, **factors)
    flat = image.reshape(-1, 3).astype(np.float32)
    return np.clip(flat @ linear + offset, 0.0, 1.0).reshape(image.shape)


def _hue_rotation(turns: float) -> np.ndarray:
    """(3, 3) rotation by `turns` of a full circle about the gray axis in RGB space (column convention)."""
    angle = 2 * np.pi * turns
    axis = np.ones(3) / np.sqrt(3)
    cos, sin = np.cos(angle), np.sin(angle)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return cos * np.eye(3) + sin * cross + (1 - cos) * np.outer(axis, axis)
