"""A stand-in for ``pyrealsense2`` (Intel's RealSense SDK): no camera exists on the test machine.

It implements only what LeRobot's RealSenseCamera and the calibrated subclass call, and streams the synthetic
scene of ``depth_scene`` (raw uint16 in the device's units) with a D455-like depth intrinsics and depth scale.
"""

from __future__ import annotations

import types

import numpy as np

from depth_scene import depth_raw

SERIAL = "123456789012"
MODEL = "Intel RealSense D455 (fake)"


class _Enum:
    def __init__(self, *names: str):
        for n in names:
            setattr(self, n, n)


stream = _Enum("color", "depth")
format = _Enum("rgb8", "z16")  # noqa: A001  (the SDK's name)
camera_info = _Enum(
    "serial_number", "name", "firmware_version", "usb_type_descriptor", "physical_port", "product_id", "product_line"
)


class intrinsics:  # noqa: N801  (the SDK's name)
    def __init__(self, width, height, fx, fy, ppx, ppy):
        self.width, self.height, self.fx, self.fy, self.ppx, self.ppy = width, height, fx, fy, ppx, ppy
        self.coeffs = [0.0] * 5
        self.model = "brown_conrady"


class _StreamProfile:
    def __init__(self, device: _Device, kind: str):
        self.device, self.kind = device, kind

    def as_video_stream_profile(self):
        return self

    def fps(self):
        return self.device.fps

    def width(self):
        return self.device.width

    def height(self):
        return self.device.height

    def get_intrinsics(self):
        return self.device.intrinsics()


class _DepthSensor:
    def __init__(self, scale):
        self.scale = scale

    def get_depth_scale(self):
        return self.scale

    def get_info(self, key):
        return "Stereo Module"


class _Device:
    """The one fake camera; tests set ``width``, ``height``, ``depth_scale`` and ``intrinsics`` on it."""

    def __init__(self):
        self.width, self.height, self.fps = 640, 480, 30
        self.depth_scale = 1e-3
        self.calibration = None  # a depth_scene calibration the frames are rendered with

    def intrinsics(self):
        i = self.calibration.intrinsics
        return intrinsics(i.width, i.height, i.fx, i.fy, i.cx, i.cy)

    def get_info(self, key):
        return {camera_info.serial_number: SERIAL, camera_info.name: MODEL}.get(key, "fake")

    def first_depth_sensor(self):
        return _DepthSensor(self.depth_scale)

    def query_sensors(self):
        return [self.first_depth_sensor()]

    def hardware_reset(self):
        pass


DEVICE = _Device()


class _Frame:
    def __init__(self, data):
        self.data = data

    def get_data(self):
        return self.data


class _Frames:
    def get_color_frame(self):
        return _Frame(np.zeros((DEVICE.height, DEVICE.width, 3), dtype=np.uint8))

    def get_depth_frame(self):
        return _Frame(depth_raw(DEVICE.calibration)[..., 0])


class _Profile:
    def get_stream(self, kind):
        return _StreamProfile(DEVICE, kind)

    def get_device(self):
        return DEVICE


class pipeline:  # noqa: N801
    def start(self, config):
        return _Profile()

    def try_wait_for_frames(self, timeout_ms=10000):
        return True, _Frames()

    def stop(self):
        pass


class config:  # noqa: N801
    def enable_device(self, serial):
        self.serial = serial

    def enable_stream(self, *args):
        pass


class context:  # noqa: N801
    def query_devices(self):
        return [DEVICE]


def as_module() -> types.ModuleType:
    mod = types.ModuleType("pyrealsense2")
    for name in ("stream", "format", "camera_info", "intrinsics", "pipeline", "config", "context", "DEVICE"):
        setattr(mod, name, globals()[name])
    return mod
