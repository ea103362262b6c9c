"""MetaWorld expert demos recorded exactly as ``lerobot-record`` records a robot with a depth camera.

``python -m lerobot_pocketdp3.record_metaworld_depth --task button-press-topdown-v3 --episodes 10 \\
    --root DIR --repo-id local/mw-depth``

The proof, without hardware, that the real-robot path works: the features come from LeRobot's
``hw_to_dataset_features`` (a camera ``corner2_depth`` of shape (480, 640, 1), the 9 state floats, the 4 action
floats), every frame from ``build_dataset_frame``, the depth as uint16 millimetres (what a RealSense's
``read_depth()`` returns), written by LeRobot's own dataset writer and depth video encoder (12-bit HEVC, log
scale). There is **no point-cloud column**; the camera file (intrinsics of the 480 x 640 render, depth scale,
the camera's pose in the world) is stored with the depth feature in ``meta/info.json``, or, with
``--per-frame-calibration``, every frame carries LeRobot's ``observation.intrinsics.corner2`` (3, 3) and
``observation.extrinsics.corner2`` (4, 4, camera to world, OpenCV axes) instead and no camera file is written.

Episodes follow DP3's protocol, run by the collector's own
:func:`lerobot_pocketdp3.collect.collect_episodes` (scripted expert, 200 steps, kept when successful on >= 5
steps, *demo* scene stream). ``--check-frames K`` keeps the simulator's own metric depth of K frames and, once
written, compares it with what LeRobot's reader decodes: the back-projected points of the same pixels (the
codec's quantisation) and the clouds the depth step makes from both; the numbers go to
``meta/pocketdp3_collection.json``. The dataset is written by
:class:`lerobot_pocketdp3.dataset_writer.StagedDataset`: it appears at ``--root`` only once complete, and an
error, Ctrl-C or SIGTERM leaves nothing behind.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lerobot_pocketdp3.camera import CameraCalibration, frame_calibration_features, write_dataset_calibration
from lerobot_pocketdp3.collect import COLLECTION_INFO_FILE, CollectConfig, CollectionError, Episode, collect_episodes
from lerobot_pocketdp3.dataset_writer import StagedDataset, add_writer_arguments, run_cli
from lerobot_pocketdp3.envs.metaworld import ACTION_DIM, CONTROL_FPS, STATE_SITES, MetaWorldPointCloudEnv
from lerobot_pocketdp3.envs.metaworld_tasks import get_task
from lerobot_pocketdp3.envs.scenes import DEMO_STREAM

__all__ = ["ACTION_NAMES", "CAMERA", "DEPTH_KEY", "STATE_NAMES", "main", "metaworld_depth_camera", "record"]

logger = logging.getLogger(__name__)

CAMERA = "corner2"
DEPTH_KEY = f"observation.images.{CAMERA}_depth"
STATE_NAMES = tuple(f"{site}.{axis}" for site in STATE_SITES for axis in "xyz")
ACTION_NAMES = ("dx", "dy", "dz", "gripper")
assert len(ACTION_NAMES) == ACTION_DIM


def metaworld_depth_camera(env: MetaWorldPointCloudEnv) -> CameraCalibration:
    """The camera file of ``env``'s depth camera (call after ``reset()``): its intrinsics and world pose."""
    sim = env._ensure_sim()
    pose = sim.camera_pose()
    return CameraCalibration(
        intrinsics=sim.depth_intrinsics,
        depth_scale=1e-3,
        serial=f"mujoco:{env.row.camera.name}",
        model=f"MuJoCo camera ({env.task})",
    ).with_pose(pose.position_array, pose.rotation_array, "opengl")


def _features(height: int, width: int, per_frame_calibration: bool = False) -> dict[str, dict]:
    from lerobot.utils.feature_utils import hw_to_dataset_features

    obs_hw: dict[str, type | tuple] = {name: float for name in STATE_NAMES}
    obs_hw[f"{CAMERA}_depth"] = (height, width, 1)
    act_hw: dict[str, type | tuple] = {name: float for name in ACTION_NAMES}
    features = {**hw_to_dataset_features(act_hw, "action"), **hw_to_dataset_features(obs_hw, "observation")}
    return {**features, **frame_calibration_features(CAMERA)} if per_frame_calibration else features


def _depth_mm_uint16(depth_mm: np.ndarray) -> np.ndarray:
    """(H, W, 1) float millimetres -> uint16 millimetres, as a RealSense D4xx delivers (0 = no measurement)."""
    return np.clip(np.rint(depth_mm), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def record(
    task: str,
    root: Path,
    repo_id: str,
    *,
    episodes: int = 10,
    seed_start: int = 0,
    max_steps: int = 200,
    min_success_steps: int = 5,
    max_retries: int = 20,
    height: int = 480,
    width: int = 640,
    check_frames: int = 0,
    per_frame_calibration: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Record ``episodes`` successful expert episodes at ``root``; returns the info written with them."""
    from lerobot.utils.feature_utils import build_dataset_frame

    task = get_task(task).name
    config = CollectConfig(  # DP3's protocol, checked as the collector checks it
        task=task,
        root=root,
        repo_id=repo_id,
        episodes=episodes,
        seed_start=seed_start,
        max_retries=max_retries,
        max_steps=max_steps,
        min_success_steps=min_success_steps,
        include_image=False,
        overwrite=overwrite,
        progress=progress,
    )
    features = _features(height, width, per_frame_calibration)
    checks: list[tuple[int, np.ndarray]] = []  # (dataset frame index, simulator depth in metres)
    episode_checks: list[tuple[int, np.ndarray]] = []  # (frame index in the episode, ...) of the one rolled out
    saved: list[int] = []  # frames of each saved episode

    def depth_frame(obs: dict[str, np.ndarray], action: np.ndarray, t: int) -> dict:
        """A frame as lerobot-record builds it from the robot's observation and action."""
        if t == 0:
            episode_checks.clear()
        if len(checks) + len(episode_checks) < check_frames and t % 50 == 0:
            episode_checks.append((t, obs["depth"][..., 0] / 1000.0))
        values = dict(zip(STATE_NAMES, obs["agent_pos"].tolist(), strict=True))
        values[f"{CAMERA}_depth"] = _depth_mm_uint16(obs["depth"])
        return {
            **build_dataset_frame(features, values, "observation"),
            **(metaworld_depth_camera(env).frame_values(CAMERA) if per_frame_calibration else {}),
            **build_dataset_frame(features, dict(zip(ACTION_NAMES, action.tolist(), strict=True)), "action"),
        }

    start = time.perf_counter()
    with StagedDataset(root, overwrite=overwrite) as staged:
        env = MetaWorldPointCloudEnv.for_demonstrations(
            task, episode_length=max_steps, use_pixels=False, use_depth=True, depth_height=height, depth_width=width
        )
        with contextlib.closing(env):
            dataset = staged.create(
                repo_id=repo_id,
                fps=CONTROL_FPS,
                features=features,
                robot_type="sawyer",
                use_videos=True,
                image_writer_threads=2,
            )

            def save(episode: Episode) -> None:
                first = sum(saved)  # the dataset index of the episode's first frame
                checks.extend((first + t, depth) for t, depth in episode_checks)
                for frame in episode.frames:
                    dataset.add_frame({**frame, "task": task})
                dataset.save_episode()
                saved.append(len(episode.frames))

            demos = collect_episodes(env, config, save, depth_frame)
            calib = metaworld_depth_camera(env)
            staging = staged.finalize()
        if not per_frame_calibration:
            write_dataset_calibration(staging, DEPTH_KEY, calib)
        info = {
            "task": task,
            "repo_id": repo_id,
            "scene_stream": DEMO_STREAM,
            "episode_seeds": demos.seeds,
            "rejected_seeds": demos.rejected_seeds,
            "success_steps": demos.success_steps,
            "frames": demos.frames,
            "depth_key": DEPTH_KEY,
            "depth_resolution": [height, width],
            "calibration": "per-frame observation.intrinsics / observation.extrinsics"
            if per_frame_calibration
            else "camera file in meta/info.json",
            "format": "lerobot-record depth camera: uint16 mm -> LeRobot's depth video encoder; no point cloud",
            "seconds": round(time.perf_counter() - start, 1),
        }
        if checks:
            info["depth_fidelity"] = _fidelity(staging, repo_id, calib, checks, env.row.box)
        (staging / COLLECTION_INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")
        staged.commit()
    return info


def _fidelity(root: Path, repo_id: str, calib: CameraCalibration, checks: list[tuple[int, np.ndarray]], box) -> dict:
    """Decoded depth against the simulator's: per-pixel point error and the step's clouds from both."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_pocketdp3.depth import DepthToPointCloud

    ds = LeRobotDataset(repo_id, root=root)
    step = DepthToPointCloud.from_calibration(calib, box, n_points=512)
    # Every pixel, metres: the points of the pixels valid in both depths, in pixel order, to compare pixel by pixel.
    pixels = DepthToPointCloud.from_calibration(calib, box, pixel_stride=1, float_unit="m", max_points_before_fps=None)
    errors, rel, chamfers, depths = [], [], [], []
    for index, sim_m in checks:
        dec_mm = ds[index][DEPTH_KEY].numpy()[0]  # (1, H, W) float32 mm -> (H, W)
        dec_m = dec_mm / 1000.0
        valid = (sim_m > 0) & (dec_m > 0) & np.isfinite(dec_m)
        p_sim = pixels.world_points(np.where(valid, sim_m, 0))
        p_dec = pixels.world_points(np.where(valid, dec_m, 0))
        inside = np.all((p_sim >= np.asarray(box.low)) & (p_sim <= np.asarray(box.high)), axis=1)
        err = np.linalg.norm(p_dec - p_sim, axis=1)[inside]
        errors.append(err)
        depths.append(sim_m[valid][inside])
        rel.append(np.abs(dec_m[valid] - sim_m[valid])[inside] / sim_m[valid][inside])
        a, b = step(dec_mm), step(sim_m * 1000.0)
        d = np.linalg.norm(a[:, None] - b[None], axis=-1)
        chamfers.append(max(d.min(0).mean(), d.min(1).mean()))
    err = np.concatenate(errors)
    dist = np.concatenate(depths)
    return {
        "frames": [i for i, _ in checks],
        "pixels_in_box": int(err.size),
        "point_error_mm": {
            "median": float(np.median(err) * 1e3),
            "p99": float(np.percentile(err, 99) * 1e3),
            "max": float(err.max() * 1e3),
        },
        "relative_depth_error": {
            "median": float(np.median(np.concatenate(rel))),
            "max": float(np.concatenate(rel).max()),
        },
        "depth_in_box_m": {"min": float(dist.min()), "max": float(dist.max())},
        "step_cloud_chamfer_mm": {"mean": float(np.mean(chamfers) * 1e3), "max": float(np.max(chamfers) * 1e3)},
        "note": "uint16 mm rounding (<= 0.5 mm) plus LeRobot's 12-bit log depth codec (0.17% per code)",
    }


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m lerobot_pocketdp3.record_metaworld_depth", description=__doc__.split("\n")[0]
    )
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--root", type=Path, required=True)
    p.add_argument("--repo-id", required=True)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument(
        "--min-success-steps",
        type=int,
        default=5,
        help="keep an episode only if it succeeded on at least this many steps (default 5)",
    )
    p.add_argument("--max-retries", type=int, default=20, help="failed expert episodes tolerated in all (default 20)")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--check-frames", type=int, default=8, help="frames compared with the simulator's depth (default 8)")
    p.add_argument(
        "--per-frame-calibration",
        action="store_true",
        help="store observation.intrinsics/extrinsics.corner2 in every frame instead of a camera file",
    )
    add_writer_arguments(p)
    return p


def _write(args: argparse.Namespace) -> str:
    return json.dumps(record(**vars(args)), indent=2)  # the options are named as the arguments


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``python -m lerobot_pocketdp3.record_metaworld_depth``."""
    return run_cli(_parser(), argv, _write, errors=(ValueError, FileExistsError, CollectionError))


if __name__ == "__main__":
    sys.exit(main())
