"""Depth frames that carry their own calibration, LeRobot's convention: ``observation.images.<cam>_depth`` with
``observation.intrinsics.<cam>`` (3, 3) and ``observation.extrinsics.<cam>`` (4, 4, camera to base, OpenCV axes).

No camera file anywhere: the dataset is written by LeRobot's own writer (``LeRobotDataset.create`` /
``add_frame`` / ``save_episode``, depth through its video encoder), trained by a real ``lerobot-train``
subprocess, and the checkpoint acts on a raw observation through the saved depth step. The camera moves between
episodes, so only the per-frame extrinsics put the block where it is.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from fixtures.cli import run_cli, tiny_train_command
from fixtures.depth_scene import BLOCK_HALF, BLOCK_TOP, BOX, ROT_OPENCV, depth_metres, depth_raw
from lerobot_pocketdp3.camera import (
    CameraCalibration,
    dataset_frame_calibration_keys,
    frame_calibration_features,
    frame_calibration_keys,
)
from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config
from lerobot_pocketdp3.depth import DepthToPointCloud, box_from_values
from lerobot_pocketdp3.pointcloud import CameraIntrinsics
from lerobot_pocketdp3.processor_pocketdp3 import DepthToPointCloudStep

KEY = "observation.images.top_depth"
K_KEY, T_KEY = "observation.intrinsics.top", "observation.extrinsics.top"
H, W = 96, 128
OFFSETS = ((0.0, 0.0), (0.0625, -0.0390625))  # float32-exact: the camera's (x, y) over the table in the two episodes


def calib(offset=(0.0, 0.0), **kwargs) -> CameraCalibration:
    """Intrinsics and pose exact in float32, so a matrix read back from a dataset is the very same calibration."""
    intr = CameraIntrinsics(fx=112.0, fy=112.0, cx=63.5, cy=47.5, width=W, height=H)
    return CameraCalibration(intrinsics=intr, **kwargs).with_pose((*offset, 1.0), ROT_OPENCV, "opencv")


def step_kwargs(**kwargs) -> dict:
    return {"box": box_from_values(BOX), "n_points": 64, "pixel_stride": 2, **kwargs}


def test_matrices_round_trip_and_keys():
    c = calib(OFFSETS[1])
    k, t = c.intrinsics_matrix(), c.extrinsics_matrix()
    assert k.dtype == t.dtype == np.float32 and k.shape == (3, 3) and t.shape == (4, 4)
    np.testing.assert_array_equal(t[:3, 3], [*OFFSETS[1], 1.0])
    assert CameraCalibration.from_frame(k, t, height=H, width=W) == c
    assert frame_calibration_keys(KEY) == frame_calibration_keys("top") == (K_KEY, T_KEY)
    assert set(frame_calibration_features("top")) == {K_KEY, T_KEY}
    assert c.frame_values("top")[T_KEY].tolist() == t.tolist()
    # An OpenGL-axes pose (MuJoCo's) gives the same OpenCV extrinsics.
    gl = c.with_pose(c.pose().position_array, c.pose().rotation_array, "opengl")
    np.testing.assert_allclose(gl.extrinsics_matrix(), t, atol=1e-7)


def test_per_frame_points_equal_the_camera_file_points():
    """The same depth and calibration give the same points bit for bit, one frame or a (B, T) stack of them."""
    c = calib()
    depth = depth_raw(c)  # (H, W, 1) uint16
    ref = DepthToPointCloud.from_calibration(calibration=c, **step_kwargs())(depth)
    conv = DepthToPointCloud.per_frame(**step_kwargs())
    k, t = c.intrinsics_matrix(), c.extrinsics_matrix()
    np.testing.assert_array_equal(conv(depth, k, t), ref)
    stack = np.broadcast_to(depth[..., 0][None, None], (2, 3, H, W))[:, :, None]  # (B, T, 1, H, W)
    ks, ts = np.broadcast_to(k, (2, 3, 3, 3)), np.broadcast_to(t, (2, 3, 4, 4))
    out = conv(torch.from_numpy(stack.astype(np.int32)), torch.from_numpy(ks.copy()), torch.from_numpy(ts.copy()))
    assert out.shape == (2, 3, 64, 3)
    np.testing.assert_array_equal(out[1, 2], ref)
    np.testing.assert_array_equal(conv(stack, ks[:, 0], ts[:, 0])[0, 1], ref)  # (B, 3, 3) for (B, T) frames


def test_each_frame_uses_its_own_calibration():
    """Two frames from two camera positions: with their own extrinsics both put the block top where it is."""
    frames = np.stack([np.round(depth_metres(calib(o), offset=o) * 1000).astype(np.uint16) for o in OFFSETS])
    ks = np.stack([calib(o).intrinsics_matrix() for o in OFFSETS])
    ts = np.stack([calib(o).extrinsics_matrix() for o in OFFSETS])
    pts = DepthToPointCloud.per_frame(**step_kwargs())(frames, ks, ts)
    np.testing.assert_allclose(pts[..., 2], BLOCK_TOP, atol=1e-6)
    assert np.abs(pts[..., :2]).max() <= BLOCK_HALF + 0.01
    wrong = DepthToPointCloud.per_frame(**step_kwargs())(frames, ks[[0, 0]], ts[[0, 0]])
    assert np.abs(wrong[1, :, 0] + OFFSETS[1][0]).max() <= BLOCK_HALF + 0.01  # one calibration: block moved


def _bad(change):
    k, t = calib().intrinsics_matrix(), calib().extrinsics_matrix()
    change(k, t)
    return k, t


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda k, t: k.__setitem__((0, 2), 200.0), "lies outside the 128 x 96"),
        (
            lambda k, t: k.__setitem__((slice(0, 2), slice(None)), k[:2] / 2),
            "implies a 64 x 48 .* depth image is 128 x 96",
        ),
        (lambda k, t: k.__setitem__((slice(0, 2), 2), (47.5, 63.5)), "implies a 96 x 128"),  # rotated 90 degrees
        (lambda k, t: k.__setitem__((0, 1), 2.0), "skew"),
        (lambda k, t: k.__setitem__((2, 2), 2.0), "not a pinhole matrix"),
        (lambda k, t: t.__setitem__((3, 0), 1.0), r"last row must be \[0, 0, 0, 1\]"),
        (lambda k, t: t.__setitem__((slice(0, 3), 0), -t[:3, 0]), "reflection"),
        (lambda k, t: t.__setitem__((slice(0, 3), 0), 2 * t[:3, 0]), "not orthonormal"),
    ],
    ids=["pp-outside", "half-res", "rotated", "skew", "not-pinhole", "last-row", "reflection", "not-rigid"],
)
def test_calibration_that_does_not_fit_the_frame_is_refused(change, match):
    k, t = _bad(change)
    depth = np.stack([depth_raw(calib())] * 2)  # (2, H, W, 1)
    ks, ts = np.stack([calib().intrinsics_matrix(), k]), np.stack([calib().extrinsics_matrix(), t])
    step = DepthToPointCloudStep(
        depth_key=KEY, intrinsics_key=K_KEY, extrinsics_key=T_KEY, box=list(BOX), n_points=64, pixel_stride=2
    )
    with pytest.raises(ValueError, match=match) as err:
        step.observation(
            {KEY: torch.from_numpy(depth.astype(np.int32)), K_KEY: torch.from_numpy(ks), T_KEY: torch.from_numpy(ts)}
        )
    assert "frame (1,)" in str(err.value) and K_KEY in str(err.value)  # which frame, which key


def test_step_and_config_errors():
    with pytest.raises(KeyError, match=r"expects \['observation.extrinsics.top'\]"):
        DepthToPointCloudStep(depth_key=KEY, intrinsics_key=K_KEY, extrinsics_key=T_KEY, box=list(BOX)).observation(
            {KEY: torch.zeros(H, W), K_KEY: torch.eye(3)}
        )
    with pytest.raises(ValueError, match="needs both keys"):
        DepthToPointCloudStep(depth_key=KEY, intrinsics_key=K_KEY, box=list(BOX))
    with pytest.raises(ValueError, match="not both"):
        DepthToPointCloudStep(
            depth_key=KEY, intrinsics_key=K_KEY, extrinsics_key=T_KEY, box=list(BOX), camera=calib().to_dict()
        )
    with pytest.raises(ValueError, match="depth_scale` is for per-frame"):
        DepthToPointCloudStep(depth_key=KEY, camera=calib().to_dict(), box=list(BOX), depth_scale=1e-3)
    with pytest.raises(ValueError, match="shapes"):
        DepthToPointCloud.per_frame(**step_kwargs())(np.zeros((H, W)), np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match="does not fit calibration for leading axes"):
        DepthToPointCloud.per_frame(**step_kwargs())(np.zeros((2, H, W)), np.zeros((3, 3, 3)), np.zeros((3, 4, 4)))
    features = {
        KEY: {"dtype": "video", "shape": [H, W, 1], "info": {"is_depth_map": True}},
        **frame_calibration_features("top"),
    }
    assert dataset_frame_calibration_keys(features, KEY) == (K_KEY, T_KEY)
    with pytest.raises(ValueError, match="carries 'observation.intrinsics.top' but not 'observation.extrinsics.top'"):
        dataset_frame_calibration_keys({k: v for k, v in features.items() if k != T_KEY}, KEY)
    with pytest.raises(ValueError, match=r"must have shape \(3, 3\)"):
        dataset_frame_calibration_keys({**features, K_KEY: {"dtype": "float32", "shape": [9]}}, KEY)
    assert dataset_frame_calibration_keys({KEY: features[KEY]}, KEY) is None
    inputs = {KEY: PolicyFeature(FeatureType.VISUAL, (1, H, W))}
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (2,))}

    def config(**kwargs):
        return PocketDP3Config(
            input_features=dict(inputs),
            output_features=outputs,
            device="cpu",
            depth_key=KEY,
            depth_box=BOX,
            depth_n_points=64,
            **kwargs,
        )

    cfg = config()
    cfg.set_dataset_feature_metadata(features)  # no camera file: the frames' calibration
    assert (cfg.depth_intrinsics_key, cfg.depth_extrinsics_key, cfg.depth_camera) == (K_KEY, T_KEY, None)
    cfg.validate_features()
    step = DepthToPointCloudStep.from_config(cfg)
    assert step.per_frame and step.get_config()["intrinsics_key"] == K_KEY
    camera_cfg = config(depth_camera=calib().to_dict())
    camera_cfg.set_dataset_feature_metadata(features)  # a camera file given: it wins, its step saves what it saved
    assert camera_cfg.depth_intrinsics_key is None
    assert "intrinsics_key" not in DepthToPointCloudStep.from_config(camera_cfg).get_config()
    with pytest.raises(ValueError, match="not both"):
        config(depth_camera=calib().to_dict(), depth_intrinsics_key=K_KEY, depth_extrinsics_key=T_KEY)
    with pytest.raises(ValueError, match="the camera file has its own"):
        config(depth_camera=calib().to_dict(), depth_scale=2.5e-4)


def write_dataset(root: Path, frames_per_episode: int = 8):
    """Two episodes, the camera in a different place in each, as a recording loop writes them with LeRobot."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    joints = {"shoulder.pos": float, "elbow.pos": float}
    features = {
        **hw_to_dataset_features(joints, "action"),
        **hw_to_dataset_features({**joints, "top_depth": (H, W, 1)}, "observation"),
        **frame_calibration_features("top"),
    }
    ds = LeRobotDataset.create(repo_id="local/per-frame", fps=10, features=features, root=root, use_videos=True)
    for e, offset in enumerate(OFFSETS):
        c = calib(offset)
        for t in range(frames_per_episode):
            depth = np.round(depth_metres(c, offset=offset, seed=t) * 1000).astype(np.uint16)[..., None]
            values = {"shoulder.pos": 0.1 * t, "elbow.pos": e - 0.1 * t, "top_depth": depth}
            ds.add_frame(
                {
                    **build_dataset_frame(features, values, "observation"),
                    **build_dataset_frame(features, values, "action"),
                    **c.frame_values("top"),
                    "task": "look",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


@pytest.mark.slow
def test_lerobot_train_then_act_and_convert_with_per_frame_calibration(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_pocketdp3.convert import DEPTH_SOURCE_INFO_KEY
    from lerobot_pocketdp3.convert import main as convert_main
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    root = write_dataset(tmp_path / "ds")
    info = json.loads((root / "meta" / "info.json").read_text())
    assert "camera_calibration" not in json.dumps(info)  # no camera file in the dataset
    assert info["features"][K_KEY]["shape"] == [3, 3] and info["features"][T_KEY]["shape"] == [4, 4]
    box = "[" + ",".join(map(str, BOX)) + "]"
    run = tmp_path / "run"
    run_cli(
        tiny_train_command(
            root,
            "local/per-frame",
            run,
            f"--policy.depth_key={KEY}",
            f"--policy.depth_box={box}",
            "--policy.depth_n_points=64",
            "--policy.depth_pixel_stride=2",
        )
    )
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((ckpt / "policy_preprocessor.json").read_text())
    step_cfg = next(s["config"] for s in saved["steps"] if s.get("registry_name") == "pocketdp3_depth_to_pointcloud")
    assert (step_cfg["intrinsics_key"], step_cfg["extrinsics_key"], step_cfg["camera"]) == (K_KEY, T_KEY, {})

    # The checkpoint acts on a raw observation (uint16 depth, as a camera gives it) with its own calibration.
    policy = PocketDP3Policy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    c = calib(OFFSETS[1])
    depth = torch.from_numpy(depth_raw(c).astype(np.int32)).permute(2, 0, 1)  # (1, H, W)
    obs = {
        KEY: depth,
        "observation.state": torch.tensor([0.1, 0.2]),
        **{k: torch.from_numpy(v) for k, v in c.frame_values("top").items()},
    }
    policy.reset()
    action = post(policy.select_action(pre(dict(obs))))
    assert action.shape == (1, 2) and torch.isfinite(action).all()
    bad = {**obs, K_KEY: torch.from_numpy(calib().intrinsics_matrix() / 2).clone()}
    bad[K_KEY][2, 2] = 1.0
    with pytest.raises(ValueError, match="implies a 64 x 48"):
        pre(bad)

    # The frames lerobot-train decoded, through the step the config built from the dataset: the block's top,
    # in both camera positions. The converter bakes exactly these points.
    src = LeRobotDataset("local/per-frame", root=root)
    step = DepthToPointCloudStep.from_config(policy.config)
    out = tmp_path / "points"
    assert (
        convert_main(
            [
                "--root",
                str(root),
                "--repo-id",
                "local/per-frame",
                "--out",
                str(out),
                "--out-repo-id",
                "local/per-frame-points",
                "--depth-key",
                KEY,
                "--box",
                *map(str, BOX),
                "--n-points",
                "64",
                "--pixel-stride",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    dst = LeRobotDataset("local/per-frame-points", root=out)
    assert set(dst.meta.features) == (set(src.meta.features) - {KEY}) | {OBS_POINTCLOUD}
    for i in range(len(src)):
        a = src[i]
        pts = step.observation({KEY: a[KEY], K_KEY: a[K_KEY], T_KEY: a[T_KEY]})[OBS_POINTCLOUD]
        np.testing.assert_allclose(pts[:, 2].numpy(), BLOCK_TOP, atol=3e-3)  # the depth codec's quantisation
        assert pts[:, :2].abs().max() <= BLOCK_HALF + 0.02
        torch.testing.assert_close(pts, dst[i][OBS_POINTCLOUD], rtol=0, atol=0)
    source = json.loads((out / "meta" / "info.json").read_text())["features"][OBS_POINTCLOUD]["info"]
    assert source[DEPTH_SOURCE_INFO_KEY]["intrinsics_key"] == K_KEY and "camera" not in source[DEPTH_SOURCE_INFO_KEY]
    baked = PocketDP3Config(
        input_features={OBS_POINTCLOUD: PolicyFeature(FeatureType.STATE, (64, 3))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        device="cpu",
        depth_key=KEY,
    )
    baked.set_dataset_feature_metadata(dst.meta.features)  # trained on the copy, it converts live depth the same way
    assert (baked.depth_intrinsics_key, baked.depth_extrinsics_key, baked.depth_pixel_stride) == (K_KEY, T_KEY, 2)
