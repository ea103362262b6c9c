"""A tiny synthetic point-cloud LeRobotDataset written to disk, for tests that need real LeRobot data.

Each episode is a point (the "object") on a table; the cloud holds points around it and the action moves
an end effector towards it, so the data has learnable structure and real per-axis statistics.
"""

from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

N_POINTS = 64
STATE_DIM = 9
ACTION_DIM = 4


def synthetic_features(n_points: int = N_POINTS) -> dict:
    return {
        "observation.pointcloud": {"dtype": "float32", "shape": (n_points, 3), "names": ["x", "y", "z"]},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }


def write_synthetic_dataset(
    root: Path,
    repo_id: str = "local/synthetic",
    n_episodes: int = 3,
    episode_len: int = 24,
    n_points: int = N_POINTS,
    seed: int = 0,
) -> LeRobotDataset:
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=10, features=synthetic_features(n_points), root=root, use_videos=False
    )
    for _ in range(n_episodes):
        target = rng.uniform([-0.3, 0.4, 0.0], [0.3, 0.8, 0.2]).astype(np.float32)
        ee = np.array([0.0, 0.6, 0.3], dtype=np.float32)
        for _ in range(episode_len):
            move = np.clip(target - ee, -0.05, 0.05)
            cloud = np.concatenate(
                [
                    target + 0.02 * rng.standard_normal((n_points // 2, 3)),
                    ee + 0.02 * rng.standard_normal((n_points - n_points // 2, 3)),
                ]
            ).astype(np.float32)
            state = np.concatenate([ee, ee + [0.01, 0, 0], ee - [0.01, 0, 0]]).astype(np.float32)
            action = np.concatenate([move / 0.05, [1.0]]).astype(np.float32)
            ds.add_frame(
                {
                    "observation.pointcloud": cloud,
                    "observation.state": state,
                    "action": action,
                    "task": "reach the point",
                }
            )
            ee = ee + move
        ds.save_episode()
    ds.finalize()
    return ds


def assert_fast_reader_in_worker(worker_id: int) -> None:
    """DataLoader worker_init_fn. Lives here, in a module that does not import lerobot_pocketdp3, so that
    only the dataset's own pickle can have brought the fast reader into a spawned worker."""
    from lerobot.datasets.dataset_reader import DatasetReader

    method = "get_items" if hasattr(DatasetReader, "get_items") else "_query_hf_dataset"  # LeRobot 0.7 / 0.6
    assert getattr(DatasetReader, method).__module__ == "lerobot_pocketdp3.fast_loading", "fast reader not in worker"
