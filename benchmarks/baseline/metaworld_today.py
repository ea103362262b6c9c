"""FROZEN COPY (benchmarks/baseline): the render and point-cloud methods of
src/lerobot_pocketdp3/envs/metaworld.py's ``_Simulation`` as of commit 8f0f516, the baseline of the speed
benchmarks. :func:`patched_today` swaps them into the class for a ``with`` block. Do not edit.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np

from benchmarks.baseline.pointcloud_today import (
    DEFAULT_MIN_POINTS,
    crop_to_box,
    depth_to_world_points,
    sample_fixed_size,
)

_FAST_RENDER_OFF_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION")


def render(self, rgb: bool, depth: bool = True) -> tuple[np.ndarray | None, np.ndarray | None]:
    """RGB (H, W, 3) uint8 and metric depth (H, W) float32 of the current state, as asked."""
    r = self.renderer
    r.update_scene(self.env.data, camera=self.cam_id)
    if self.fast_render:
        for flag in _FAST_RENDER_OFF_FLAGS:
            r.scene.flags[getattr(self._mujoco.mjtRndFlag, flag)] = False
    image = r.render().copy() if rgb else None
    depth_image = None
    if depth:
        r.enable_depth_rendering()
        try:
            depth_image = r.render().copy()
        finally:
            r.disable_depth_rendering()
    return image, depth_image


def pointcloud(self, depth: np.ndarray) -> np.ndarray:
    """(H, W) depth -> (n_points, 3) float32."""
    points = depth_to_world_points(depth, self.intrinsics, self.camera_pose(), self.rays)
    cropped = crop_to_box(points, self.row.box)
    try:
        return sample_fixed_size(cropped, self.n_points, min_points=DEFAULT_MIN_POINTS, box=self.row.box)
    except ValueError as err:
        raise ValueError(f"task {self.row.name}, camera {self.row.camera.name}: {err}") from err


@contextlib.contextmanager
def patched_today() -> Iterator[None]:
    """Within the block, every MetaWorld point-cloud env renders and builds its cloud as on 8f0f516."""
    from lerobot_pocketdp3.envs import metaworld

    saved = metaworld._Simulation.render, metaworld._Simulation.pointcloud
    metaworld._Simulation.render, metaworld._Simulation.pointcloud = render, pointcloud
    try:
        yield
    finally:
        metaworld._Simulation.render, metaworld._Simulation.pointcloud = saved
