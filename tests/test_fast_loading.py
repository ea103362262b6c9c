"""The fast numeric reader gives exactly what LeRobot's own reader gives, key by key, dtype by dtype, and is on only
where it was switched on (LeRobot 0.6; on 0.7 LeRobot's reader is used as it is)."""

import numpy as np
import pytest
import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fixtures.configs import make_config
from fixtures.synthetic import assert_fast_reader_in_worker, write_synthetic_dataset
from lerobot_pocketdp3 import fast_loading

DELTAS = {
    "observation.pointcloud": [-0.1, 0.0],
    "observation.state": [-0.1, 0.0],
    "action": [i / 10 for i in range(-1, 15)],
}
NATIVE = fast_loading.lerobot_reads_windows_natively()
needs_06 = pytest.mark.skipif(NATIVE, reason="LeRobot 0.7 reads windows itself; the fast reader is not used there")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("fast") / "data"
    write_synthetic_dataset(root, n_episodes=3, episode_len=20, n_points=32)
    return root


@pytest.fixture
def fast_reader():
    """The fast reader on for one test, LeRobot's back afterwards."""
    assert fast_loading.enable()
    yield
    fast_loading.disable()


@needs_06
@pytest.mark.parametrize("episodes", [None, [0, 2]])
def test_fast_reader_matches_lerobots_reader(root, episodes):
    fast_loading.disable()
    ds = LeRobotDataset("local/synthetic", root=root, delta_timestamps=DELTAS, episodes=episodes)
    indices = list(range(len(ds)))
    reference = [ds[i] for i in indices]
    assert fast_loading.enable()
    try:
        fast = [ds[i] for i in indices]
    finally:
        fast_loading.disable()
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


def test_switched_on_by_pocketdp3s_training_windows_only_on_lerobot_06():
    """Building a PocketDP3 config changes nothing; LeRobot asking it for its training windows (what lerobot-train's
    dataset factory does) switches the reader on, on LeRobot 0.6 only; disable() puts LeRobot's back."""
    fast_loading.disable()
    lerobots = vars(DatasetReader)["_query_hf_dataset"]
    config = make_config()
    assert vars(DatasetReader)["_query_hf_dataset"] is lerobots and not fast_loading.is_enabled()
    assert config.observation_delta_indices == [-1, 0]
    assert fast_loading.is_enabled() is not NATIVE
    fast_loading.disable()
    assert vars(DatasetReader)["_query_hf_dataset"] is lerobots and not fast_loading.is_enabled()


def test_switch_off_with_environment_variable(monkeypatch):
    fast_loading.disable()
    monkeypatch.setenv("POCKETDP3_FAST_LOADER", "0")
    assert fast_loading.enable() is False and not fast_loading.is_enabled()
    make_config().observation_delta_indices  # noqa: B018  as lerobot-train reads it
    assert not fast_loading.is_enabled()


@needs_06
def test_fast_reader_reaches_spawned_dataloader_workers(root, fast_reader):
    """lerobot-train spawns its DataLoader workers; the dataset's pickle carries the fast reader along."""
    ds = LeRobotDataset("local/synthetic", root=root, delta_timestamps=DELTAS)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=4, num_workers=1, multiprocessing_context="spawn", worker_init_fn=assert_fast_reader_in_worker
    )
    batch = next(iter(loader))
    assert batch["observation.pointcloud"].shape == (4, 2, 32, 3)


@pytest.mark.skipif(not NATIVE, reason="LeRobot 0.7's reader")
def test_lerobot_07_reads_pocketdp3_windows_with_its_own_reader(root):
    lerobots = vars(DatasetReader)["_query_hf_dataset"]
    assert fast_loading.enable() is False
    ds = LeRobotDataset("local/synthetic", root=root, delta_timestamps=DELTAS)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert vars(DatasetReader)["_query_hf_dataset"] is lerobots
    assert batch["observation.pointcloud"].shape == (4, 2, 32, 3) and batch["action"].shape == (4, 16, 4)
