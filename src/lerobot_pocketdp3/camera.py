"""The camera file: a depth camera's intrinsics, depth scale, serial and camera-to-robot-base pose.

One small JSON document, written by the calibrated RealSense camera (:mod:`lerobot_pocketdp3.cameras`), by
``python -m lerobot_pocketdp3.calibrate`` and by the MetaWorld depth recorder, and read by the depth ->
point-cloud step::

    {
      "format": "pocketdp3-camera/1",
      "serial": "123456789012",
      "model": "Intel RealSense D455",
      "width": 640, "height": 480,
      "fx": 386.1, "fy": 386.1, "cx": 319.5, "cy": 239.5,
      "depth_scale": 0.001,
      "pose": {"frame": "opencv", "position": [0.6, 0.0, 0.5], "rotation": [[...], [...], [...]]}
    }

* ``fx, fy, cx, cy`` are the *depth* stream's pinhole intrinsics in pixels, for a ``width`` x ``height``
  depth image (row 0 at the top). Point clouds use depth only, so depth need not be aligned to colour.
* ``depth_scale`` is metres per raw depth unit (0.001 for a D4xx; 0.00025 for an L515).
* ``pose`` maps camera to robot base: ``p_base = rotation @ p_cam + position`` (metres). ``frame`` names the
  camera axes it is written for: ``"opencv"`` (x right, y down, z forward: what RealSense, OpenCV and most
  hand-eye calibrations give) or ``"opengl"`` (x right, y up, looking along -z: MuJoCo's). ``pose`` may be
  ``null`` until the camera is calibrated extrinsically.

In a LeRobotDataset the same document lives in ``meta/info.json`` under
``features[<depth key>]["info"]["camera_calibration"]`` (:func:`read_dataset_calibration`,
:func:`write_dataset_calibration`).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from lerobot_pocketdp3.pointcloud import CameraIntrinsics, CameraPose

__all__ = [
    "CALIBRATION_INFO_KEY",
    "CAMERA_FILE_FORMAT",
    "CameraCalibration",
    "PoseFrame",
    "read_dataset_calibration",
    "write_dataset_calibration",
]

CAMERA_FILE_FORMAT = "pocketdp3-camera/1"
CALIBRATION_INFO_KEY = "camera_calibration"
"""Key of the camera file inside a depth feature's ``info`` in a dataset's ``meta/info.json``."""

PoseFrame = Literal["opencv", "opengl"]
_POSE_FRAMES = ("opencv", "opengl")
# OpenCV camera axes in OpenGL camera coordinates (and back: the matrix is its own inverse).
_CV_GL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraCalibration:
    """A depth camera's calibration (see the module docstring for the file).

    Args:
        intrinsics: depth-stream intrinsics, with the depth image's size.
        depth_scale: metres per raw depth unit.
        serial: the camera's serial number ("" when unknown).
        model: the camera's model name ("" when unknown).
        pose_position: (3,) camera position in the robot base frame, metres; None when not calibrated.
        pose_rotation: (3, 3) camera axes (columns) in the robot base frame; None when not calibrated.
        pose_frame: which camera axes ``pose_rotation`` is written for, "opencv" or "opengl".
    """

    intrinsics: CameraIntrinsics
    depth_scale: float = 1e-3
    serial: str = ""
    model: str = ""
    pose_position: tuple[float, float, float] | None = None
    pose_rotation: tuple[tuple[float, float, float], ...] | None = None
    pose_frame: PoseFrame = "opencv"

    def __post_init__(self) -> None:
        if not (isinstance(self.depth_scale, int | float) and self.depth_scale > 0):
            raise ValueError(f"depth_scale must be positive metres per raw unit, got {self.depth_scale!r}")
        if self.pose_frame not in _POSE_FRAMES:
            raise ValueError(f"pose frame must be one of {_POSE_FRAMES}, got {self.pose_frame!r}")
        if (self.pose_position is None) != (self.pose_rotation is None):
            raise ValueError("a camera pose needs both a position and a rotation, got only one of them")
        if self.pose_position is not None:
            CameraPose(position=self.pose_position, rotation=self.pose_rotation)  # validates shapes, orthonormality

    # -- the pose --------------------------------------------------------------------------------
    @property
    def has_pose(self) -> bool:
        return self.pose_position is not None

    def pose(self) -> CameraPose:
        """The camera-to-base pose in :mod:`lerobot_pocketdp3.pointcloud`'s (OpenGL) camera axes."""
        if self.pose_position is None or self.pose_rotation is None:
            raise ValueError(
                f"camera {self.serial or '(no serial)'} has no extrinsic pose: write one with "
                "`python -m lerobot_pocketdp3.calibrate --pose-position X Y Z --pose-rotation ...`"
            )
        rot = np.asarray(self.pose_rotation, dtype=np.float64)
        if self.pose_frame == "opencv":
            rot = rot @ _CV_GL
        return CameraPose.from_arrays(np.asarray(self.pose_position), rot)

    def with_pose(self, position: NDArray, rotation: NDArray, frame: PoseFrame = "opencv") -> CameraCalibration:
        """A copy with a camera-to-base pose: position (3,), rotation (3, 3) or row-major (9,)."""
        pos = np.asarray(position, dtype=np.float64).reshape(-1)
        rot = np.asarray(rotation, dtype=np.float64)
        if pos.shape != (3,):
            raise ValueError(f"pose position must have 3 values, got shape {np.shape(position)}")
        if rot.size != 9:
            raise ValueError(f"pose rotation must have 9 values (3 x 3, row-major), got {rot.size}")
        rot = rot.reshape(3, 3)
        return replace(
            self,
            pose_position=tuple(pos.tolist()),
            pose_rotation=tuple(tuple(r) for r in rot.tolist()),
            pose_frame=frame,
        )

    # -- JSON ------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        i = self.intrinsics
        pose = None
        if self.pose_position is not None:
            pose = {
                "frame": self.pose_frame,
                "position": list(self.pose_position),
                "rotation": [list(r) for r in self.pose_rotation],
            }
        return {
            "format": CAMERA_FILE_FORMAT,
            "serial": self.serial,
            "model": self.model,
            "width": i.width,
            "height": i.height,
            "fx": i.fx,
            "fy": i.fy,
            "cx": i.cx,
            "cy": i.cy,
            "depth_scale": self.depth_scale,
            "pose": pose,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "camera file") -> CameraCalibration:
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a JSON object, got {type(d).__name__}")
        fmt = d.get("format", CAMERA_FILE_FORMAT)
        if fmt != CAMERA_FILE_FORMAT:
            raise ValueError(f"{source}: unknown format {fmt!r}, expected {CAMERA_FILE_FORMAT!r}")
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if d.get(k) is None]
        if missing:
            raise ValueError(
                f"{source}: missing intrinsics {missing}; write the camera file with the calibrated camera "
                "or `python -m lerobot_pocketdp3.calibrate`"
            )
        try:
            intr = CameraIntrinsics(
                fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                width=int(d["width"]), height=int(d["height"]),
            )
            pose = d.get("pose")
            calib = cls(
                intrinsics=intr,
                depth_scale=float(d.get("depth_scale", 1e-3)),
                serial=str(d.get("serial") or ""),
                model=str(d.get("model") or ""),
            )
            if pose is not None:
                calib = calib.with_pose(pose["position"], pose["rotation"], pose.get("frame", "opencv"))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source}: {err}") from err
        return calib

    def save(self, path: str | Path) -> Path:
        """Write the camera file atomically (a temporary file renamed into place)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> CameraCalibration:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"camera file {path} does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"camera file {path} is not valid JSON: {err}") from err
        return cls.from_dict(data, source=f"camera file {path}")


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _info_path(root: str | Path) -> Path:
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    return path


def _depth_feature(features: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    if key not in features:
        depth = [k for k, ft in features.items() if (ft.get("info") or {}).get("is_depth_map")]
        raise KeyError(f"{where} has no feature {key!r}; its depth features are {depth}")
    return features[key]


def read_dataset_calibration(features_or_root: dict[str, Any] | str | Path, key: str) -> CameraCalibration | None:
    """The camera file stored with depth feature ``key``, or None when the dataset has none.

    Args:
        features_or_root: a dataset's ``meta.features`` dict, or the dataset's root directory.
        key: the depth feature, e.g. ``observation.images.top_depth``.
    """
    if isinstance(features_or_root, dict):
        features, where = features_or_root, "the dataset"
    else:
        path = _info_path(features_or_root)
        features, where = json.loads(path.read_text())["features"], str(features_or_root)
    info = _depth_feature(features, key, where).get("info") or {}
    d = info.get(CALIBRATION_INFO_KEY)
    return None if d is None else CameraCalibration.from_dict(d, source=f"{where}, feature {key!r}")


def write_dataset_calibration(root: str | Path, key: str, calibration: CameraCalibration) -> Path:
    """Store ``calibration`` with depth feature ``key`` in ``<root>/meta/info.json`` (atomic rewrite).

    The feature's resolution must match the calibration's: (H, W, 1) as recorded, or (1, H, W).
    """
    path = _info_path(root)
    info = json.loads(path.read_text())
    ft = _depth_feature(info["features"], key, str(root))
    shape = tuple(ft.get("shape") or ())
    hw = (calibration.intrinsics.height, calibration.intrinsics.width)
    if hw not in (shape[:2], shape[-2:]):
        raise ValueError(
            f"feature {key!r} of {root} has shape {shape} but the camera file is for (H, W) = {hw}: "
            "use the camera file of the camera and resolution that recorded it"
        )
    ft.setdefault("info", {})[CALIBRATION_INFO_KEY] = calibration.to_dict()
    _atomic_write_text(path, json.dumps(info, indent=4) + "\n")
    return path
