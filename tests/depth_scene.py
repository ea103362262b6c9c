"""A synthetic depth scene with known geometry, shared by the depth tests (no simulator, no camera).

A camera 1 m above a table (z = 0) looks straight down; a 0.2 m x 0.2 m block stands on the table with its
top at z = 0.1. The crop box keeps only the block's top, so every point must come out at z = 0.1.
"""

from __future__ import annotations

import numpy as np

from lerobot_pocketdp3.camera import CameraCalibration
from lerobot_pocketdp3.pointcloud import CameraIntrinsics

H, W = 480, 640
BLOCK_TOP = 0.1
BLOCK_HALF = 0.1
BOX = (-0.3, -0.3, 0.05, 0.3, 0.3, 0.5)
# OpenCV camera axes (x right, y down, z forward) in the base frame for a camera looking down (-z),
# image right = +x, image down = -y.
ROT_OPENCV = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
CAM_POS = (0.0, 0.0, 1.0)


def calibration(depth_scale: float = 1e-3, width: int = W, height: int = H) -> CameraCalibration:
    intr = CameraIntrinsics.from_fovy(58.0, width=width, height=height)
    return CameraCalibration(intrinsics=intr, depth_scale=depth_scale, serial="test-0001", model="synthetic").with_pose(
        CAM_POS, ROT_OPENCV, "opencv"
    )


def depth_metres(
    calib: CameraCalibration | None = None,
    hole_fraction: float = 0.1,
    seed: int = 0,
    offset: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """(H, W) float32 metres: the table at 1 m, the block top at 0.9 m, some invalid (0) pixels; ``offset`` moves
    the camera by (dx, dy) in the base frame (still looking straight down from 1 m)."""
    calib = calib or calibration()
    i = calib.intrinsics
    v, u = np.meshgrid(np.arange(i.height), np.arange(i.width), indexing="ij")
    # A pixel sees x = (u - cx) d / fx, y = -(v - cy) d / fy (image down = -y) at depth d.
    d = np.full((i.height, i.width), 1.0, dtype=np.float64)
    top = 1.0 - BLOCK_TOP
    x, y = offset[0] + (u - i.cx) * top / i.fx, offset[1] - (v - i.cy) * top / i.fy
    on_block = (np.abs(x) <= BLOCK_HALF) & (np.abs(y) <= BLOCK_HALF)
    d[on_block] = top
    rng = np.random.default_rng(seed)
    d[rng.random(d.shape) < hole_fraction] = 0.0  # the "no measurement" pixels a real camera has
    return d.astype(np.float32)


def depth_raw(calib: CameraCalibration | None = None, **kwargs) -> np.ndarray:
    """(H, W, 1) uint16 raw units (depth / depth_scale), as a RealSense's read_depth() returns."""
    calib = calib or calibration()
    return np.round(depth_metres(calib, **kwargs) / calib.depth_scale).astype(np.uint16)[..., None]
