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

Episodes follow DP3's protocol as :mod:`lerobot_pocketdp3.collect` does (scripted expert, 200 steps, kept when
successful on >= 5 steps, *demo* scene stream). ``--check-frames K`` keeps the simulator's own metric depth of
K frames and, once written, compares it with what LeRobot's reader decodes: the back-projected points of the
same pixels (the codec's quantisation) and the clouds the depth step makes from both; the numbers go to
``meta/pocketdp3_collection.json``. The dataset appears at ``--root`` only once complete.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lerobot_pocketdp3.camera import CameraCalibration, frame_calibration_features, write_dataset_calibration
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
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import build_dataset_frame
    from tqdm import tqdm

    task = get_task(task).name
    root = Path(root).expanduser().resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists; choose another --root or pass --overwrite")
    if episodes < 1 or max_steps < 2:
        raise ValueError(f"need episodes >= 1 and max_steps >= 2, got {episodes} and {max_steps}")
    root.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    staging = work / root.name
    env = MetaWorldPointCloudEnv(
        task,
        episode_length=max_steps,
        use_pixels=False,
        terminate_on_success=False,
        scene_stream=DEMO_STREAM,
        use_depth=True,
        depth_height=height,
        depth_width=width,
    )
    features = _features(height, width, per_frame_calibration)
    dataset = None
    kept, rejected, success_steps = [], [], []
    checks: list[tuple[int, np.ndarray]] = []  # (dataset frame index, simulator depth in metres)
    frames = 0
    start = time.perf_counter()
    try:
        dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=CONTROL_FPS,
            features=features,
            root=staging,
            robot_type="sawyer",
            use_videos=True,
            image_writer_threads=2,
        )
        expert = env.make_expert()
        seed = seed_start
        with (
            warnings.catch_warnings(),
            tqdm(total=episodes, desc=f"{task} depth demos", unit="ep", disable=not progress) as bar,
        ):
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            while len(kept) < episodes:
                obs, _ = env.reset(seed=seed)
                episode_checks = []
                n_success = 0
                for t in range(max_steps):
                    action = np.clip(expert.get_action(env.expert_observation), -1.0, 1.0).astype(np.float32)
                    values = dict(zip(STATE_NAMES, obs["agent_pos"].tolist(), strict=True))
                    values[f"{CAMERA}_depth"] = _depth_mm_uint16(obs["depth"])
                    frame = {
                        **build_dataset_frame(features, values, "observation"),
                        **(metaworld_depth_camera(env).frame_values(CAMERA) if per_frame_calibration else {}),
                        **build_dataset_frame(
                            features, dict(zip(ACTION_NAMES, action.tolist(), strict=True)), "action"
                        ),
                        "task": task,
                    }
                    if len(checks) + len(episode_checks) < check_frames and t % 50 == 0:
                        episode_checks.append((frames + t, obs["depth"][..., 0] / 1000.0))
                    dataset.add_frame(frame)
                    obs, _, _, truncated, info = env.step(action)
                    n_success = int(info["success_steps"])
                    if truncated:
                        break
                if n_success >= min_success_steps:
                    dataset.save_episode()
                    frames += t + 1
                    kept.append(seed)
                    success_steps.append(n_success)
                    checks.extend(episode_checks)
                    bar.update(1)
                else:
                    dataset.clear_episode_buffer()
                    rejected.append(seed)
                    if len(rejected) > max_retries:
                        raise RuntimeError(f"the expert for {task} failed {len(rejected)} episodes (seeds {rejected})")
                seed += 1
        calib = metaworld_depth_camera(env)
        dataset.finalize()
        if not per_frame_calibration:
            write_dataset_calibration(staging, DEPTH_KEY, calib)
        info = {
            "task": task,
            "repo_id": repo_id,
            "scene_stream": DEMO_STREAM,
            "episode_seeds": kept,
            "rejected_seeds": rejected,
            "success_steps": success_steps,
            "frames": frames,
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
        (staging / "meta" / "pocketdp3_collection.json").write_text(json.dumps(info, indent=2) + "\n")
        if root.exists():
            old = root.with_name(f".{root.name}.old-{time.time_ns()}")
            root.rename(old)
            staging.rename(root)
            shutil.rmtree(old, ignore_errors=True)
        else:
            staging.rename(root)
        return info
    finally:
        env.close()
        if dataset is not None:
            with contextlib.suppress(Exception):
                dataset.finalize()
        shutil.rmtree(work, ignore_errors=True)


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
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--check-frames", type=int, default=8, help="frames compared with the simulator's depth (default 8)")
    p.add_argument(
        "--per-frame-calibration",
        action="store_true",
        help="store observation.intrinsics/extrinsics.corner2 in every frame instead of a camera file",
    )
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import datasets

    datasets.disable_progress_bars()
    try:
        info = record(
            args.task,
            args.root,
            args.repo_id,
            episodes=args.episodes,
            seed_start=args.seed_start,
            max_steps=args.max_steps,
            height=args.height,
            width=args.width,
            check_frames=args.check_frames,
            per_frame_calibration=args.per_frame_calibration,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except (ValueError, FileExistsError, RuntimeError) as err:
        print(f"record_metaworld_depth: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("record_metaworld_depth: interrupted; nothing was written", file=sys.stderr)
        return 130
    print(json.dumps(info, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
