"""The calibrated RealSense camera, its calibration in the dataset, and the calibrate CLI.

The RealSense SDK cannot be exercised here (no camera, no driver): ``pyrealsense2`` is replaced by
``tests/fixtures/fake_pyrealsense2.py`` and LeRobot's "is pyrealsense2 installed" check is patched out. Everything
else is real: LeRobot's camera factory, its RealSenseCamera read thread, LeRobotDataset's writer and its depth
video encoder, and the reader that decodes the depth back. The camera patches nothing in LeRobot: its
calibration reaches the dataset through the camera file it writes on connect or through per-frame keys.
"""

from __future__ import annotations

import json
import sys

import draccus
import numpy as np
import pytest

from fixtures.depth_scene import BLOCK_TOP, BOX, CAM_POS, KEY, ROT_OPENCV, H, W, calibration, record_dataset
from lerobot_pocketdp3.calibrate import main as calibrate_main
from lerobot_pocketdp3.camera import CameraCalibration, read_dataset_calibration
from lerobot_pocketdp3.cameras import RealSenseCalibratedCamera, RealSenseCalibratedCameraConfig
from lerobot_pocketdp3.cameras.realsense import rotate_intrinsics
from lerobot_pocketdp3.depth import DepthToPointCloud, box_from_values


@pytest.fixture
def fake_rs(monkeypatch):
    from lerobot.cameras.realsense import camera_realsense

    from fixtures import fake_pyrealsense2

    mod = fake_pyrealsense2.as_module()
    fake_pyrealsense2.DEVICE.depth_scale = 1e-3
    fake_pyrealsense2.DEVICE.calibration = calibration()
    monkeypatch.setitem(sys.modules, "pyrealsense2", mod)
    monkeypatch.setattr(camera_realsense, "rs", mod)
    monkeypatch.setattr(camera_realsense, "require_package", lambda *a, **k: None)
    return fake_pyrealsense2.DEVICE


def camera_config(**kwargs) -> RealSenseCalibratedCameraConfig:
    return RealSenseCalibratedCameraConfig(
        serial_number_or_name="123456789012",
        fps=30,
        width=W,
        height=H,
        use_depth=True,
        use_rgb=False,
        warmup_s=1,
        **kwargs,
    )


def test_selectable_in_robot_cameras():
    from lerobot.robots.so_follower import SOFollowerRobotConfig

    cfg = draccus.parse(
        SOFollowerRobotConfig,
        args=[
            "--port=/dev/null",
            "--cameras={top: {type: intelrealsense_calibrated, serial_number_or_name: '123456789012', "
            "width: 640, height: 480, fps: 30, use_depth: true, name: top}}",
        ],
    )
    assert isinstance(cfg.cameras["top"], RealSenseCalibratedCameraConfig)
    assert cfg.cameras["top"].name == "top"
    with pytest.raises(ValueError, match="set use_depth: true"):
        RealSenseCalibratedCameraConfig(serial_number_or_name="1", use_depth=False)


def test_importing_the_camera_patches_no_lerobot_class():
    """In a fresh interpreter (the camera is already imported here): LeRobotDataset is the same before and after."""
    import subprocess

    code = (
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
        "before = dict(vars(LeRobotDataset))\n"
        "import lerobot_pocketdp3, lerobot_pocketdp3.cameras\n"
        "changed = sorted(k for k in before if vars(LeRobotDataset).get(k) is not before[k])\n"
        "assert dict(vars(LeRobotDataset)) == before, changed\n"
        "assert LeRobotDataset.save_episode.__module__ == 'lerobot.datasets.lerobot_dataset'\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("model", "depth_scale", "route"),
    [("D455", 1e-3, "camera file"), ("L515", 2.5e-4, "camera file"), ("L515", 2.5e-4, "per-frame keys")],
)
def test_camera_calibration_goes_into_the_dataset(fake_rs, tmp_path, model, depth_scale, route):
    """Recorded as lerobot-record does, the calibration reaches the dataset by a public route: the camera file
    the camera writes on connect, attached by the calibrate CLI; or the camera's per-frame keys, written by a
    recording loop with LeRobot's writer. Either way the step makes the block's points from what LeRobot decodes."""
    from lerobot.cameras.utils import make_cameras_from_configs
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_pocketdp3.camera import frame_calibration_features

    fake_rs.depth_scale = depth_scale
    fake_rs.calibration = calibration(depth_scale=depth_scale)
    pose_file = calibration().save(tmp_path / "pose.json")  # the extrinsic pose, from a hand-eye calibration
    cam_file = tmp_path / "top.json"
    cams = make_cameras_from_configs(
        {"top": camera_config(camera_file=str(cam_file), pose_file=str(pose_file), name="top")}
    )
    cam = cams["top"]
    assert isinstance(cam, RealSenseCalibratedCamera)  # LeRobot's factory found the plugin class
    cam.connect()
    try:
        calib = cam.calibration
        assert calib.depth_scale == depth_scale and calib.serial == "123456789012"
        assert calib.intrinsics == fake_rs.calibration.intrinsics
        assert CameraCalibration.load(cam_file) == calib and calib.has_pose
        depth = cam.read_depth()
        assert depth.shape == (H, W, 1) and depth.dtype == np.uint16
        root = tmp_path / "ds"
        if route == "camera file":
            record_dataset(root, 3, cam.read_depth)
        else:
            record_dataset(
                root, 3, cam.read_depth, extra_features=frame_calibration_features("top"), extra_values=cam.frame_values
            )
    finally:
        cam.disconnect()
    ds = LeRobotDataset("local/rs", root=root)
    depth_mm = ds[1][KEY]  # LeRobot decodes "millimetres" (raw units, as it assumes mm); the step applies the scale
    assert depth_mm.shape == (1, H, W)
    if route == "camera file":
        assert read_dataset_calibration(root, KEY) is None  # nothing stored behind LeRobot's back
        assert calibrate_main(["--root", str(root), "--depth-key", KEY, "--camera-file", str(cam_file)]) == 0
        assert read_dataset_calibration(root, KEY) == calib
        step = DepthToPointCloud.from_calibration(
            calibration=read_dataset_calibration(root, KEY), box=box_from_values(BOX), n_points=128
        )
        pts = step(depth_mm)
    else:
        item = LeRobotDataset("local/rs", root=root)[1]
        k, t = item["observation.intrinsics.top"].numpy(), item["observation.extrinsics.top"].numpy()
        np.testing.assert_array_equal(k, calib.intrinsics_matrix())
        np.testing.assert_array_equal(t, calib.extrinsics_matrix())
        assert read_dataset_calibration(root, KEY) is None
        step = DepthToPointCloud.per_frame(box=box_from_values(BOX), n_points=128, depth_scale=depth_scale)
        pts = step(depth_mm, k, t)
    np.testing.assert_allclose(pts[:, 2], BLOCK_TOP, atol=3e-3)  # codec: ~1.5 mm per code at 0.9 m


def test_rotated_camera_intrinsics_project_consistently():
    from lerobot.cameras.configs import Cv2Rotation

    intr = calibration().intrinsics
    p = np.array([0.05, -0.02, 0.8])  # OpenCV camera frame
    u, v = intr.fx * p[0] / p[2] + intr.cx, intr.fy * p[1] / p[2] + intr.cy
    cases = {
        Cv2Rotation.ROTATE_90: ((H - 1 - v, u), np.array([-p[1], p[0], p[2]])),
        Cv2Rotation.ROTATE_270: ((v, W - 1 - u), np.array([p[1], -p[0], p[2]])),
        Cv2Rotation.ROTATE_180: ((W - 1 - u, H - 1 - v), np.array([-p[0], -p[1], p[2]])),
    }
    for rot, ((u2, v2), q) in cases.items():
        r = rotate_intrinsics(intr, rot)
        assert (r.fx * q[0] / q[2] + r.cx, r.fy * q[1] / q[2] + r.cy) == pytest.approx((u2, v2)), rot


@pytest.mark.slow
def test_calibrate_cli_writes_intrinsics_and_pose_into_a_dataset(fake_rs, tmp_path, capsys):
    from fixtures.depth_scene import depth_raw

    root = tmp_path / "plain"
    record_dataset(root, 2, depth_raw)  # LeRobot's own RealSense camera: no calibration stored
    assert read_dataset_calibration(root, KEY) is None
    intr = calibration().intrinsics
    pose = ["--pose-position", *map(str, CAM_POS), "--pose-rotation", *[str(x) for r in ROT_OPENCV for x in r]]
    bad = ["--fx", "400", "--fy", "400", "--cx", "639.5", "--cy", "359.5", "--width", "1280", "--height", "720"]
    assert calibrate_main(["--root", str(root), "--depth-key", KEY, *bad]) == 2
    assert "the camera file is for (H, W) = (720, 1280)" in capsys.readouterr().err
    args = [
        "--fx",
        str(intr.fx),
        "--fy",
        str(intr.fy),
        "--cx",
        str(intr.cx),
        "--cy",
        str(intr.cy),
        "--width",
        str(W),
        "--height",
        str(H),
        "--serial",
        "42",
    ]
    assert calibrate_main(["--root", str(root), "--depth-key", KEY, *args]) == 0
    assert "no pose yet" in capsys.readouterr().out
    assert (
        calibrate_main(
            ["--root", str(root), "--depth-key", KEY, *pose, "--out-camera-file", str(tmp_path / "cam.json")]
        )
        == 0
    )  # intrinsics kept from the dataset, pose added
    stored = read_dataset_calibration(root, KEY)
    assert stored.serial == "42" and stored.intrinsics == intr
    np.testing.assert_allclose(stored.pose().rotation_array, calibration().pose().rotation_array)
    assert CameraCalibration.load(tmp_path / "cam.json") == stored
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"][KEY]["info"]["is_depth_map"] is True  # LeRobot's own entries untouched
    # Intrinsics straight from the (fake) device.
    assert (
        calibrate_main(
            [
                "--from-realsense",
                "123456789012",
                "--width",
                str(W),
                "--height",
                str(H),
                "--out-camera-file",
                str(tmp_path / "dev.json"),
            ]
        )
        == 0
    )
    assert CameraCalibration.load(tmp_path / "dev.json").model.startswith("Intel RealSense D455")
