"""The fast numeric reader gives exactly what LeRobot's own reader gives, key by key, dtype by dtype."""

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_pocketdp3 import fast_loading
from synthetic import assert_fast_reader_in_worker, write_synthetic_dataset

DELTAS = {"observation.pointcloud": [-0.1, 0.0], "observation.state": [-0.1, 0.0],
          "action": [i / 10 for i in range(-1, 15)]}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("fast") / "data"
    write_synthetic_dataset(root, n_episodes=3, episode_len=20, n_points=32)
    return root


@pytest.mark.parametrize("episodes", [None, [0, 2]])
def test_fast_reader_matches_lerobots_reader(root, episodes):
    ds = LeRobotDataset("local/synthetic", root=root, delta_timestamps=DELTAS, episodes=episodes)
    indices = list(range(len(ds)))
    fast_loading.uninstall()
    try:
        reference = [ds[i] for i in indices]
    finally:
        assert fast_loading.install()
    fast = [ds[i] for i in indices]
    for ref, new in zip(reference, fast, strict=True):
        assert set(ref) == set(new)
        for key, value in ref.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == new[key].dtype and value.shape == new[key].shape, key
                torch.testing.assert_close(value, new[key], rtol=0, atol=0, msg=key)
            else:
                assert value == new[key], key
    # The windows really are windows: first frame of an episode repeats and is flagged as padding.
    first = fast[0]
    assert first["observation.pointcloud"].shape == (2, 32, 3)
    assert first["observation.pointcloud_is_pad"].tolist() == [True, False]
    np.testing.assert_array_equal(first["observation.pointcloud"][0], first["observation.pointcloud"][1])


def test_switch_off_with_environment_variable(monkeypatch):
    fast_loading.uninstall()
    monkeypatch.setenv("POCKETDP3_FAST_LOADER", "0")
    try:
        assert fast_loading.install() is False
    finally:
        monkeypatch.delenv("POCKETDP3_FAST_LOADER")
        assert fast_loading.install()


def test_fast_reader_reaches_spawned_dataloader_workers(root):
    """lerobot-train spawns its DataLoader workers; the dataset's pickle carries the fast reader along."""
    ds = LeRobotDataset("local/synthetic", root=root, delta_timestamps=DELTAS)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=1, multiprocessing_context="spawn",
                                         worker_init_fn=assert_fast_reader_in_worker)
    batch = next(iter(loader))
    assert batch["observation.pointcloud"].shape == (4, 2, 32, 3)
