"""Depth image -> world-frame point cloud of a fixed size.

This module knows no simulator: it serves MuJoCo scenes (MetaWorld, Adroit, ...) and real depth
cameras alike. The settings that pick the stages' parameters and the one converter that runs them are
:class:`lerobot_pocketdp3.depth.PointCloudSettings` and :class:`lerobot_pocketdp3.depth.DepthToPointCloud`. The
stages are public so that a benchmark can time each one:

1. :func:`depth_to_world_points` back-projects a metric depth image (H, W) through pinhole
   intrinsics and a camera pose into world points (M, 3);
2. :func:`crop_to_box` keeps the points inside an axis-aligned workspace box;
3. :func:`sample_fixed_size` brings the survivors to exactly N points by farthest point sampling
   (``fpsample``), with the few-points rule below.

Conventions
-----------
* Depth is *metric depth along the optical axis* (what ``mujoco.Renderer`` returns in depth mode
  and what most depth cameras report), not the range along the ray. Non-finite and non-positive
  values mean "no measurement" and are dropped.
* Image row 0 is the *top* of the image, column 0 the left.
* The camera frame is MuJoCo's / OpenGL's: x to the right of the image, y up, and the camera looks
  along -z. A pixel (row v, column u) at depth d is therefore the camera-frame point
  ``((u - cx) * d / fx, -(v - cy) * d / fy, -d)``.
* The pose maps camera to world: ``p_world = rotation @ p_cam + position``. In MuJoCo this is
  ``data.cam_xpos[i]`` and ``data.cam_xmat[i].reshape(3, 3)`` (its columns are the camera axes).

Few-points rule
---------------
When K points survive the crop and K < N:

* K >= ``min_points``: all K points are kept and repeated cyclically until there are N (point
  ``i`` of the output is input point ``i mod K``). Repeating real points, rather than DP3's zero
  padding, invents no geometry: a max-pooling point encoder computes exactly the same feature for
  the repeated cloud as for the K points alone.
* K < ``min_points`` (in particular K = 0): :class:`ValueError` naming K, the minimum and the box,
  because such a frame almost certainly means a wrong camera pose or crop box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_MIN_POINTS",
    "CameraIntrinsics",
    "CameraPose",
    "CropBox",
    "DEPTH_UNITS",
    "BoxWindows",
    "camera_rays",
    "crop_to_box",
    "depth_in_metres",
    "depth_to_camera_points",
    "depth_to_world_points",
    "farthest_point_sampling",
    "sample_fixed_size",
    "stride_depth",
    "stride_intrinsics",
    "thin_points",
]

DEFAULT_MIN_POINTS = 32
"""Fewest points a crop may leave before :func:`sample_fixed_size` refuses the frame."""

FloatArray = NDArray[np.float32]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels for an image of ``height`` x ``width``.

    ``cx``/``cy`` are measured in pixel indices, so the centre of a W-pixel-wide image is
    ``cx = (W - 1) / 2`` (pixel ``u`` covers [u, u+1) on the sensor and is sampled at its centre).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got width={self.width}, height={self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int) -> CameraIntrinsics:
        """Square-pixel intrinsics from a vertical field of view, as MuJoCo cameras define them.

        The focal length is ``f = height / (2 tan(fovy / 2))`` for both axes and the principal point
        is the image centre.
        """
        if not 0.0 < fovy_deg < 180.0:
            raise ValueError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
        f = height / (2.0 * math.tan(math.radians(fovy_deg) / 2.0))
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)


@dataclass(frozen=True)
class CameraPose:
    """Camera-to-world transform: ``p_world = rotation @ p_cam + position``.

    ``position`` is (3,); ``rotation`` is (3, 3) with the camera's x, y, z axes (in world
    coordinates) as its columns.
    """

    position: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]

    def __post_init__(self) -> None:
        pos = np.asarray(self.position, dtype=np.float64)
        rot = np.asarray(self.rotation, dtype=np.float64)
        if pos.shape != (3,):
            raise ValueError(f"camera position must have shape (3,), got {pos.shape}")
        if rot.shape != (3, 3):
            raise ValueError(f"camera rotation must have shape (3, 3), got {rot.shape}")
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-5):
            raise ValueError(f"camera rotation is not orthonormal: {rot.tolist()}")

    @classmethod
    def from_arrays(cls, position: NDArray, rotation: NDArray) -> CameraPose:
        """From a (3,) position and a (3, 3) rotation (or its row-major flattening, (9,))."""
        pos = np.asarray(position, dtype=np.float64).reshape(-1)
        rot = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        return cls(position=tuple(pos.tolist()), rotation=tuple(tuple(r) for r in rot.tolist()))

    @property
    def position_array(self) -> NDArray[np.float64]:
        """(3,) float64."""
        return np.asarray(self.position, dtype=np.float64)

    @property
    def rotation_array(self) -> NDArray[np.float64]:
        """(3, 3) float64."""
        return np.asarray(self.rotation, dtype=np.float64)


@dataclass(frozen=True)
class CropBox:
    """Axis-aligned box in world coordinates; bounds are inclusive. ``low``/``high`` are (3,)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.low) != 3 or len(self.high) != 3:
            raise ValueError(f"crop box bounds must have 3 values each, got low={self.low}, high={self.high}")
        if any(lo >= hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError(f"crop box needs low < high on every axis, got low={self.low}, high={self.high}")

    def __str__(self) -> str:
        lo, hi = self.low, self.high
        return f"x [{lo[0]:g}, {hi[0]:g}], y [{lo[1]:g}, {hi[1]:g}], z [{lo[2]:g}, {hi[2]:g}]"


def _check_depth(depth: NDArray, intrinsics: CameraIntrinsics) -> None:
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-d (H, W) image, got shape {depth.shape}")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth has shape {depth.shape} but the intrinsics are for "
            f"(H, W) = ({intrinsics.height}, {intrinsics.width})"
        )


def camera_rays(intrinsics: CameraIntrinsics) -> FloatArray:
    """Per-pixel camera-frame point at unit depth, (H, W, 3) float32: ``((u-cx)/fx, -(v-cy)/fy, -1)``.

    Multiplying by the depth image gives camera-frame points; a pipeline computes this once.
    """
    v, u = np.meshgrid(
        np.arange(intrinsics.height, dtype=np.float64),
        np.arange(intrinsics.width, dtype=np.float64),
        indexing="ij",
    )
    rays = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx, -(v - intrinsics.cy) / intrinsics.fy, -np.ones_like(u)],
        axis=-1,
    )
    return rays.astype(np.float32)


def depth_to_camera_points(depth: NDArray, intrinsics: CameraIntrinsics, rays: FloatArray | None = None) -> FloatArray:
    """Back-project valid depth pixels into the camera frame.

    Args:
        depth: (H, W) metric depth; non-finite or non-positive pixels are dropped.
        intrinsics: the camera's intrinsics.
        rays: optional precomputed :func:`camera_rays` (H, W, 3).

    Returns:
        (M, 3) float32 camera-frame points, in row-major pixel order.
    """
    depth = np.asarray(depth)
    _check_depth(depth, intrinsics)
    if rays is None:
        rays = camera_rays(intrinsics)
    d = depth.astype(np.float32, copy=False)
    valid = np.isfinite(d) & (d > 0)
    return rays[valid] * d[valid][:, None]


def depth_to_world_points(
    depth: NDArray,
    intrinsics: CameraIntrinsics,
    pose: CameraPose,
    rays: FloatArray | None = None,
) -> FloatArray:
    """Back-project a depth image into world coordinates.

    Args:
        depth: (H, W) metric depth along the optical axis, row 0 at the top.
        intrinsics: the camera's intrinsics.
        pose: camera-to-world pose (MuJoCo/OpenGL camera frame: looks along -z, y up).
        rays: optional precomputed :func:`camera_rays` (H, W, 3).

    Returns:
        (M, 3) float32 world points, one per valid pixel.
    """
    cam = depth_to_camera_points(depth, intrinsics, rays)
    rot = pose.rotation_array.astype(np.float32)
    pos = pose.position_array.astype(np.float32)
    return cam @ rot.T + pos


def crop_to_box(points: NDArray, box: CropBox) -> FloatArray:
    """Keep the points inside ``box`` (inclusive bounds). (M, 3) -> (K, 3) float32, K <= M."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {pts.shape}")
    low = np.asarray(box.low, dtype=np.float32)
    high = np.asarray(box.high, dtype=np.float32)
    inside = np.all((pts >= low) & (pts <= high), axis=1)
    return pts[inside]


_WINDOW_MARGIN = 2.0**-18
"""Relative slack of :class:`BoxWindows`: 64 float32 units in the last place, over 10x the rounding error of the
float32 back-projection (a product per coordinate, a 3-term dot product, an addition: at most about 5 units)."""
_WINDOW_SLACK_M = 1e-30
"""Absolute slack of :class:`BoxWindows` (metres), for results that underflow."""


@dataclass(frozen=True, eq=False)
class BoxWindows:
    """Per pixel of a fixed camera, the depths at which its float32 back-projection can fall in a crop box.

    Pixel ``p`` with ray ``r_p`` (its :func:`camera_rays` value) at depth ``d`` lands at the real point
    ``x(d) = position + d * (rotation @ r_p)``; :func:`depth_to_world_points` computes it in float32 with an error
    below ``e(d) = 2**-18 * (d * sum_k |r_pk| |rotation_jk| + |position_j|)`` per coordinate ``j`` (64 float32
    units in the last place of the terms; the rounding of its products and sums is at most about 5). A computed point
    can pass :func:`crop_to_box` only where ``x(d)`` is within ``e(d)`` of the box on every axis: six linear
    inequalities in ``d``, whose solution is an interval, widened outward to float32 here: the pixel's window
    ``[low_depth[p], high_depth[p]]``. ``low_depth >= 0`` and ``high_depth`` is finite, so the window also drops
    NaN, infinite and negative depth; a pixel whose ray misses the box has an empty window (``inf``, ``-inf``).

    :meth:`back_project` transforms only the pixels whose depth is in their window, with the same float32
    products as :func:`depth_to_world_points` (so the same values, row by row), and :meth:`inside` applies the
    exact tests of the two-stage path (positive depth, inclusive box bounds): together they give exactly
    ``crop_to_box(depth_to_world_points(depth, ...), box)``, in the same order, at the cost of the pixels near
    the box rather than of the whole frame.

    Build with :meth:`build` (a few array passes over the pixels) once per camera and reuse for every frame.
    """

    rays: FloatArray
    """(P, 3) float32 unit-depth rays, the camera's :func:`camera_rays` flattened in row-major pixel order."""
    rotation_t: FloatArray
    """(3, 3) float32, the transpose of the pose's rotation (the back-projection's right-hand factor)."""
    position: FloatArray
    """(3,) float32 camera position."""
    low: FloatArray
    """(3,) float32 lower box bounds."""
    high: FloatArray
    """(3,) float32 upper box bounds."""
    low_depth: FloatArray
    """(P,) float32 lowest depth of each pixel's window."""
    high_depth: FloatArray
    """(P,) float32 highest depth of each pixel's window."""

    @classmethod
    def build(cls, rays: FloatArray, pose: CameraPose, box: CropBox) -> BoxWindows:
        """The windows of ``rays`` ((H, W, 3) or (P, 3) float32, as from :func:`camera_rays`) for a pose and box."""
        flat = np.ascontiguousarray(np.asarray(rays, dtype=np.float32).reshape(-1, 3))
        rot32 = pose.rotation_array.astype(np.float32)
        pos32 = pose.position_array.astype(np.float32)
        low32, high32 = np.float32(box.low), np.float32(box.high)
        # The real-valued point of the float32 inputs, in float64 (whose own rounding is far below the margin).
        rot, pos = rot32.astype(np.float64), pos32.astype(np.float64)
        r = flat.T.astype(np.float64)  # (3, P)
        r_abs = np.abs(r)
        lo, hi = np.zeros(len(flat)), np.full(len(flat), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for j in range(3):  # x_j(d) = pos_j + d * direction, error below d * spread + fixed
                direction = rot[j, 0] * r[0] + rot[j, 1] * r[1] + rot[j, 2] * r[2]
                spread = _WINDOW_MARGIN * (
                    abs(rot[j, 0]) * r_abs[0] + abs(rot[j, 1]) * r_abs[1] + abs(rot[j, 2]) * r_abs[2]
                )
                fixed = _WINDOW_MARGIN * abs(pos[j]) + _WINDOW_SLACK_M
                # a * d >= b: pos_j + d * (direction + spread) >= low_j - fixed and
                # pos_j + d * (direction - spread) <= high_j + fixed.
                for a, b in (
                    (direction + spread, low32[j] - pos[j] - fixed),
                    (spread - direction, pos[j] - high32[j] - fixed),
                ):
                    t = b / a
                    np.maximum(lo, t, out=lo, where=a > 0)
                    np.minimum(hi, t, out=hi, where=a < 0)
                    if b > 0:
                        hi[a == 0] = -np.inf  # parallel to the face, outside it
        # To float32, outward: the nearest float32 is within 2**-24 relative of its float64 (lo >= 0).
        with np.errstate(over="ignore"):
            lo32 = (lo * (1.0 - 2.0**-22)).astype(np.float32)
            hi32 = np.where(hi > 0, hi * (1.0 + 2.0**-22), hi).astype(np.float32)
        low_up, high_down = lo32 > lo, hi32 < hi  # only where float32 has no relative precision (subnormals)
        lo32[low_up] = np.nextafter(lo32[low_up], np.float32(-np.inf))
        hi32[high_down] = np.nextafter(hi32[high_down], np.float32(np.inf))
        np.minimum(hi32, np.finfo(np.float32).max, out=hi32)  # finite: an infinite depth is never in a window
        empty = ~(lo32 <= hi32)
        lo32[empty], hi32[empty] = np.inf, -np.inf
        return cls(
            rays=flat,
            rotation_t=np.ascontiguousarray(rot32.T),
            position=pos32,
            low=low32,
            high=high32,
            low_depth=lo32,
            high_depth=hi32,
        )

    def back_project(self, depth: NDArray) -> tuple[FloatArray, FloatArray]:
        """Depth (H, W) or (P,) float32 metres -> (world points (M, 3), their depths (M,)) of the pixels whose depth
        lies in their window, in row-major pixel order; the values are :func:`depth_to_world_points`' rows."""
        d = depth.reshape(-1)
        if d.shape != self.low_depth.shape:
            raise ValueError(f"depth has {d.size} pixels but the windows are for {self.low_depth.size}")
        idx = np.flatnonzero((d >= self.low_depth) & (d <= self.high_depth))
        depths = np.take(d, idx)  # np.take: a faster gather than fancy indexing
        return (np.take(self.rays, idx, axis=0) * depths[:, None]) @ self.rotation_t + self.position, depths

    def inside(self, points: FloatArray, depths: FloatArray) -> NDArray[np.bool_]:
        """The exact tests of :func:`depth_to_world_points` and :func:`crop_to_box` on :meth:`back_project`'s rows."""
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        (lx, ly, lz), (hx, hy, hz) = self.low, self.high
        return (x >= lx) & (x <= hx) & (y >= ly) & (y <= hy) & (z >= lz) & (z <= hz) & (depths > 0)


def farthest_point_sampling(points: NDArray, n_samples: int, *, h: int = 7, search_h: int | None = None) -> FloatArray:
    """Farthest point sampling with a fixed start, so the same cloud always gives the same sample.

    Uses ``fpsample.bucket_fps_kdline_sampling`` (bucket FPS on a KD-tree of height ``h``; fpsample's
    fastest variant). The tree height is lowered for
    clouds smaller than ``2**h`` points. Every height gives exact farthest point sampling (each next point
    the farthest from those chosen; checked against a plain loop), but fpsample 1.0.2 reads ``start_idx``
    in its tree's order, so the first point is the tree's first, not ``points[0]``, and another height
    starts elsewhere and picks other (equally spread) points.

    ``search_h`` runs the search on a tree of another height from the same start point: the start is the
    height-``h`` tree's first point (one tree build, no search), moved to index 0, where the ``search_h``
    tree keeps it. The result is exact FPS from the same start, so the same points as ``search_h=None``
    except where two candidates are equally far from the chosen ones (float32 ties, common on flat
    rendered surfaces), which each tree breaks its own way. On clouds of a few thousand points a lower
    search tree is faster, on much larger ones slower (docs/benchmarks.md). If the start was not kept (a split
    value rounded onto the start point's coordinate), the plain height-``h`` call is made.

    ``search_h=0`` searches with no tree, from the same start: every point is checked at every step, in
    PocketDP3's C++ operator (``torch.ops.lerobot_pocketdp3.farthest_point_sampling``, built on first use; ties go
    to the first point in ``points``). Where it cannot be built, one warning says so and the height-``h`` search
    runs instead.

    Args:
        points: (M, 3) points, M >= ``n_samples``.
        n_samples: number of points to keep.
        h: KD-tree height of the bucket method; its tree's first point is the start.
        search_h: KD-tree height of the search (None: ``h``; 0: no tree, the C++ operator).

    Returns:
        (n_samples, 3) float32, a subset of ``points`` (every point when ``n_samples == M``).
    """
    import fpsample

    pts = np.ascontiguousarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {pts.shape}")
    if not 0 < n_samples <= len(pts):
        raise ValueError(f"cannot sample {n_samples} points from a cloud of {len(pts)}")
    if search_h is not None and search_h < 0:
        raise ValueError(f"the FPS search tree height must be >= 0 (0: no tree), got {search_h}")
    if n_samples == len(pts):
        return pts.copy()
    if n_samples == 1:
        return pts[:1].copy()

    def clamp(height: int) -> int:  # fpsample requires 2**h <= M.
        return max(1, min(height, int(math.log2(len(pts)))))

    height = clamp(h)

    def tree_start() -> int:  # the height-h tree's first point: a one-point call builds the tree and searches nothing
        return int(fpsample.bucket_fps_kdline_sampling(pts, 1, h=height, start_idx=0)[0])

    if search_h == 0:
        from lerobot_pocketdp3.network import native

        if native.farthest_point_sampling_available():
            import torch

            idx = native.farthest_point_sampling_op()(torch.from_numpy(pts), n_samples, tree_start())
            return pts[idx.numpy()]
    search = clamp(search_h) if search_h else height
    if search != height:
        start = tree_start()
        swapped = pts.copy()
        swapped[[0, start]] = swapped[[start, 0]]
        idx = np.asarray(fpsample.bucket_fps_kdline_sampling(swapped, n_samples, h=search, start_idx=0), dtype=np.int64)
        if idx[0] == 0:
            return swapped[idx]
    # start_idx fixed: left as None, fpsample picks a random start point.
    idx = fpsample.bucket_fps_kdline_sampling(pts, n_samples, h=height, start_idx=0)
    return pts[np.asarray(idx, dtype=np.int64)]


def sample_fixed_size(
    points: NDArray,
    n_points: int,
    *,
    min_points: int = DEFAULT_MIN_POINTS,
    box: CropBox | None = None,
    h: int = 7,
    search_h: int | None = None,
) -> FloatArray:
    """Bring a cropped cloud (K, 3) to exactly (n_points, 3) float32 (see the module's few-points rule).

    Args:
        points: (K, 3) points that survived the crop.
        n_points: N, the output size.
        min_points: fewest points accepted; fewer raises :class:`ValueError`.
        box: the crop box, named in the error message when given.
        h: KD-tree height for :func:`farthest_point_sampling` (its first point is the start).
        search_h: KD-tree height of the search in :func:`farthest_point_sampling` (None: ``h``; 0: no tree).
    """
    if n_points <= 0:
        raise ValueError(f"n_points must be positive, got {n_points}")
    pts = np.asarray(points, dtype=np.float32)
    k = len(pts)
    need = max(1, min(min_points, n_points))
    if k < need:
        where = f" inside the crop box {box}" if box is not None else ""
        raise ValueError(
            f"only {k} points{where}, fewer than the minimum of {need}: check the camera pose and the crop box"
        )
    if k >= n_points:
        return farthest_point_sampling(pts, n_points, h=h, search_h=search_h)
    return pts[np.arange(n_points) % k]


# -- Real depth cameras: units and cheap reductions before farthest point sampling -----------------

DEPTH_UNITS: dict[str, float] = {"m": 1.0, "mm": 1e-3}
"""Metres per unit of the float depth units a LeRobot dataset can hold (its reader gives "mm" by default)."""


def depth_in_metres(depth: NDArray, *, float_unit: str = "mm", depth_scale: float = 1e-3) -> FloatArray:
    """Depth of any LeRobot source -> float32 metres, same shape.

    Args:
        depth: integer depth (raw camera units, e.g. a RealSense's uint16) or float depth in
            ``float_unit``. 0 stays 0 ("no measurement").
        float_unit: unit of float depth: "mm" (LeRobot's dataset reader, the default) or "m".
        depth_scale: metres per raw unit of integer depth (a D4xx's 0.001, an L515's 0.00025).
    """
    arr = np.asarray(depth)
    if np.issubdtype(arr.dtype, np.integer):
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be positive (metres per raw depth unit), got {depth_scale}")
        return arr.astype(np.float32) * np.float32(depth_scale)
    if float_unit not in DEPTH_UNITS:
        raise ValueError(f"float depth unit must be one of {sorted(DEPTH_UNITS)}, got {float_unit!r}")
    out = arr.astype(np.float32, copy=False)
    return out if float_unit == "m" else out * np.float32(DEPTH_UNITS[float_unit])


def _stride_offset(stride: int) -> int:
    return stride // 2


def stride_intrinsics(intrinsics: CameraIntrinsics, stride: int) -> CameraIntrinsics:
    """Intrinsics of the image :func:`stride_depth` keeps: every ``stride``-th pixel, block centres.

    Pixel (i, j) of the strided image is pixel (s*i + o, s*j + o) of the full one, o = s // 2, so
    ``f' = f / s`` and ``c' = (c - o) / s``. ``stride=1`` returns the intrinsics unchanged.
    """
    if stride < 1:
        raise ValueError(f"pixel stride must be >= 1, got {stride}")
    if stride == 1:
        return intrinsics
    o = _stride_offset(stride)
    return CameraIntrinsics(
        fx=intrinsics.fx / stride,
        fy=intrinsics.fy / stride,
        cx=(intrinsics.cx - o) / stride,
        cy=(intrinsics.cy - o) / stride,
        width=len(range(o, intrinsics.width, stride)),
        height=len(range(o, intrinsics.height, stride)),
    )


def stride_depth(depth: NDArray, stride: int) -> NDArray:
    """Every ``stride``-th pixel of a (..., H, W) depth image (a view), matching :func:`stride_intrinsics`."""
    if stride < 1:
        raise ValueError(f"pixel stride must be >= 1, got {stride}")
    if stride == 1:
        return depth
    o = _stride_offset(stride)
    return depth[..., o::stride, o::stride]


def thin_points(points: NDArray, max_points: int) -> NDArray:
    """At most ``max_points`` of (K, 3) points, evenly spaced in their order (deterministic, no copy when K fits).

    A cheap reduction before farthest point sampling: FPS costs grow with K, and points in pixel
    order that are evenly spaced cover the image evenly.
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    k = len(points)
    if k <= max_points:
        return points
    idx = (np.arange(max_points, dtype=np.int64) * k) // max_points
    return points[idx]
