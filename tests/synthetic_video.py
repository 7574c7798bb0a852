"""A synthetic video with known sub-pixel motion, shared by the LK and sampling tests.

A smoothed-noise square moves at a constant velocity over a static smoothed-noise background,
rendered at 4x resolution and area-downsampled (so sub-pixel motion is rendered exactly).
"""

from __future__ import annotations

import cv2
import numpy as np

SIZE = 128
SQUARE = 40  # px


def moving_square_video(
    start: np.ndarray, vel: np.ndarray, T: int, seed: int = 0, sensor_noise: float = 0.0, colored: bool = False
) -> np.ndarray:
    """(T, 128, 128, 3) uint8. `sensor_noise`: std of added gray-level noise; `colored`: channels
    (g, 0.8 g, 255 - g) instead of gray repeated."""
    ss = 4  # supersampling: motion in multiples of 1/ss px is an integer shift at this scale
    rng = np.random.default_rng(seed)

    def texture(side: int) -> np.ndarray:  # smoothed noise in [0, 1], sigma 1.5 px
        tex = cv2.GaussianBlur(rng.uniform(0, 1, (side * ss, side * ss)).astype(np.float32), (0, 0), 1.5 * ss)
        return (tex - tex.min()) / (tex.max() - tex.min())

    background, square = 0.1 + 0.8 * texture(SIZE), texture(SQUARE)
    frames = []
    for t in range(T):
        img = background.copy()
        x0, y0 = np.round((start + vel * t) * ss).astype(int)
        x1, y1 = x0 + SQUARE * ss, y0 + SQUARE * ss
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, SIZE * ss), min(y1, SIZE * ss)
        if cx1 > cx0 and cy1 > cy0:  # the square may leave the image
            img[cy0:cy1, cx0:cx1] = square[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
        small = cv2.resize(img, (SIZE, SIZE), interpolation=cv2.INTER_AREA) * 255
        if sensor_noise > 0:
            small = small + rng.normal(0, sensor_noise, small.shape)
        gray = np.clip(small, 0, 255)
        channels = [gray, 0.8 * gray, 255 - gray] if colored else [gray, gray, gray]
        frames.append(np.stack(channels, axis=-1).astype(np.uint8))
    return np.stack(frames)
