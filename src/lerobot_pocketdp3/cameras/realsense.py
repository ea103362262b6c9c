"""A RealSense camera that reads its depth intrinsics and depth scale and writes them into the dataset.

LeRobot 0.6.1's :class:`~lerobot.cameras.realsense.RealSenseCamera` streams depth as raw uint16 and assumes
millimetres; it never queries the depth scale and exposes no intrinsics. This subclass (camera type
``intelrealsense_calibrated``, everything else unchanged) reads, on ``connect()``:

* the depth stream's intrinsics (``fx, fy, ppx, ppy`` at the streamed resolution, turned with ``rotation``),
* the depth sensor's scale (metres per raw unit: 0.001 on a D4xx, 0.00025 on an L515),
* the serial number and model name,

into :attr:`RealSenseCalibratedCamera.calibration` (a :class:`~lerobot_pocketdp3.camera.CameraCalibration`),
merged with the extrinsic pose of ``pose_file`` when given, and writes it to ``camera_file`` when given.
While it is connected, every ``LeRobotDataset.save_episode()`` in the process (lerobot-record's) stores the
calibration with the matching depth feature in ``meta/info.json`` (:func:`attach_connected_calibrations`).

Point clouds need depth only, so depth is not aligned to colour; the intrinsics are the depth stream's.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass, replace
from typing import Any

from lerobot.cameras.configs import CameraConfig, Cv2Rotation
from lerobot.cameras.realsense import camera_realsense
from lerobot.cameras.realsense.camera_realsense import RealSenseCamera
from lerobot.cameras.realsense.configuration_realsense import RealSenseCameraConfig

from lerobot_pocketdp3.camera import CALIBRATION_INFO_KEY, CameraCalibration
from lerobot_pocketdp3.pointcloud import CameraIntrinsics

__all__ = [
    "RealSenseCalibratedCamera",
    "RealSenseCalibratedCameraConfig",
    "attach_connected_calibrations",
    "install_dataset_hook",
    "rotate_intrinsics",
]

logger = logging.getLogger(__name__)

_CONNECTED: weakref.WeakSet[RealSenseCalibratedCamera] = weakref.WeakSet()


@CameraConfig.register_subclass("intelrealsense_calibrated")
@dataclass
class RealSenseCalibratedCameraConfig(RealSenseCameraConfig):
    """LeRobot's RealSense camera config plus where its calibration goes.

    Args:
        name: the camera's key in ``--robot.cameras`` (its depth feature is ``observation.images.<name>_depth``);
            needed only to tell apart several depth cameras of the same resolution.
        camera_file: write the camera file (intrinsics, depth scale, serial, pose) here on connect.
        pose_file: a camera file whose extrinsic pose (camera to robot base) is merged into the calibration.
    """

    name: str | None = None
    camera_file: str | None = None
    pose_file: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.use_depth:
            raise ValueError("intelrealsense_calibrated records depth calibration: set use_depth: true "
                             "(use type intelrealsense for a colour-only camera)")


def rotate_intrinsics(intr: CameraIntrinsics, rotation: Cv2Rotation) -> CameraIntrinsics:
    """Intrinsics of the image LeRobot delivers after its ``rotation`` (cv2.rotate) of the sensor image."""
    w, h = intr.width, intr.height
    if rotation == Cv2Rotation.NO_ROTATION:
        return intr
    if rotation == Cv2Rotation.ROTATE_180:
        return replace(intr, cx=w - 1 - intr.cx, cy=h - 1 - intr.cy)
    if rotation == Cv2Rotation.ROTATE_90:  # clockwise: new (u', v') = (h - 1 - v, u)
        return CameraIntrinsics(fx=intr.fy, fy=intr.fx, cx=h - 1 - intr.cy, cy=intr.cx, width=h, height=w)
    if rotation == Cv2Rotation.ROTATE_270:  # counter-clockwise: new (u', v') = (v, w - 1 - u)
        return CameraIntrinsics(fx=intr.fy, fy=intr.fx, cx=intr.cy, cy=w - 1 - intr.cx, width=h, height=w)
    raise ValueError(f"unknown rotation {rotation!r}")


class RealSenseCalibratedCamera(RealSenseCamera):
    """LeRobot's RealSense camera that knows its depth calibration (see the module docstring)."""

    def __init__(self, config: RealSenseCalibratedCameraConfig):
        super().__init__(config)
        self.calibration: CameraCalibration | None = None

    def connect(self, warmup: bool = True) -> None:
        super().connect(warmup)
        self.calibration = self.read_calibration()
        if self.config.camera_file:
            self.calibration.save(self.config.camera_file)
            logger.info("%s: camera file written to %s", self, self.config.camera_file)
        _CONNECTED.add(self)

    def read_calibration(self) -> CameraCalibration:
        """Depth intrinsics, depth scale, serial and model from the device (and the pose file's pose)."""
        rs = camera_realsense.rs
        profile = self.rs_profile
        if profile is None:
            raise RuntimeError(f"{self}: connect() before reading the calibration")
        depth_profile = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        ri = depth_profile.get_intrinsics()
        if any(abs(c) > 1e-6 for c in getattr(ri, "coeffs", ())):
            logger.warning("%s: the depth stream reports distortion %s, which the point cloud ignores (pinhole)",
                           self, list(ri.coeffs))
        intr = rotate_intrinsics(
            CameraIntrinsics(fx=ri.fx, fy=ri.fy, cx=ri.ppx, cy=ri.ppy, width=ri.width, height=ri.height),
            Cv2Rotation(self.config.rotation),
        )
        device = profile.get_device()
        calib = CameraCalibration(
            intrinsics=intr,
            depth_scale=float(device.first_depth_sensor().get_depth_scale()),
            serial=str(device.get_info(rs.camera_info.serial_number)),
            model=str(device.get_info(rs.camera_info.name)),
        )
        if self.config.pose_file:
            posed = CameraCalibration.load(self.config.pose_file)
            if posed.has_pose:
                calib = replace(calib, pose_position=posed.pose_position, pose_rotation=posed.pose_rotation,
                                pose_frame=posed.pose_frame)
            else:
                logger.warning("%s: pose file %s holds no pose", self, self.config.pose_file)
        return calib

    def disconnect(self) -> None:
        _CONNECTED.discard(self)
        super().disconnect()


def _depth_feature_hw(ft: dict[str, Any]) -> tuple[int, int]:
    shape = tuple(ft.get("shape") or ())
    return (shape[0], shape[1]) if len(shape) == 3 and shape[2] == 1 else tuple(shape[-2:])


def attach_connected_calibrations(dataset: Any) -> list[str]:
    """Store the calibration of every connected calibrated camera with its depth feature in ``dataset``.

    A camera matches the depth feature ``observation.images.<name>_depth`` when its config names it, else the
    one depth feature of its resolution. Features that already hold a calibration are left alone. Returns the
    keys written.
    """
    cams = [c for c in list(_CONNECTED) if c.calibration is not None]
    if not cams:
        return []
    meta = dataset.meta
    features = meta.info.features
    written = []
    for key in meta.depth_keys:
        info = features[key].setdefault("info", {})
        if info.get(CALIBRATION_INFO_KEY) is not None:
            continue
        named = [c for c in cams if c.config.name and key == f"observation.images.{c.config.name}_depth"]
        hw = _depth_feature_hw(features[key])
        same_size = [c for c in cams if (c.calibration.intrinsics.height, c.calibration.intrinsics.width) == hw]
        match = named or (same_size if len(same_size) == 1 else [])
        if len(match) != 1:
            if same_size:
                logger.warning("%s: %d calibrated cameras of resolution %s; set `name:` in their camera configs "
                               "to tell which records it", key, len(same_size), hw)
            continue
        info[CALIBRATION_INFO_KEY] = match[0].calibration.to_dict()
        written.append(key)
    if written:
        from lerobot.datasets.io_utils import write_info

        write_info(meta.info, meta.root)
        logger.info("camera calibration stored with %s in %s", written, meta.root)
    return written


def install_dataset_hook() -> None:
    """Make ``LeRobotDataset.save_episode`` store connected cameras' calibrations (idempotent)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    original = LeRobotDataset.save_episode
    if getattr(original, "_pocketdp3_calibration_hook", False):
        return

    def save_episode(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        try:
            attach_connected_calibrations(self)
        except Exception:  # never lose an episode over its metadata
            logger.exception("could not store the camera calibration with the dataset")
        return result

    save_episode._pocketdp3_calibration_hook = True
    save_episode.__wrapped__ = original
    save_episode.__doc__ = original.__doc__
    LeRobotDataset.save_episode = save_episode
