"""LeRobot cameras that record their calibration with the data.

Importing this package registers the camera type ``intelrealsense_calibrated`` (selectable as
``--robot.cameras='{top: {type: intelrealsense_calibrated, serial_number_or_name: "...", use_depth: true, ...}}'``
in lerobot-record and lerobot-rollout). LeRobot builds a plugin camera by its config class name: the camera
class must be importable from this package, hence the re-export.
"""

from lerobot_pocketdp3.cameras.realsense import (
    RealSenseCalibratedCamera,
    RealSenseCalibratedCameraConfig,
    attach_connected_calibrations,
    install_dataset_hook,
)

__all__ = [
    "RealSenseCalibratedCamera",
    "RealSenseCalibratedCameraConfig",
    "attach_connected_calibrations",
    "install_dataset_hook",
]

install_dataset_hook()
