"""Bake point clouds into a copy of a depth-camera dataset: ``lerobot-pocketdp3-convert``.

``lerobot-pocketdp3-convert --root DIR --repo-id ID --out OUT_DIR --out-repo-id OUT_ID \\
    --depth-key observation.images.top_depth --box X0 Y0 Z0 X1 Y1 Z1``

Writes a new LeRobotDataset in which the depth feature is replaced by ``observation.pointcloud`` (N, 3)
float32, made by the same :class:`lerobot_pocketdp3.depth.DepthToPointCloud` the policy's depth step runs
(so training on the copy sees exactly the points the step would make on the fly), and keeps every other
feature, episode and task (``--keep-depth`` keeps the depth video as well). The calibration comes from
``--camera-file``, else from per-frame ``observation.intrinsics.<cam>`` / ``observation.extrinsics.<cam>`` next
to ``observation.images.<cam>_depth`` (every frame converted with its own; ``--depth-scale`` for raw units that
are not millimetres), else from the camera file stored with the depth in ``meta/info.json``
(``python -m lerobot_pocketdp3.calibrate`` puts it there).

The point-cloud feature records where its points came from (``info.pocketdp3_depth_source``: depth key and
shape, camera file, box, N, stride), so ``lerobot-train --policy.depth_key=<key>`` on the copy trains a policy
whose saved preprocessor converts live depth on the robot with the same settings.

Training on the copy is much faster than converting on the fly: LeRobot's reader decodes every depth frame of
every training window from video, the copy decodes each frame once (docs/real_robot.md). The output is
written by :class:`lerobot_pocketdp3.dataset_writer.StagedDataset`: beside ``--out`` and renamed into place
when complete, so an error, Ctrl-C or SIGTERM leaves nothing behind.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_pocketdp3.camera import (
    CALIBRATION_INFO_KEY,
    CameraCalibration,
    dataset_frame_calibration_keys,
    read_dataset_calibration,
)
from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD
from lerobot_pocketdp3.dataset_writer import StagedDataset, add_writer_arguments, run_cli
from lerobot_pocketdp3.depth import BAKED_SETTINGS, DepthToPointCloud, box_from_values

__all__ = ["DEPTH_SOURCE_INFO_KEY", "ConvertResult", "convert", "main"]

logger = logging.getLogger(__name__)

DEPTH_SOURCE_INFO_KEY = "pocketdp3_depth_source"
_DEFAULT_KEYS = ("index", "timestamp", "frame_index", "episode_index", "task_index")


class ConvertResult(dict):
    """What :func:`convert` wrote: ``root``, ``frames``, ``episodes``, ``seconds``."""


def _frame_value(value: Any, ft: dict) -> Any:
    """A value read back by LeRobot's reader -> what its writer's ``add_frame`` accepts for feature ``ft``."""
    if hasattr(value, "numpy"):
        value = value.numpy()
    if ft["dtype"] in ("image", "video"):
        arr = np.asarray(value)
        h, w, c = ft["shape"]
        return arr.transpose(1, 2, 0) if arr.shape == (c, h, w) else arr  # the reader gives (C, H, W)
    if ft["dtype"] == "string":
        return value
    return np.asarray(value, dtype=ft["dtype"]).reshape(ft["shape"])


def convert(
    root: str | Path,
    repo_id: str,
    out: str | Path,
    out_repo_id: str,
    *,
    depth_key: str,
    box: Sequence[float],
    camera_file: str | Path | None = None,
    n_points: int = 512,
    pixel_stride: int = 4,
    max_points_before_fps: int = 2048,
    keep_depth: bool = False,
    depth_scale: float | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> ConvertResult:
    """Write ``out``: the dataset at ``root`` with ``depth_key`` turned into ``observation.pointcloud``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    staged = StagedDataset(out, overwrite=overwrite, option="--out")
    # Millimetres from the reader, as lerobot-train reads them: the same floats, hence the same points.
    src = LeRobotDataset(repo_id, root=root)
    features = src.meta.features
    if depth_key not in features:
        depth = [k for k in src.meta.depth_keys]
        raise KeyError(f"{root} has no feature {depth_key!r}; its depth features are {depth}")
    if OBS_POINTCLOUD in features:
        raise ValueError(f"{root} already has {OBS_POINTCLOUD!r}; convert the dataset that holds only depth")
    # Millimetre float depth (LeRobot's reader), the settings recorded with the points (BAKED_SETTINGS).
    settings = {
        "n_points": n_points,
        "pixel_stride": pixel_stride,
        "max_points_before_fps": max_points_before_fps,
        "float_unit": "mm",
    }
    frame_keys = dataset_frame_calibration_keys(features, depth_key) if camera_file is None else None
    if frame_keys is not None:
        k_key, t_key = frame_keys
        converter = DepthToPointCloud.per_frame(
            box_from_values(box),
            **settings,
            depth_scale=1e-3 if depth_scale is None else float(depth_scale),
            name=depth_key,
            intrinsics_name=k_key,
            extrinsics_name=t_key,
        )
        calibration: dict[str, Any] = {"intrinsics_key": k_key, "extrinsics_key": t_key, "depth_scale": depth_scale}

        def step(item: dict) -> np.ndarray:
            return converter(item[depth_key].numpy(), item[k_key].numpy(), item[t_key].numpy())

    else:
        if depth_scale is not None:
            raise ValueError(
                f"--depth-scale is for per-frame calibration; the camera file has its own, got {depth_scale}"
            )
        if camera_file is not None:
            calib = CameraCalibration.load(camera_file)
        else:
            calib = read_dataset_calibration(features, depth_key)
            if calib is None:
                raise ValueError(
                    f"{root} stores no camera file with {depth_key!r} and no per-frame calibration: pass "
                    "--camera-file, or write it into the dataset with `python -m lerobot_pocketdp3.calibrate`"
                )
        converter = DepthToPointCloud.from_calibration(calib, box_from_values(box), **settings, name=depth_key)
        calibration = {"camera": calib.to_dict()}

        def step(item: dict) -> np.ndarray:
            return converter(item[depth_key].numpy())

    source = {
        "depth_key": depth_key,
        "depth_shape": list(features[depth_key]["shape"]),
        **calibration,
        **{name: converter.settings.to_values()[name] for name in BAKED_SETTINGS},
        "source_repo_id": repo_id,
    }
    new_features = {k: dict(ft) for k, ft in features.items() if k not in _DEFAULT_KEYS}
    if not keep_depth:
        del new_features[depth_key]
    new_features[OBS_POINTCLOUD] = {
        "dtype": "float32",
        "shape": (n_points, 3),
        "names": ["points", "xyz"],
        "info": {DEPTH_SOURCE_INFO_KEY: source},
    }
    copied = [k for k in new_features if k != OBS_POINTCLOUD]
    kept_depth = set(src.meta.depth_keys) & set(copied)
    for k in kept_depth:  # re-encoded from float metres: the writer records the unit and codec afresh
        info = new_features[k].get("info") or {}
        new_features[k]["info"] = {n: info[n] for n in ("is_depth_map", CALIBRATION_INFO_KEY) if n in info}

    start = time.perf_counter()
    with staged:
        dst = staged.create(
            repo_id=out_repo_id,
            fps=src.fps,
            features=new_features,
            robot_type=src.meta.robot_type,
            use_videos=len(src.meta.video_keys) > 0,
        )
        episode_index = None
        with tqdm(total=len(src), desc=f"{depth_key} -> {OBS_POINTCLOUD}", unit="frame", disable=not progress) as bar:
            for i in range(len(src)):
                item = src[i]
                ep = int(item["episode_index"])
                if episode_index is not None and ep != episode_index:
                    dst.save_episode()
                episode_index = ep
                frame = {k: _frame_value(item[k], new_features[k]) for k in copied}
                for k in kept_depth:  # float millimetres -> float metres, which LeRobot's writer records as "m"
                    frame[k] = frame[k] / np.float32(1000.0)
                frame[OBS_POINTCLOUD] = step(item)
                frame["task"] = item["task"]
                dst.add_frame(frame)
                bar.update(1)
        if episode_index is not None:
            dst.save_episode()
        # LeRobot keeps a feature's "info" only for videos: record the points' provenance in info.json.
        info_path = staged.finalize() / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        info["features"][OBS_POINTCLOUD].setdefault("info", {})[DEPTH_SOURCE_INFO_KEY] = source
        info_path.write_text(json.dumps(info, indent=4) + "\n")
        root = staged.commit()
    return ConvertResult(
        root=root, frames=len(src), episodes=src.meta.total_episodes, seconds=time.perf_counter() - start
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lerobot-pocketdp3-convert", description=__doc__.split("\n")[0])
    p.add_argument("--root", type=Path, required=True, help="the depth dataset's directory")
    p.add_argument("--repo-id", required=True, help="its repo id")
    p.add_argument("--out", type=Path, required=True, help="directory of the new dataset")
    p.add_argument("--out-repo-id", required=True, help="repo id of the new dataset")
    p.add_argument("--depth-key", required=True, help="e.g. observation.images.top_depth")
    p.add_argument(
        "--box",
        type=float,
        nargs=6,
        required=True,
        metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
        help="workspace crop box in the robot base frame, metres",
    )
    p.add_argument("--camera-file", type=Path, help="camera file (default: the one stored in the dataset)")
    p.add_argument("--n-points", type=int, default=512)
    p.add_argument("--pixel-stride", type=int, default=4)
    p.add_argument("--max-points-before-fps", type=int, default=2048)
    p.add_argument("--keep-depth", action="store_true", help="keep the depth feature next to the points")
    p.add_argument(
        "--depth-scale",
        type=float,
        help="metres per raw depth unit with per-frame calibration (default 0.001, millimetres)",
    )
    add_writer_arguments(p, "--out")
    return p


def _write(args: argparse.Namespace) -> str:
    result = convert(**vars(args))  # the options are named as the arguments
    return (
        f"{result['frames']} frames of {result['episodes']} episodes in {result['seconds']:.1f} s -> {result['root']}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``lerobot-pocketdp3-convert``."""
    return run_cli(
        _parser(), argv, _write, target="out", errors=(ValueError, KeyError, FileExistsError, FileNotFoundError)
    )


if __name__ == "__main__":
    sys.exit(main())
