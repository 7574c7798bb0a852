"""Pinhole camera geometry shared by envs and trackers.

Conventions (OpenCV): camera axes x right, y down, z forward; K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]
in pixels with pixel centres at integer + 0.5; extrinsics are camera-to-world 4x4 matrices.
MuJoCo cameras look along -z with y up: `mujoco_camera_to_world` converts.
"""

from __future__ import annotations

import numpy as np

# MuJoCo camera axes (x right, y up, looking along -z) -> OpenCV axes (x right, y down, z forward).
_MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
# Rotating the image by 180 degrees is the same as rolling the camera about its optical axis.
_ROLL_180 = np.diag([-1.0, -1.0, 1.0])


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(3, 3) K for a MuJoCo camera: fovy is vertical, pixels are square."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def mujoco_camera_to_world(cam_xpos: np.ndarray, cam_xmat: np.ndarray, rotate_180: bool = False) -> np.ndarray:
    """(4, 4) OpenCV camera-to-world pose from MuJoCo's `data.cam_xpos` (3,) and `cam_xmat` (9,)."""
    rotation = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ _MUJOCO_TO_OPENCV
    if rotate_180:
        rotation = rotation @ _ROLL_180
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = cam_xpos
    return pose


def world_to_camera(points: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 3) camera-frame points."""
    rotation, origin = camera_to_world[:3, :3], camera_to_world[:3, 3]
    return (np.asarray(points, dtype=np.float64) - origin) @ rotation


def project(points: np.ndarray, K: np.ndarray, camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points -> pixel coordinates (N, 2) (x, y; continuous) and depth (N,) along z."""
    cam = world_to_camera(points, camera_to_world)  # (N, 3)
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam[:, :2] / depth[:, None]) * np.diag(K)[:2] + K[:2, 2]
    return uv, depth


def unproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) with depth along z (N,) -> (N, 3) world points."""
    uv = np.asarray(uv, dtype=np.float64)
    xy = (uv - K[:2, 2]) / np.diag(K)[:2] * np.asarray(depth)[:, None]
    cam = np.concatenate([xy, np.asarray(depth, dtype=np.float64)[:, None]], axis=1)  # (N, 3)
    return cam @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]
