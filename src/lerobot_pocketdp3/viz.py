"""One dataset frame as a PNG: the point cloud from two viewpoints and the camera's RGB image.

``lerobot-pocketdp3-viz --root DIR --repo-id ID --frame 0 --out frame.png``

A quick check of camera and crop box: the cloud should show the gripper, the forearm and the task's
objects, with the table top cut away.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from lerobot.utils.constants import OBS_IMAGE

from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD

__all__ = ["load_frame", "main", "render_frame"]

logger = logging.getLogger(__name__)


def load_frame(root: Path, repo_id: str, frame: int) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Points (N, 3) float32, RGB (H, W, 3) uint8 or None, and a title, for frame ``frame``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=root)
    if not 0 <= frame < len(dataset):
        raise ValueError(f"frame {frame} is out of range: the dataset at {root} has {len(dataset)} frames")
    if OBS_POINTCLOUD not in dataset.features:
        raise ValueError(f"the dataset at {root} has no {OBS_POINTCLOUD!r} feature: {sorted(dataset.features)}")
    item = dataset[frame]
    points = np.asarray(item[OBS_POINTCLOUD], dtype=np.float32)
    image = None
    if OBS_IMAGE in item:
        chw = np.asarray(item[OBS_IMAGE], dtype=np.float32)  # (3, H, W) in [0, 1]
        image = (np.clip(chw.transpose(1, 2, 0), 0.0, 1.0) * 255).round().astype(np.uint8)
    title = f"{repo_id}  frame {frame}  (episode {int(item['episode_index'])}, step {int(item['frame_index'])})"
    return points, image, title


def render_frame(points: np.ndarray, image: np.ndarray | None, out: Path, title: str = "") -> Path:
    """Write ``out``: the cloud (N, 3) seen obliquely and from above, coloured by height, and the image."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    n_panels = 3 if image is not None else 2
    fig = plt.figure(figsize=(5 * n_panels, 5))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
    views = (("oblique", 25.0, -60.0), ("top (x right, y up)", 90.0, -90.0))
    for i, (name, elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, n_panels, i + 1, projection="3d")
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=pts[:, 2], cmap="viridis", s=4, depthshade=False)
        for axis, c in zip("xyz", centre, strict=True):
            getattr(ax, f"set_{axis}lim")(c - half, c + half)
            getattr(ax, f"set_{axis}label")(f"{axis} (m)")
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        if elev == 90.0:
            ax.set_zticks([])
            ax.set_zlabel("")
        ax.set_title(f"{len(pts)} points, {name}")
    if image is not None:
        ax = fig.add_subplot(1, n_panels, n_panels)
        ax.imshow(image)
        ax.set_axis_off()
        ax.set_title(f"RGB {image.shape[1]}x{image.shape[0]}")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.94))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``lerobot-pocketdp3-viz``."""
    p = argparse.ArgumentParser(
        prog="lerobot-pocketdp3-viz", description="Render one dataset frame's point cloud and image to PNG."
    )
    p.add_argument("--root", type=Path, required=True, help="dataset directory")
    p.add_argument("--repo-id", required=True, help="dataset repo id, e.g. local/mw-assembly")
    p.add_argument("--frame", type=int, default=0, help="global frame index (default 0)")
    p.add_argument("--out", type=Path, default=Path("frame.png"), help="PNG to write (default frame.png)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        points, image, title = load_frame(args.root, args.repo_id, args.frame)
    except (ValueError, FileNotFoundError) as err:
        print(f"lerobot-pocketdp3-viz: error: {err}", file=sys.stderr)
        return 2
    out = render_frame(points, image, args.out, title)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
