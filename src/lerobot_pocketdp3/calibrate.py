"""Write a camera file, and an extrinsic pose, into an existing dataset (or a camera file on its own).

For a dataset recorded with LeRobot's plain RealSense camera (no intrinsics stored), or one recorded before
the camera's pose was known::

    # intrinsics and depth scale from the connected camera (or --camera-file, or --fx/--fy/--cx/--cy)
    python -m lerobot_pocketdp3.calibrate --from-realsense 123456789012 --width 640 --height 480 \\
        --pose-position 0.6 0.0 0.5 --pose-rotation 0 -1 0  -1 0 0  0 0 -1 \\
        --root DIR --depth-key observation.images.top_depth --out-camera-file top.json

``--pose-rotation`` is the 3 x 3 camera-to-base rotation, row-major, for OpenCV camera axes (x right, y down,
z forward; ``--pose-frame opengl`` for y up, looking along -z). Every source of intrinsics is checked against
the dataset's depth resolution. The dataset's ``meta/info.json`` is rewritten atomically.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from lerobot_pocketdp3.camera import CameraCalibration, read_dataset_calibration, write_dataset_calibration
from lerobot_pocketdp3.pointcloud import CameraIntrinsics

__all__ = ["calibration_from_args", "main", "read_realsense_calibration"]

logger = logging.getLogger(__name__)


def read_realsense_calibration(serial: str, width: int, height: int, fps: int = 30) -> CameraCalibration:
    """Connect the RealSense ``serial`` with depth at ``width`` x ``height``, read its calibration, disconnect."""
    from lerobot_pocketdp3.cameras.realsense import RealSenseCalibratedCamera, RealSenseCalibratedCameraConfig

    cam = RealSenseCalibratedCamera(
        RealSenseCalibratedCameraConfig(
            serial_number_or_name=serial, fps=fps, width=width, height=height, use_depth=True
        )
    )
    cam.connect()
    try:
        return cam.calibration
    finally:
        cam.disconnect()


def calibration_from_args(args: argparse.Namespace) -> CameraCalibration:
    """The calibration the arguments describe (see ``--help``)."""
    sources = [bool(args.from_realsense), args.camera_file is not None, args.fx is not None]
    if sum(sources) > 1:
        raise ValueError("give one source of intrinsics: --from-realsense, --camera-file or --fx/--fy/--cx/--cy")
    if args.from_realsense:
        if not (args.width and args.height):
            raise ValueError("--from-realsense needs --width and --height (the recorded depth resolution)")
        calib = read_realsense_calibration(args.from_realsense, args.width, args.height)
    elif args.camera_file is not None:
        calib = CameraCalibration.load(args.camera_file)
    elif args.fx is not None:
        missing = [n for n in ("fy", "cx", "cy", "width", "height") if getattr(args, n) is None]
        if missing:
            raise ValueError(f"--fx needs {', '.join('--' + m for m in missing)} as well")
        calib = CameraCalibration(
            intrinsics=CameraIntrinsics(
                fx=args.fx, fy=args.fy, cx=args.cx, cy=args.cy, width=args.width, height=args.height
            ),
            depth_scale=args.depth_scale if args.depth_scale is not None else 1e-3,
            serial=args.serial or "",
            model=args.model or "",
        )
    elif args.root is not None and args.depth_key:
        calib = read_dataset_calibration(args.root, args.depth_key)
        if calib is None:
            raise ValueError(
                f"{args.root} stores no camera file with {args.depth_key!r}: give its intrinsics "
                "with --from-realsense, --camera-file or --fx/--fy/--cx/--cy"
            )
    else:
        raise ValueError(
            "no intrinsics: give --from-realsense, --camera-file, --fx/--fy/--cx/--cy, or a "
            "--root/--depth-key that already holds a camera file"
        )
    if args.depth_scale is not None and args.fx is None:
        calib = CameraCalibration.from_dict({**calib.to_dict(), "depth_scale": args.depth_scale})
    if (args.pose_position is None) != (args.pose_rotation is None):
        raise ValueError("a pose needs both --pose-position (3 values) and --pose-rotation (9 values)")
    if args.pose_position is not None:
        calib = calib.with_pose(args.pose_position, args.pose_rotation, args.pose_frame)
    return calib


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lerobot_pocketdp3.calibrate", description=__doc__.split("\n")[0])
    src = p.add_argument_group("intrinsics (one of)")
    src.add_argument("--from-realsense", metavar="SERIAL", help="read them from this connected RealSense")
    src.add_argument("--camera-file", type=Path, help="an existing camera file")
    for name in ("fx", "fy", "cx", "cy"):
        src.add_argument(f"--{name}", type=float, help=f"pinhole {name} in pixels")
    p.add_argument("--width", type=int, help="depth image width (pixels)")
    p.add_argument("--height", type=int, help="depth image height (pixels)")
    p.add_argument("--depth-scale", type=float, help="metres per raw depth unit (default 0.001)")
    p.add_argument("--serial", help="the camera's serial number (with --fx ...)")
    p.add_argument("--model", help="the camera's model (with --fx ...)")
    p.add_argument(
        "--pose-position",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="camera position in the robot base frame, metres",
    )
    p.add_argument(
        "--pose-rotation", type=float, nargs=9, metavar="R", help="camera-to-base rotation, 9 values row-major"
    )
    p.add_argument(
        "--pose-frame",
        choices=("opencv", "opengl"),
        default="opencv",
        help="camera axes the rotation is written for (default opencv: x right, y down, z forward)",
    )
    p.add_argument("--root", type=Path, help="dataset to write the calibration into")
    p.add_argument("--depth-key", help="its depth feature, e.g. observation.images.top_depth")
    p.add_argument("--out-camera-file", type=Path, help="also (or only) write the camera file here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if (args.root is None) != (args.depth_key is None):
            raise ValueError("--root and --depth-key go together")
        if args.root is None and args.out_camera_file is None:
            raise ValueError("nothing to write: give --root/--depth-key and/or --out-camera-file")
        calib = calibration_from_args(args)
        if args.out_camera_file is not None:
            calib.save(args.out_camera_file)
            print(f"camera file -> {args.out_camera_file}")
        if args.root is not None:
            path = write_dataset_calibration(args.root, args.depth_key, calib)
            print(
                f"camera calibration of {args.depth_key} -> {path}"
                + ("" if calib.has_pose else " (no pose yet: add --pose-position/--pose-rotation before training)")
            )
    except (ValueError, KeyError, FileNotFoundError, ConnectionError, ImportError) as err:
        print(f"calibrate: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
