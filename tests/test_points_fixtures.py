"""The one depth -> points converter reproduces, bit for bit, the points of the five paths it replaced.

The reference frames in ``tests/fixtures/points`` were written by ``make_points_fixtures.py`` with the code before
the paths became one: MetaWorld's fused back-projection, Adroit's two-stage path, the processor step with a camera
file (raw and float depth) and with per-frame calibration, and the stage pipeline. Every input the conversion reads
is stored with the points, so no simulator runs here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lerobot_pocketdp3.camera import CameraCalibration
from lerobot_pocketdp3.depth import DepthToPointCloud, PointCloudPipeline, PointCloudSettings, box_from_values
from lerobot_pocketdp3.pointcloud import CameraIntrinsics, CameraPose
from lerobot_pocketdp3.processor_pocketdp3 import DepthToPointCloudStep

FIXTURES = Path(__file__).parent / "fixtures" / "points"
KEY = "observation.images.top_depth"


def load(name: str) -> dict:
    with np.load(FIXTURES / f"{name}.npz") as z:
        return {k: z[k] for k in z.files}


def metres(f: dict) -> np.ndarray:
    return f["depth"].astype(np.float32) * np.float32(f["depth_unit"])


@pytest.mark.parametrize("suite", ["metaworld", "adroit"])
def test_sim_camera_points_are_the_recorded_ones(suite):
    """The sims' settings (every pixel, metres, no thinning), the pose given with the frame."""
    f = load(suite)
    fx, fy, cx, cy, w, h = f["intrinsics"]
    intr = CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(w), height=int(h))
    settings = PointCloudSettings(box=box_from_values(f["box"]), intrinsics=intr, n_points=int(f["n_points"]))
    pose = CameraPose.from_arrays(f["position"], f["rotation"])
    points = DepthToPointCloud(settings).from_metres(metres(f), pose)
    assert points.dtype == np.float32 and points.shape == f["points"].shape
    assert np.array_equal(points, f["points"])


@pytest.mark.parametrize("name", ["raw", "float_mm"])
def test_camera_file_step_points_and_saved_config_are_the_recorded_ones(name):
    f = load("camera_file")
    saved = json.loads(str(f[f"{name}_config"]))
    step = DepthToPointCloudStep(**saved)  # a checkpoint's saved step loads
    assert step.get_config() == saved  # and saves the same names and values
    depth = f["depth"] if name == "raw" else f["depth"].astype(np.float32)
    points = step.observation({KEY: depth})["observation.pointcloud"].numpy()
    assert np.array_equal(points, f[f"{name}_points"])
    # The converter on its own, from the camera file, gives the same.
    calib = CameraCalibration.from_dict(json.loads(str(f["camera"])))
    values = {k: v for k, v in saved.items() if k not in ("depth_key", "camera", "keep_depth", "box")}
    conv = DepthToPointCloud.from_calibration(calib, box_from_values(saved["box"]), **values)
    assert np.array_equal(conv(depth), f[f"{name}_points"])


def test_per_frame_step_points_are_the_recorded_ones():
    f = load("per_frame")
    saved = json.loads(str(f["config"]))
    step = DepthToPointCloudStep(**saved)
    assert step.get_config() == saved
    obs = {KEY: f["depth"], saved["intrinsics_key"]: f["intrinsics"], saved["extrinsics_key"]: f["extrinsics"]}
    points = step.observation(obs)["observation.pointcloud"].numpy()
    assert points.shape == (2, 64, 3)
    assert np.array_equal(points, f["points"])


@pytest.mark.parametrize("search", [None, 4])
def test_stage_pipeline_points_are_the_recorded_ones(search):
    f = load("pipeline")
    calib = CameraCalibration.from_dict(json.loads(str(f["camera"])))
    box = box_from_values((-0.3, -0.3, 0.05, 0.3, 0.3, 0.5))
    pipe = PointCloudPipeline(calib.intrinsics, calib.pose(), box, n_points=200, fps_search_height=search)
    assert np.array_equal(pipe(metres(f)), f[f"points_search_{search or 'default'}"])
    # The stages one by one give the converter's cloud.
    assert np.array_equal(pipe.sample(pipe.crop(pipe.world_points(metres(f)))), pipe(metres(f)))
