"""The depth -> point-cloud conversion and its processor step: units, shapes, geometry, errors, saving."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import PolicyProcessorPipeline

from fixtures.depth_scene import BLOCK_HALF, BLOCK_TOP, BOX, H, W, calibration, depth_metres, depth_raw
from lerobot_pocketdp3.camera import CameraCalibration, read_dataset_calibration
from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config
from lerobot_pocketdp3.depth import DepthToPointCloud, box_from_values
from lerobot_pocketdp3.pointcloud import CameraIntrinsics, stride_depth, stride_intrinsics, thin_points
from lerobot_pocketdp3.processor_pocketdp3 import DepthToPointCloudStep, make_pocketdp3_pre_post_processors

KEY = "observation.images.top_depth"


def converter(**kwargs) -> DepthToPointCloud:
    kwargs.setdefault("calibration", calibration())
    return DepthToPointCloud.from_calibration(box=box_from_values(BOX), n_points=256, **kwargs)


def test_points_lie_on_the_block_top():
    pts = converter()(depth_metres() * 1000.0)  # LeRobot's reader: float millimetres
    assert pts.shape == (256, 3) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[:, 2], BLOCK_TOP, atol=1e-5)
    assert np.abs(pts[:, :2]).max() <= BLOCK_HALF + 2e-3
    # FPS spreads the points over the whole block top, not one corner.
    assert pts[:, 0].min() < -0.08 and pts[:, 0].max() > 0.08


@pytest.mark.parametrize(
    ("name", "depth_scale", "make", "float_unit"),
    [
        ("float mm (LeRobot's reader)", 1e-3, lambda c: depth_metres(c) * 1000.0, "mm"),
        ("float m", 1e-3, lambda c: depth_metres(c), "m"),
        ("raw uint16, D4xx scale 1 mm", 1e-3, lambda c: depth_raw(c), "mm"),
        ("raw uint16, L515 scale 0.25 mm", 2.5e-4, lambda c: depth_raw(c), "mm"),
        # LeRobot records integer depth as millimetres: an L515's raw units come back as float "mm".
        ("L515 raw units read back by LeRobot as float mm", 2.5e-4, lambda c: depth_raw(c).astype(np.float32), "mm"),
    ],
)
def test_every_unit_gives_the_same_cloud(name, depth_scale, make, float_unit):
    ref_conv = converter()
    reference = ref_conv(depth_metres() * 1000.0)
    calib = calibration(depth_scale=depth_scale)
    conv = converter(calibration=calib, float_unit=float_unit)
    depth = make(calib)
    # The same metres for every kept pixel (raw depth is rounded to the camera's unit: half a unit of error) ...
    np.testing.assert_allclose(
        conv.metres(depth.reshape(H, W)),
        ref_conv.metres(depth_metres() * 1000.0),
        atol=max(depth_scale / 2, 1e-6),
        err_msg=name,
    )
    # ... hence the same surface: FPS may break ties on the pixel grid differently after a 1-ulp change,
    # so compare the clouds by their distance to each other (the grid step is about 8 mm here).
    pts = conv(depth)
    assert chamfer(pts, reference) < 4e-3, name
    np.testing.assert_allclose(pts[:, 2], BLOCK_TOP, atol=max(depth_scale, 1e-5))


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(max(d.min(axis=1).mean(), d.min(axis=0).mean()))


@pytest.mark.parametrize(
    ("shape_name", "build", "lead"),
    [
        ("(H, W)", lambda d: d, ()),
        ("(H, W, 1)", lambda d: d[..., None], ()),
        ("(1, H, W)", lambda d: d[None], ()),
        ("(B, H, W, 1)", lambda d: np.stack([d, d[::-1]])[..., None], (2,)),
        (
            "(B, T, 1, H, W) torch",
            lambda d: torch.from_numpy(np.stack([d, d[::-1]] * 3).reshape(3, 2, 1, H, W)),
            (3, 2),
        ),
        ("(B, 1, H, W) torch uint16", lambda d: torch.from_numpy(np.round(d).astype(np.uint16)[None, None]), (1,)),
    ],
)
def test_shapes_batched_or_not(shape_name, build, lead):
    conv = converter()
    d = depth_metres() * 1000.0
    single = conv(d)
    flipped = conv(d[::-1].copy())
    out = conv(build(d))
    assert out.shape == (*lead, 256, 3), shape_name
    flat = out.reshape(-1, 256, 3)
    np.testing.assert_allclose(flat[0], single, atol=1e-3)
    if len(flat) > 1 and "uint16" not in shape_name:
        np.testing.assert_allclose(flat[1], flipped, atol=1e-6)
    assert set(conv.last_timings_ms) == {"units", "backproject", "crop", "thin", "fps"}


def test_opencv_and_opengl_poses_agree():
    calib = calibration()
    gl_rot = np.asarray(calib.pose().rotation_array)
    gl = calib.with_pose(calib.pose_position, gl_rot, "opengl")
    d = depth_metres() * 1000.0
    assert chamfer(converter(calibration=gl)(d), converter()(d)) < 1e-5


def test_stride_intrinsics_keep_the_geometry():
    intr = CameraIntrinsics.from_fovy(58.0, width=W, height=H)
    d = depth_metres(hole_fraction=0.0)
    for s in (1, 2, 3, 4, 8):
        si = stride_intrinsics(intr, s)
        assert stride_depth(d, s).shape == (si.height, si.width)
    # Pixel (i, j) of the strided image is pixel (4i + 2, 4j + 2) of the full one: same ray.
    si = stride_intrinsics(intr, 4)
    assert (5 * 4 + 2 - intr.cx) / intr.fx == pytest.approx((5 - si.cx) / si.fx)
    pts = np.arange(30).reshape(10, 3)
    assert thin_points(pts, 20) is pts
    np.testing.assert_array_equal(thin_points(pts, 5), pts[[0, 2, 4, 6, 8]])


@pytest.mark.parametrize(
    ("case", "make_depth", "kwargs", "match"),
    [
        (
            "resolution",
            lambda: np.ones((720, 1280), np.float32) * 900,
            {},
            r"intrinsics are for \(H, W\) = \(480, 640\)",
        ),
        ("all zero", lambda: np.zeros((H, W), np.float32), {}, "no valid pixel"),
        ("all invalid", lambda: np.full((H, W), np.nan, np.float32), {}, "no valid pixel"),
        ("millimetres read as metres", lambda: depth_metres() * 1000.0, {"float_unit": "m"}, "median depth 1000 m"),
        ("metres read as millimetres", lambda: depth_metres(), {}, "median depth 0.001 m"),
        (
            "box keeps too few",
            lambda: depth_metres() * 1000.0,
            {"box": box_from_values((2, 2, 2, 3, 3, 3))},
            "only 0 points inside the crop box",
        ),
    ],
)
def test_errors_say_what_to_do(case, make_depth, kwargs, match):
    args = {"calibration": calibration(), "box": box_from_values(BOX), "n_points": 256, **kwargs}
    with pytest.raises(ValueError, match=match):
        DepthToPointCloud.from_calibration(**args)(make_depth())


def test_camera_file_errors(tmp_path):
    calib = calibration()
    d = calib.to_dict()
    del d["fx"]
    with pytest.raises(ValueError, match=r"missing intrinsics \['fx'\]"):
        CameraCalibration.from_dict(d)
    no_pose = CameraCalibration(intrinsics=calib.intrinsics)
    with pytest.raises(ValueError, match="has no extrinsic pose"):
        converter(calibration=no_pose)
    with pytest.raises(ValueError, match="not orthonormal"):
        calib.with_pose((0, 0, 1), np.eye(3) * 2)
    path = calib.save(tmp_path / "cam.json")
    assert CameraCalibration.load(path) == calib
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    with pytest.raises(FileNotFoundError, match="does not exist"):
        CameraCalibration.load(tmp_path / "missing.json")


def depth_policy_config(**kwargs) -> PocketDP3Config:
    inputs = {
        KEY: PolicyFeature(FeatureType.VISUAL, (1, H, W)),
        "observation.state": PolicyFeature(FeatureType.STATE, (6,)),
    }
    kwargs.setdefault("depth_camera", calibration().to_dict())
    return PocketDP3Config(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))},
        device="cpu",
        depth_key=KEY,
        **{"depth_box": BOX, "depth_n_points": 128, **kwargs},
    )


def test_config_errors_and_feature():
    with pytest.raises(ValueError, match="needs a workspace crop box"):
        depth_policy_config(depth_box=None).validate_features()
    with pytest.raises(ValueError, match="depth_float_unit"):
        depth_policy_config(depth_float_unit="cm")
    cfg = depth_policy_config(depth_camera=None)
    with pytest.raises(ValueError, match="needs the depth camera's calibration"):
        cfg.validate_features()
    cfg = depth_policy_config()
    cfg.validate_features()
    assert cfg.input_features[OBS_POINTCLOUD] == PolicyFeature(FeatureType.STATE, (128, 3))


def test_config_takes_the_calibration_from_dataset_features(tmp_path):
    calib = calibration()
    features = {
        KEY: {
            "dtype": "video",
            "shape": [H, W, 1],
            "info": {"is_depth_map": True, "camera_calibration": calib.to_dict()},
        }
    }
    cfg = depth_policy_config(depth_camera=None)
    cfg.set_dataset_feature_metadata(features)
    assert CameraCalibration.from_dict(cfg.depth_camera) == calib
    assert read_dataset_calibration(features, KEY) == calib
    path = calib.save(tmp_path / "cam.json")
    assert depth_policy_config(depth_camera=None, depth_camera_file=str(path)).depth_camera == calib.to_dict()


def test_step_in_the_preprocessor_is_saved_and_reloaded(tmp_path):
    cfg = depth_policy_config()
    cfg.validate_features()
    stats = {
        "observation.state": {"min": torch.zeros(6), "max": torch.ones(6)},
        "action": {"min": torch.zeros(6), "max": torch.ones(6)},
    }
    pre, _ = make_pocketdp3_pre_post_processors(cfg, stats)
    obs = {KEY: torch.from_numpy(depth_raw()).permute(2, 0, 1)[None], "observation.state": torch.rand(1, 6)}
    out = pre(dict(obs))
    assert KEY not in out and out[OBS_POINTCLOUD].shape == (1, 128, 3)
    # Normalised by the crop box: x, y of the block top inside [-1/3, 1/3], z at (0.1 - 0.05) / 0.45 * 2 - 1.
    pc = out[OBS_POINTCLOUD]
    assert pc[..., :2].abs().max() <= 1 / 3 + 0.01
    torch.testing.assert_close(
        pc[..., 2], torch.full_like(pc[..., 2], (BLOCK_TOP - 0.05) / 0.45 * 2 - 1), atol=1e-4, rtol=0
    )
    pre.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "policy_preprocessor.json").read_text())
    assert any(s.get("registry_name") == "pocketdp3_depth_to_pointcloud" for s in saved["steps"])
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    assert any(isinstance(s, DepthToPointCloudStep) for s in loaded.steps)
    torch.testing.assert_close(loaded(dict(obs))[OBS_POINTCLOUD], pc)


def test_step_error_names_the_missing_key():
    step = DepthToPointCloudStep.from_config(depth_policy_config())
    with pytest.raises(KeyError, match="expects 'observation.images.top_depth'"):
        step.observation({"observation.state": torch.zeros(1, 6)})


def test_fps_search_height_reaches_the_saved_step_and_is_refused_when_negative(tmp_path):
    with pytest.raises(ValueError, match="depth_fps_search_height"):
        depth_policy_config(depth_fps_search_height=-1)
    assert (
        DepthToPointCloudStep.from_config(depth_policy_config(depth_fps_search_height=0)).get_config()[
            "fps_search_height"
        ]
        == 0
    )
    default = DepthToPointCloudStep.from_config(depth_policy_config())
    assert default.converter.fps_search_height is None and "fps_search_height" not in default.get_config()
    low = DepthToPointCloudStep.from_config(depth_policy_config(depth_fps_search_height=4))
    assert low.converter.fps_search_height == 4 and low.get_config()["fps_search_height"] == 4
    assert DepthToPointCloudStep(**low.get_config()).converter.fps_search_height == 4
    obs = {KEY: torch.from_numpy(depth_raw()).permute(2, 0, 1)[None]}
    # The block's flat top ties many float32 distances, where the two trees may keep other points: both clouds are
    # n distinct points of the block top, from the same candidates.
    ours, theirs = low.observation(dict(obs))[OBS_POINTCLOUD][0], default.observation(dict(obs))[OBS_POINTCLOUD][0]
    assert ours.shape == theirs.shape == (128, 3) and torch.unique(ours, dim=0).shape[0] == 128
    torch.testing.assert_close(ours[:, 2], theirs[:, 2], rtol=0, atol=0)  # all on the block top
