"""Proof without hardware, small: MetaWorld depth recorded as lerobot-record does, trained through the depth
step by the stock lerobot-train, evaluated by lerobot-eval on the env's raw depth. Real MuJoCo rendering,
real LeRobot writer, video encoder and reader, real subprocesses (tiny step counts; the measured run is in
the README)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fixtures.cli import run_cli, small_eval_command, tiny_train_command
from lerobot_pocketdp3.camera import read_dataset_calibration
from lerobot_pocketdp3.compat import depth_eval_flags, sync_inference_engine
from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD
from lerobot_pocketdp3.depth import DepthToPointCloud
from lerobot_pocketdp3.envs.metaworld import MetaWorldPointCloudEnv, MetaWorldPointCloudEnvConfig
from lerobot_pocketdp3.envs.metaworld_tasks import get_task
from lerobot_pocketdp3.pointcloud import crop_to_box, depth_to_world_points
from lerobot_pocketdp3.record_metaworld_depth import DEPTH_KEY, metaworld_depth_camera, record

pytestmark = pytest.mark.slow

TASK = "coffee-button-v3"  # its expert succeeds within 50 steps
DH, DW = 120, 160  # a small depth resolution keeps the test quick; the README's run uses 480 x 640


def test_env_raw_depth_through_the_step_matches_the_env_points():
    h, w = 2 * DH, 2 * DW
    depth_env = MetaWorldPointCloudEnv(TASK, use_depth=True, depth_height=h, depth_width=w, use_pixels=False)
    native = MetaWorldPointCloudEnv(TASK, use_pixels=False)
    try:
        obs, _ = depth_env.reset(seed=3)
        ref, _ = native.reset(seed=3)
        assert set(obs) == {"depth", "agent_pos"} and obs["depth"].shape == (h, w, 1)
        assert obs["depth"].dtype == np.float32 and 300 < np.median(obs["depth"]) < 3000  # millimetres
        step = DepthToPointCloud.from_calibration(
            calibration=metaworld_depth_camera(depth_env), box=get_task(TASK).box, pixel_stride=1
        )
        pts = step(obs["depth"])
        assert pts.shape == (512, 3)
        # The same scene through the depth step and through the env's own pipeline (128 x 128, square): every
        # point the env samples lies on the surface the step back-projects (its view holds the square one).
        dense = crop_to_box(depth_to_world_points(obs["depth"][..., 0] / 1000.0, step.intrinsics, step.pose), step.box)
        nearest = np.linalg.norm(ref["pointcloud"][:, None] - dense[None], axis=-1).min(axis=1)
        assert np.median(nearest) < 0.003 and np.percentile(nearest, 95) < 0.006  # pixel spacing about 4 mm
        assert pts[:, 2].min() >= step.box.low[2] and np.all(pts <= np.asarray(step.box.high))
        np.testing.assert_array_equal(obs["agent_pos"], ref["agent_pos"])
    finally:
        depth_env.close()
        native.close()
    cfg = MetaWorldPointCloudEnvConfig(task=TASK, use_depth=True, depth_height=DH, depth_width=DW)
    assert "pointcloud" not in cfg.features and cfg.features["depth"].shape == (DH, DW, 1)
    pre, _ = cfg.get_env_processors()
    out = pre({"observation.depth": torch.zeros(1, DH, DW, 1), "observation.state": torch.zeros(1, 9)})
    assert DEPTH_KEY in out and "observation.depth" not in out
    assert out[DEPTH_KEY].shape == (1, 1, DH, DW)  # channel first, as the dataset's depth feature
    # The features LeRobot 0.7 admits a checkpoint on: the depth frame as a dataset image, and the cloud the
    # policy's depth step makes from it.
    from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature

    feats = pre.transform_features(
        {
            PipelineFeatureType.OBSERVATION: {"observation.depth": PolicyFeature(FeatureType.STATE, (DH, DW, 1))},
            PipelineFeatureType.ACTION: {},
        }
    )
    obs_feats = feats[PipelineFeatureType.OBSERVATION]
    assert obs_feats[DEPTH_KEY] == PolicyFeature(FeatureType.VISUAL, (1, DH, DW))
    assert obs_feats[OBS_POINTCLOUD].shape == (cfg.n_points, 3)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("mw") / "depth"
    info = record(
        TASK, root, "local/mw-depth", episodes=1, max_steps=50, height=DH, width=DW, check_frames=1, progress=False
    )
    return root, info


def test_recording_is_lerobot_records_depth_format(recorded):
    root, info = recorded
    meta = json.loads((root / "meta" / "info.json").read_text())
    ft = meta["features"][DEPTH_KEY]
    assert ft["dtype"] == "video" and ft["shape"] == [DH, DW, 1]
    assert ft["info"]["is_depth_map"] is True and ft["info"]["depth_unit"] == "mm"
    assert ft["info"]["video.pix_fmt"] == "gray12le"  # LeRobot's depth codec
    assert OBS_POINTCLOUD not in meta["features"]
    calib = read_dataset_calibration(root, DEPTH_KEY)
    assert (calib.intrinsics.height, calib.intrinsics.width) == (DH, DW) and calib.has_pose
    fid = info["depth_fidelity"]
    assert fid["pixels_in_box"] > 1000
    assert fid["point_error_mm"]["p99"] < 3.0  # the codec's quantisation, about 1.5 mm at 0.9 m
    assert not any(p.name.startswith(".") for p in root.parent.iterdir())  # no partial directory left


def test_lerobot_train_on_the_fly_then_lerobot_eval_on_raw_depth(recorded, tmp_path):
    root, _ = recorded
    box = get_task(TASK).box
    run = tmp_path / "run"
    run_cli(
        tiny_train_command(
            root,
            "local/mw-depth",
            run,
            f"--policy.depth_key={DEPTH_KEY}",
            f"--policy.depth_box=[{','.join(map(str, (*box.low, *box.high)))}]",
            "--policy.depth_pixel_stride=1",
        )
    )
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
    names = [s.get("registry_name") for s in pre["steps"]]
    assert "pocketdp3_depth_to_pointcloud" in names  # the checkpoint carries the depth step and its camera
    out = tmp_path / "eval"
    run_cli(
        small_eval_command(
            ckpt,
            "metaworld_pointcloud",
            TASK,
            1,
            out,
            "--env.use_depth=true",
            f"--env.depth_height={DH}",
            f"--env.depth_width={DW}",
            "--env.episode_length=10",
            "--env.use_pixels=false",
            *depth_eval_flags(DEPTH_KEY),
        )
    )
    result = json.loads((out / "eval_info.json").read_text())
    assert result["overall"]["n_episodes"] == 1

    # The robot loop's dry run replays the recorded episode through the same preprocessing and policy.
    rollout = run_cli(
        [
            sys.executable,
            str(Path(__file__).parents[2] / "examples" / "robot_rollout.py"),
            "--policy",
            str(ckpt),
            "--dry-run-root",
            str(root),
            "--dry-run-repo-id",
            "local/mw-depth",
            "--max-steps",
            "3",
            "--fps-search-height",
            "0",  # the README's robot configuration: FPS with no tree, by the C++ operator
        ]
    )
    lines = [line for line in rollout.stdout.splitlines() if line.startswith("step ")]
    assert len(lines) == 3 and all("depth->points" in line and "fps" in line and "total" in line for line in lines)
    assert "(new chunk)" in lines[0] and "mean_abs_action_error" in rollout.stdout

    # lerobot-rollout's own inference engine takes the plugin checkpoint and a camera's raw uint16 depth.
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
    from lerobot_pocketdp3.record_metaworld_depth import ACTION_NAMES, STATE_NAMES

    policy = PocketDP3Policy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    obs_hw = {**{n: float for n in STATE_NAMES}, "corner2_depth": (DH, DW, 1)}
    features = {
        **hw_to_dataset_features(obs_hw, "observation"),
        **hw_to_dataset_features({n: float for n in ACTION_NAMES}, "action"),
    }
    engine = sync_inference_engine()(
        policy, pre, post, features, list(ACTION_NAMES), task=TASK, device="cpu", robot_type="sawyer"
    )
    robot_obs = {**{n: 0.1 for n in STATE_NAMES}, "corner2_depth": np.full((DH, DW, 1), 900, dtype=np.uint16)}
    action = engine.get_action(build_dataset_frame(features, robot_obs, prefix="observation"))
    assert action.shape == (4,) and torch.isfinite(action).all()


def test_recorder_writes_per_frame_calibration_instead_of_a_camera_file(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_pocketdp3.camera import frame_calibration_keys
    from lerobot_pocketdp3.depth import DepthToPointCloud

    root = tmp_path / "per-frame"
    info = record(
        TASK,
        root,
        "local/mw-per-frame",
        episodes=1,
        max_steps=4,
        min_success_steps=0,
        height=DH,
        width=DW,
        per_frame_calibration=True,
        progress=False,
    )
    assert info["calibration"].startswith("per-frame")
    meta = json.loads((root / "meta" / "info.json").read_text())
    assert read_dataset_calibration(root, DEPTH_KEY) is None  # no camera file: the frames carry it
    k_key, t_key = frame_calibration_keys(DEPTH_KEY)
    assert meta["features"][k_key]["shape"] == [3, 3] and meta["features"][t_key]["shape"] == [4, 4]
    env = MetaWorldPointCloudEnv(TASK, use_depth=True, depth_height=DH, depth_width=DW, use_pixels=False)
    try:
        env.reset(seed=0)
        calib = metaworld_depth_camera(env)
    finally:
        env.close()
    item = LeRobotDataset("local/mw-per-frame", root=root)[2]
    np.testing.assert_array_equal(item[k_key].numpy(), calib.intrinsics_matrix())
    np.testing.assert_array_equal(item[t_key].numpy(), calib.extrinsics_matrix())
    box = get_task(TASK).box
    per_frame = DepthToPointCloud.per_frame(box=box, pixel_stride=1)(item[DEPTH_KEY], item[k_key], item[t_key])
    from_file = DepthToPointCloud.from_calibration(calibration=calib, box=box, pixel_stride=1)(item[DEPTH_KEY])
    d = np.linalg.norm(per_frame[:, None] - from_file[None], axis=-1)
    assert max(d.min(0).mean(), d.min(1).mean()) < 1e-3  # the same surface (float32 matrices vs the file's floats)
