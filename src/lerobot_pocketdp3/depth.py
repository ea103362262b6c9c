"""Depth frames (a real camera's, a LeRobot dataset's, a simulator's) -> fixed-size point clouds: the settings and
the one converter every caller uses.

:class:`PointCloudSettings` is everything that decides the points: the crop box, the camera (intrinsics and
camera-to-base pose, or "given with every frame"), the cloud size and the few-points minimum, the pixel stride,
the thinning before farthest point sampling and the FPS trees, and the depth units. It is checked once, when it
is made; its :meth:`~PointCloudSettings.to_values` dict is the shape saved in a processor step's config and in a
converted dataset's ``info.pocketdp3_depth_source``, and :meth:`~PointCloudSettings.from_values` reads it back.

:class:`DepthToPointCloud` runs the settings, built on :mod:`lerobot_pocketdp3.pointcloud`'s stages. Its callers:
the MetaWorld and Adroit envs (metric depth of a MuJoCo camera, its pose per frame), the processor step
``pocketdp3_depth_to_pointcloud`` (:class:`lerobot_pocketdp3.processor_pocketdp3.DepthToPointCloudStep`),
``python -m lerobot_pocketdp3.convert`` and the MetaWorld depth recorder.

Stages per frame (timed, :attr:`DepthToPointCloud.last_timings_ms`):

1. ``units``: every ``pixel_stride``-th pixel (block centres) converted to metres; the frame is refused
   when no pixel is valid or when the median depth is implausible (a wrong unit); metric depth from a
   simulator skips this stage (:meth:`DepthToPointCloud.from_metres`);
2. ``backproject``: the kept pixels through the (strided) intrinsics and the camera-to-base pose: only those
   whose depth lies in their window of the workspace box (:class:`~lerobot_pocketdp3.pointcloud.BoxWindows`,
   computed once per camera pose), which gives the same points as transforming every pixel and cropping;
3. ``crop``: the workspace box;
4. ``thin``: at most ``max_points_before_fps`` points, evenly spaced in pixel order (cheap; None: all);
5. ``fps``: farthest point sampling to ``n_points`` (the few-points rule of :mod:`~lerobot_pocketdp3.pointcloud`).

Frames that carry their own calibration (LeRobot's ``observation.intrinsics.<cam>`` and
``observation.extrinsics.<cam>``, see :mod:`lerobot_pocketdp3.camera`; settings without intrinsics) are each
converted by a converter of that frame's calibration (kept while the matrices repeat), so a frame gives the same
points either way.

Inputs (any of): LeRobot's decoded float millimetres (the dataset reader's default), raw integer depth in
the camera's units (uint16 from a RealSense, times ``depth_scale``), or float metres (``float_unit="m"``);
LeRobot records integer depth as if it were millimetres, so float depth read back from a dataset is raw
units x 1e-3 m, and is multiplied by ``depth_scale / 1e-3`` (1 for a D4xx's millimetres; 0.25 for an L515);
shaped (H, W), (H, W, 1) or (1, H, W), with any leading batch / time axes: (..., H, W), (..., H, W, 1),
(..., 1, H, W). The output is (..., n_points, 3) float32 in the robot base frame.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lerobot_pocketdp3.camera import CameraCalibration
from lerobot_pocketdp3.pointcloud import (
    DEFAULT_MIN_POINTS,
    DEPTH_UNITS,
    BoxWindows,
    CameraIntrinsics,
    CameraPose,
    CropBox,
    camera_rays,
    crop_to_box,
    depth_in_metres,
    depth_to_world_points,
    sample_fixed_size,
    stride_depth,
    stride_intrinsics,
    thin_points,
)

__all__ = [
    "PLAUSIBLE_MEDIAN_DEPTH_M",
    "STAGES",
    "DepthToPointCloud",
    "PointCloudSettings",
    "box_from_values",
    "frame_layout",
]

STAGES = ("units", "backproject", "crop", "thin", "fps")
PLAUSIBLE_MEDIAN_DEPTH_M = (0.03, 20.0)
"""A frame whose median valid depth (metres) falls outside this range has the wrong unit or scale."""


def box_from_values(values: Sequence[float]) -> CropBox:
    """A crop box from six numbers ``(x_min, y_min, z_min, x_max, y_max, z_max)`` (robot base frame, metres)."""
    vals = [float(v) for v in values]
    if len(vals) != 6:
        raise ValueError(f"a crop box needs 6 values (x_min, y_min, z_min, x_max, y_max, z_max), got {len(vals)}")
    return CropBox(low=tuple(vals[:3]), high=tuple(vals[3:]))


def frame_layout(shape: tuple[int, ...], height: int, width: int) -> tuple[tuple[int, ...], str]:
    """Leading axes and layout ("hw", "hw1" or "1hw") of a depth array of ``shape`` for an H x W camera.

    Raises ValueError naming the shapes accepted when ``shape`` holds no H x W frame.
    """
    if len(shape) >= 3 and tuple(shape[-3:]) == (height, width, 1):
        return tuple(shape[:-3]), "hw1"
    if len(shape) >= 3 and tuple(shape[-3:]) == (1, height, width):
        return tuple(shape[:-3]), "1hw"
    if len(shape) >= 2 and tuple(shape[-2:]) == (height, width):
        return tuple(shape[:-2]), "hw"
    raise ValueError(
        f"depth frame has shape {tuple(shape)} but the camera file's intrinsics are for (H, W) = ({height}, "
        f"{width}); expected (H, W), (H, W, 1) or (1, H, W), batched or not: record at the calibrated "
        "resolution or use the camera file of the camera and resolution that recorded the depth"
    )


SAVED_SETTINGS = (
    "box",
    "n_points",
    "pixel_stride",
    "max_points_before_fps",
    "float_unit",
    "min_points",
    "fps_search_height",
)
"""The settings a processor step's config saves under these names and PocketDP3's config holds as ``depth_<name>``
(the camera travels as a camera file or with every frame, the depth scale with it)."""
REAL_CAMERA_DEFAULTS: dict[str, Any] = {"float_unit": "mm", "pixel_stride": 4, "max_points_before_fps": 2048}
"""Where a real camera's conversion departs from :class:`PointCloudSettings`' defaults (which are a simulator's:
metres, every pixel, no thinning): LeRobot's reader gives millimetres, and 640 x 480 pixels are far more than FPS
needs."""
BAKED_SETTINGS = ("box", "n_points", "pixel_stride", "max_points_before_fps")
"""The settings a converted dataset records with its points (``info.pocketdp3_depth_source``)."""


@dataclass(frozen=True)
class PointCloudSettings:
    """How depth becomes points; checked once, here. A processor step saves it as :meth:`to_values`.

    Args:
        box: the workspace crop box in the robot base frame (None only while a config waits for a dataset's).
        intrinsics: the depth camera's pinhole intrinsics; None: every frame brings its own (per-frame calibration).
        pose: camera-to-base pose; None: given with every frame (a simulator camera, or per-frame calibration).
        n_points: points per cloud (N).
        min_points: fewest points the box may keep before a frame is refused.
        pixel_stride: keep every ``pixel_stride``-th pixel in each direction before back-projection
            (4 on a 640 x 480 frame keeps 160 x 120, about DP3's 128 x 128); 1 keeps every pixel.
        max_points_before_fps: at most this many cropped points reach farthest point sampling (None: all).
        fps_tree_height: KD-tree height of farthest point sampling; its tree's first point is the start.
        fps_search_height: KD-tree height of the search (None: ``fps_tree_height``). 4, and 0 (no tree: every
            point checked at every step by PocketDP3's C++ operator, built on first use) are faster on clouds of a
            few thousand points, start at the same point, and give the same points except where two candidates
            are equally far from the chosen ones (float32 ties)
            (:func:`lerobot_pocketdp3.pointcloud.farthest_point_sampling`).
        float_unit: the unit of float depth, "mm" (LeRobot's reader) or "m"; integer depth is raw units times
            ``depth_scale``.
        depth_scale: metres per raw unit of integer depth (a camera file's; 1e-3, millimetres, as LeRobot records).
    """

    box: CropBox | None = None
    intrinsics: CameraIntrinsics | None = None
    pose: CameraPose | None = None
    n_points: int = 512
    min_points: int = DEFAULT_MIN_POINTS
    pixel_stride: int = 1
    max_points_before_fps: int | None = None
    fps_tree_height: int = 7
    fps_search_height: int | None = None
    float_unit: str = "m"
    depth_scale: float = 1e-3

    def __post_init__(self) -> None:
        if self.box is not None and not isinstance(self.box, CropBox):
            raise ValueError(f"box must be a CropBox (box_from_values makes one from six numbers), got {self.box!r}")
        for label in ("n_points", "pixel_stride", "min_points", "fps_tree_height"):
            value = getattr(self, label)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{label} must be a positive integer, got {label}={value!r}")
        for label, least in (("max_points_before_fps", 1), ("fps_search_height", 0)):
            value = getattr(self, label)
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least
            ):
                kind = "a positive integer" if least else "an integer >= 0 (0: no tree)"
                raise ValueError(f"{label} must be None or {kind}, got {label}={value!r}")
        if self.max_points_before_fps is not None and self.max_points_before_fps < self.n_points:
            raise ValueError(
                f"max_points_before_fps ({self.max_points_before_fps}) must be at least n_points ({self.n_points})"
            )
        if self.float_unit not in DEPTH_UNITS:
            raise ValueError(f"float_unit must be one of {sorted(DEPTH_UNITS)}, got {self.float_unit!r}")
        if isinstance(self.depth_scale, bool) or not (
            isinstance(self.depth_scale, int | float) and self.depth_scale > 0
        ):
            raise ValueError(f"depth_scale must be positive metres per raw unit, got {self.depth_scale!r}")
        if self.pose is not None and self.intrinsics is None:
            raise ValueError("a camera pose needs the camera's intrinsics (per-frame calibration brings both)")

    @staticmethod
    def camera_values(calibration: CameraCalibration) -> dict[str, Any]:
        """The settings a camera file gives: its intrinsics, pose (refused when it has none) and depth scale."""
        return {
            "intrinsics": calibration.intrinsics,
            "pose": calibration.pose(),
            "depth_scale": calibration.depth_scale,
        }

    @classmethod
    def from_values(cls, values: Mapping[str, Any], **more: Any) -> PointCloudSettings:
        """From the saved shape (:meth:`to_values`; keys left out take their defaults) and ``more``."""
        unknown = set(values) - set(SAVED_SETTINGS) - {"depth_scale"}
        if unknown:
            raise ValueError(f"unknown depth settings {sorted(unknown)}; known: {[*SAVED_SETTINGS, 'depth_scale']}")
        given = {k: v for k, v in {**values, **more}.items() if v is not None}
        if "box" in given and not isinstance(given["box"], CropBox):
            given["box"] = box_from_values(given["box"])
        return cls(**given)

    def to_values(self) -> dict[str, Any]:
        """The saved shape: box as six floats, the scalar settings by name (the camera is saved on its own)."""
        out = {name: getattr(self, name) for name in SAVED_SETTINGS}
        out["box"] = [*map(float, self.box.low), *map(float, self.box.high)] if self.box is not None else None
        return out


def _check_metres(d: NDArray[np.float32], frame: NDArray, settings: PointCloudSettings, name: str) -> int:
    """The number of valid (finite, positive) pixels of metric depth ``d``; refuses none and a wrong unit."""
    valid = d[np.isfinite(d) & (d > 0)]
    if valid.size == 0:
        raise ValueError(
            f"{name}: the depth frame has no valid pixel (all zero, negative or not finite): check that "
            "the camera streams depth (use_depth=true) and that this key holds the depth image"
        )
    median = float(np.median(valid[:: max(1, valid.size // 2048)]))
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if not lo <= median <= hi:
        src = (
            f"raw {frame.dtype} x depth_scale {settings.depth_scale:g}"
            if np.issubdtype(frame.dtype, np.integer)
            else f"float read as {settings.float_unit!r}"
        )
        raise ValueError(
            f"{name}: median depth {median:.4g} m is not a plausible camera distance ({lo:g}-{hi:g} m); "
            f"the depth unit is wrong ({src}): float depth from LeRobot's dataset reader is 'mm' "
            "(set float_unit='m' / --policy.depth_float_unit=m for metres), integer depth needs the "
            "camera's depth_scale in the camera file"
        )
    return valid.size


_READ_THROUGH = frozenset(f.name for f in fields(PointCloudSettings)) - {"intrinsics", "pose"}


class DepthToPointCloud:
    """Depth frames -> (..., n_points, 3) float32 points in the robot base frame (see the module docstring).

    Args:
        settings: what decides the points (checked when made).
        name: how errors name the depth source (e.g. the observation key).
        camera: how errors name the camera (a serial).
        intrinsics_name: how errors name per-frame intrinsics (the observation key).
        extrinsics_name: how errors name per-frame extrinsics (the observation key).
        cache_size: per-frame calibrations whose converters are kept.
    """

    def __init__(
        self,
        settings: PointCloudSettings,
        *,
        name: str = "depth",
        camera: str = "",
        intrinsics_name: str = "intrinsics",
        extrinsics_name: str = "extrinsics",
        cache_size: int = 16,
    ) -> None:
        if settings.box is None:
            raise ValueError(f"{name}: converting depth needs a workspace crop box, got settings without one")
        self.settings = settings
        self.name = name
        self.camera = camera
        self.intrinsics_name = intrinsics_name
        self.extrinsics_name = extrinsics_name
        self.cache_size = cache_size
        self.last_timings_ms: dict[str, float] = {}
        self._windows: tuple[CameraPose, BoxWindows] | None = None
        self._converters: OrderedDict[bytes, DepthToPointCloud] = OrderedDict()

    @classmethod
    def from_calibration(
        cls, calibration: CameraCalibration, box: CropBox, *, name: str = "depth", **values: Any
    ) -> DepthToPointCloud:
        """The converter of a camera file (its intrinsics, pose, depth scale and serial) with the real-camera
        defaults: millimetre float depth, stride 4, at most 2048 points to FPS (``values`` override them)."""
        values = {**REAL_CAMERA_DEFAULTS, **values}
        settings = PointCloudSettings(box=box, **PointCloudSettings.camera_values(calibration), **values)
        return cls(settings, name=name, camera=calibration.serial or "")

    @classmethod
    def per_frame(cls, box: CropBox, *, name: str = "depth", **values: Any) -> DepthToPointCloud:
        """The converter of frames that carry their own calibration, with the real-camera defaults (see
        :meth:`from_calibration`); ``intrinsics_name``, ``extrinsics_name`` and ``cache_size`` go to the converter."""
        own = {k: values.pop(k) for k in ("intrinsics_name", "extrinsics_name", "cache_size") if k in values}
        return cls(PointCloudSettings(box=box, **{**REAL_CAMERA_DEFAULTS, **values}), name=name, **own)

    # -- the settings, read through ------------------------------------------------------------------
    @property
    def per_frame_calibration(self) -> bool:
        """Whether every frame brings its own intrinsics and extrinsics."""
        return self.settings.intrinsics is None

    def __getattr__(self, name: str) -> Any:
        """The settings read through: ``box``, ``n_points``, ``pixel_stride``, ``fps_search_height``, ..."""
        settings = self.__dict__.get("settings")
        if settings is not None and name in _READ_THROUGH:
            return getattr(settings, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._camera_intrinsics()

    @property
    def pose(self) -> CameraPose:
        if self.settings.pose is None:
            raise ValueError(f"{self.name}: the camera pose comes with every frame; these settings have none")
        return self.settings.pose

    def _camera_intrinsics(self) -> CameraIntrinsics:
        if self.settings.intrinsics is None:
            raise ValueError(f"{self.name}: the intrinsics come with every frame; these settings have none")
        return self.settings.intrinsics

    # -- geometry, computed once per camera ----------------------------------------------------------
    @cached_property
    def strided_intrinsics(self) -> CameraIntrinsics:
        return stride_intrinsics(self._camera_intrinsics(), self.settings.pixel_stride)

    @cached_property
    def rays(self) -> NDArray[np.float32]:
        """(H', W', 3) unit-depth rays of the strided pixels."""
        return camera_rays(self.strided_intrinsics)

    @property
    def windows(self) -> BoxWindows:
        """The strided pixels' depth windows of the crop box for the settings' pose (built on first use)."""
        return self.windows_for(self.pose)

    def windows_for(self, pose: CameraPose | None = None) -> BoxWindows:
        """The strided pixels' depth windows of the crop box for ``pose`` (None: the settings'), built once per pose."""
        pose = self.pose if pose is None else pose
        cached = self._windows
        if cached is None or cached[0] != pose:
            cached = self._windows = (pose, BoxWindows.build(self.rays, pose, self.box))
        return cached[1]

    # -- the stages, one at a time (benchmarks time them) -----------------------------------------------
    def world_points(self, metres: NDArray, pose: CameraPose | None = None) -> NDArray[np.float32]:
        """(H', W') metric depth -> (M, 3) world points of every valid pixel."""
        return depth_to_world_points(metres, self.strided_intrinsics, self.pose if pose is None else pose, self.rays)

    def crop(self, points: NDArray) -> NDArray[np.float32]:
        """(M, 3) -> (K, 3) points inside the box."""
        return crop_to_box(points, self.box)

    def sample(self, points: NDArray) -> NDArray[np.float32]:
        """(K, 3) -> (n_points, 3): thinning, then farthest point sampling and the few-points rule."""
        s = self.settings
        if s.max_points_before_fps is not None:
            points = thin_points(points, s.max_points_before_fps)
        return sample_fixed_size(
            points, s.n_points, min_points=s.min_points, box=s.box, h=s.fps_tree_height, search_h=s.fps_search_height
        )

    def world_points_in_box(self, metres: NDArray, pose: CameraPose | None = None) -> NDArray[np.float32]:
        """(H', W') metric depth -> (K, 3), the same array as ``crop(world_points(metres))``, transforming only
        the pixels whose depth can land in the box."""
        d = np.asarray(metres).astype(np.float32, copy=False)
        h, w = self.strided_intrinsics.height, self.strided_intrinsics.width
        if d.shape != (h, w):
            raise ValueError(f"depth has shape {d.shape} but the intrinsics are for (H, W) = ({h}, {w})")
        windows = self.windows_for(pose)
        points, depths = windows.back_project(d)
        return np.compress(windows.inside(points, depths), points, axis=0)

    # -- one frame -----------------------------------------------------------------------------------
    def metres(self, frame: NDArray) -> NDArray[np.float32]:
        """(H, W) depth in its source unit -> strided (H', W') float32 metres, checked for validity and unit."""
        return self._checked_metres(np.asarray(frame))[0]

    def _checked_metres(self, frame: NDArray) -> tuple[NDArray[np.float32], int]:
        s = self.settings
        kept = stride_depth(frame, s.pixel_stride)
        d = depth_in_metres(kept, float_unit=s.float_unit, depth_scale=s.depth_scale)
        if s.depth_scale != 1e-3 and not np.issubdtype(kept.dtype, np.integer):
            d = d * np.float32(s.depth_scale / 1e-3)  # LeRobot took the raw units for millimetres
        return d, _check_metres(d, frame, s, self.name)

    def from_metres(
        self, metres: NDArray, pose: CameraPose | None = None, timings: dict[str, float] | None = None
    ) -> NDArray[np.float32]:
        """Strided (H', W') float32 metres (a simulator's depth, with its camera's ``pose`` of this frame) ->
        (n_points, 3) float32; adds the stage times (seconds) to ``timings``. Too few points in the box raise
        :func:`~lerobot_pocketdp3.pointcloud.sample_fixed_size`'s ValueError."""
        s = self.settings
        t1 = time.perf_counter()
        windows = self.windows_for(pose)
        points, depths = windows.back_project(np.asarray(metres).astype(np.float32, copy=False))
        t2 = time.perf_counter()
        cropped = np.compress(windows.inside(points, depths), points, axis=0)
        t3 = time.perf_counter()
        if s.max_points_before_fps is not None:
            cropped = thin_points(cropped, s.max_points_before_fps)
        t4 = time.perf_counter()
        out = sample_fixed_size(
            cropped, s.n_points, min_points=s.min_points, box=s.box, h=s.fps_tree_height, search_h=s.fps_search_height
        )
        if timings is not None:
            for stage, dt in zip(STAGES[1:], (t2 - t1, t3 - t2, t4 - t3, time.perf_counter() - t4), strict=True):
                timings[stage] = timings.get(stage, 0.0) + dt
        return out

    def convert_frame(self, frame: NDArray, timings: dict[str, float] | None = None) -> NDArray[np.float32]:
        """One (H, W) depth frame in its source unit -> (n_points, 3) float32; adds stage times to ``timings``."""
        t0 = time.perf_counter()
        d, n_valid = self._checked_metres(np.asarray(frame))
        if timings is not None:
            timings["units"] = timings.get("units", 0.0) + time.perf_counter() - t0
        try:
            return self.from_metres(d, timings=timings)
        except ValueError as err:
            raise ValueError(
                f"{self.name}: {err} ({n_valid} valid pixels back-projected; camera "
                f"{self.camera or '(no serial)'}): check the pose in the camera file and the "
                "crop box (--policy.depth_box)"
            ) from err

    def __call__(self, depth: Any, intrinsics: Any = None, extrinsics: Any = None) -> NDArray[np.float32]:
        """Depth of any accepted shape (numpy or torch) -> (..., n_points, 3) float32 numpy. With per-frame
        calibration, ``intrinsics`` (..., 3, 3) and ``extrinsics`` (..., 4, 4) of the same leading axes (or a
        prefix of them)."""
        if self.per_frame_calibration:
            return self._convert_calibrated(depth, intrinsics, extrinsics)
        if intrinsics is not None or extrinsics is not None:
            raise ValueError(f"{self.name}: the camera file gives the calibration; got per-frame matrices too")
        arr = _to_numpy(depth)
        h, w = self.intrinsics.height, self.intrinsics.width
        lead, _ = frame_layout(arr.shape, h, w)
        frames = arr.reshape(-1, h, w)  # (F, H, W): every layout flattens to this without a copy
        out = np.empty((len(frames), self.n_points, 3), dtype=np.float32)
        timings: dict[str, float] = {}
        for i, frame in enumerate(frames):
            out[i] = self.convert_frame(frame, timings)
        self.last_timings_ms = {k: 1e3 * v for k, v in timings.items()}
        return out.reshape(*lead, self.n_points, 3)

    # -- per-frame calibration -----------------------------------------------------------------------
    def converter(self, intrinsics: NDArray, extrinsics: NDArray, height: int, width: int) -> DepthToPointCloud:
        """The converter of one frame's calibration (built once while it repeats)."""
        k = np.ascontiguousarray(intrinsics, dtype=np.float64)
        t = np.ascontiguousarray(extrinsics, dtype=np.float64)
        key = k.tobytes() + t.tobytes() + np.array([height, width], dtype=np.int64).tobytes()
        conv = self._converters.get(key)
        if conv is not None:
            self._converters.move_to_end(key)
            return conv
        calib = CameraCalibration.from_frame(
            k,
            t,
            height=height,
            width=width,
            depth_scale=self.settings.depth_scale,
            source=f"{self.intrinsics_name} / {self.extrinsics_name}",
        )
        settings = replace(self.settings, intrinsics=calib.intrinsics, pose=calib.pose())
        conv = DepthToPointCloud(settings, name=self.name, camera=calib.serial or "")
        self._converters[key] = conv
        if len(self._converters) > self.cache_size:
            self._converters.popitem(last=False)
        return conv

    def _convert_calibrated(self, depth: Any, intrinsics: Any, extrinsics: Any) -> NDArray[np.float32]:
        if intrinsics is None or extrinsics is None:
            raise ValueError(
                f"{self.name}: frames carry their own calibration here; pass {self.intrinsics_name} and "
                f"{self.extrinsics_name} with the depth"
            )
        arr, k, t = _to_numpy(depth), _to_numpy(intrinsics), _to_numpy(extrinsics)
        if k.shape[-2:] != (3, 3) or t.shape[-2:] != (4, 4) or k.shape[:-2] != t.shape[:-2]:
            raise ValueError(
                f"{self.intrinsics_name} must be (..., 3, 3) and {self.extrinsics_name} (..., 4, 4) with the same "
                f"leading axes, got shapes {tuple(k.shape)} and {tuple(t.shape)}"
            )
        calib_lead = tuple(k.shape[:-2])
        lead, h, w = _calibrated_layout(arr.shape, calib_lead, self.name)
        pad = (1,) * (len(lead) - len(calib_lead))
        ks = np.broadcast_to(k.reshape(*calib_lead, *pad, 3, 3), (*lead, 3, 3)).reshape(-1, 3, 3)
        ts = np.broadcast_to(t.reshape(*calib_lead, *pad, 4, 4), (*lead, 4, 4)).reshape(-1, 4, 4)
        frames = arr.reshape(-1, h, w)
        out = np.empty((len(frames), self.n_points, 3), dtype=np.float32)
        timings: dict[str, float] = {}
        for i, frame in enumerate(frames):
            try:
                out[i] = self.converter(ks[i], ts[i], h, w).convert_frame(frame, timings)
            except ValueError as err:
                if not lead:
                    raise
                index = tuple(int(j) for j in np.unravel_index(i, lead))
                raise ValueError(f"frame {index} of {self.name} {tuple(arr.shape)}: {err}") from err
        self.last_timings_ms = {k_: 1e3 * v for k_, v in timings.items()}
        return out.reshape(*lead, self.n_points, 3)


def PointCloudPipeline(  # noqa: N802 - the former class's name, for the benchmarks that time its stages
    intrinsics: CameraIntrinsics, pose: CameraPose, box: CropBox, **values: Any
) -> DepthToPointCloud:
    """A :class:`DepthToPointCloud` of metric depth from a fixed camera: every pixel, no thinning; ``values`` are
    further :class:`PointCloudSettings` (``n_points``, ``min_points``, ``fps_tree_height``, ``fps_search_height``)."""
    return DepthToPointCloud(PointCloudSettings(box=box, intrinsics=intrinsics, pose=pose, **values))


def _calibrated_layout(shape: tuple[int, ...], lead: tuple[int, ...], name: str) -> tuple[tuple[int, ...], int, int]:
    """Leading axes and (H, W) of depth ``shape`` whose frames carry calibration with leading axes ``lead``.

    Of the layouts (..., 1, H, W), (..., H, W, 1) and (..., H, W), the one whose leading axes equal ``lead`` wins,
    else the first that ``lead`` is a prefix of (one calibration for a stack of frames).
    """
    candidates = []
    if len(shape) >= 3 and shape[-3] == 1:
        candidates.append((tuple(shape[:-3]), shape[-2], shape[-1]))
    if len(shape) >= 3 and shape[-1] == 1:
        candidates.append((tuple(shape[:-3]), shape[-3], shape[-2]))
    if len(shape) >= 2:
        candidates.append((tuple(shape[:-2]), shape[-2], shape[-1]))
    for match in (lambda c: c[0] == lead, lambda c: c[0][: len(lead)] == lead):
        for cand in candidates:
            if match(cand):
                return cand
    raise ValueError(
        f"{name}: depth of shape {tuple(shape)} does not fit calibration for leading axes {lead}: expected "
        f"(*lead, H, W), (*lead, H, W, 1) or (*lead, 1, H, W) with lead = {lead}"
    )


def _to_numpy(depth: Any) -> NDArray:
    if isinstance(depth, np.ndarray):
        return depth
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        torch = None
    if torch is not None and isinstance(depth, torch.Tensor):
        t = depth.detach()
        if t.device.type != "cpu":
            t = t.cpu()
        if t.dtype in (torch.uint16, torch.uint32):  # numpy conversion of torch's newer unsigned types
            return t.to(torch.int32 if t.dtype == torch.uint16 else torch.int64).numpy()
        if t.dtype in (torch.bfloat16, torch.float16):
            t = t.float()
        return t.numpy()
    return np.asarray(depth)
