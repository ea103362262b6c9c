"""The fast numeric reader gives exactly what LeRobot's own reader gives (keys and their order, dtypes, shapes, values,
padding masks, windows clamped at episode boundaries), on the installed LeRobot's reader API (0.6's per-item
``_query_hf_dataset``, 0.7's batched ``get_items``), in spawned DataLoader workers too, and is on only where it was
switched on."""

import logging
import pickle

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
# The mixed dataset: an image with a window (LeRobot's code reads it), float64 and int32 columns (LeRobot gives
# float32 and int64), a bool column, a task per episode.
MIXED_DELTAS = {"observation.image": [-0.1, 0.0], "observation.state": [-0.2, 0.0], "action": [0.0, 0.1, 0.2]}
BATCHED = fast_loading.patched_method() == "get_items"
PATCHED = fast_loading.patched_method()


def _write_mixed_dataset(root) -> None:
    features = {
        "observation.pointcloud": {"dtype": "float32", "shape": (8, 3), "names": None},
        "observation.state": {"dtype": "float64", "shape": (2,), "names": None},
        "observation.count": {"dtype": "int32", "shape": (1,), "names": None},
        "observation.flag": {"dtype": "bool", "shape": (1,), "names": None},
        "observation.image": {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/mixed", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode in range(2):
        for t in range(5):
            ds.add_frame(
                {
                    "observation.pointcloud": rng.standard_normal((8, 3)).astype(np.float32),
                    "observation.state": rng.standard_normal(2),
                    "observation.count": np.array([t], dtype=np.int32),
                    "observation.flag": np.array([t % 2 == 0]),
                    "observation.image": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
                    "action": rng.standard_normal(2).astype(np.float32),
                    "task": f"task {episode}",
                }
            )
        ds.save_episode()
    ds.finalize()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("fast") / "data"
    write_synthetic_dataset(root, n_episodes=3, episode_len=20, n_points=32)
    return root


@pytest.fixture(scope="module")
def mixed_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixed") / "data"
    _write_mixed_dataset(root)
    return root


@pytest.fixture
def fast_reader():
    """The fast reader on for one test, LeRobot's back afterwards."""
    assert fast_loading.enable()
    yield
    fast_loading.disable()


def assert_same_items(reference: list[dict], items: list[dict]) -> None:
    assert len(reference) == len(items)
    for ref, new in zip(reference, items, strict=True):
        assert list(ref) == list(new)
        for key, value in ref.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == new[key].dtype and value.shape == new[key].shape, key
                torch.testing.assert_close(value, new[key], rtol=0, atol=0, msg=key)
            else:
                assert type(value) is type(new[key]) and value == new[key], key


def _augment(image: torch.Tensor) -> torch.Tensor:
    """A random image augmentation: the fast reader must draw what LeRobot's draws."""
    return image + torch.rand(())


def _open(root, name, episodes=None) -> LeRobotDataset:
    if name == "synthetic":
        return LeRobotDataset("local/synthetic", root=root, delta_timestamps=DELTAS, episodes=episodes)
    transforms = _augment if name == "augmented" else None
    return LeRobotDataset(
        "local/mixed", root=root, delta_timestamps=MIXED_DELTAS, episodes=episodes, image_transforms=transforms
    )


def _read(ds, order) -> tuple[list[dict], list[dict] | None]:
    """Every item one by one, and (on a batched reader) the items of `order` as one batch, from a fixed seed."""
    torch.manual_seed(0)
    items = [ds[i] for i in range(len(ds))]
    return items, ds.__getitems__(order) if BATCHED else None


@pytest.mark.parametrize(
    ("name", "episodes"), [("synthetic", None), ("synthetic", [0, 2]), ("mixed", None), ("augmented", [1])]
)
def test_fast_reader_matches_lerobots_reader(root, mixed_root, name, episodes):
    fast_loading.disable()
    ds = _open(root if name == "synthetic" else mixed_root, name, episodes)
    order = list(np.random.default_rng(0).permutation(len(ds))) + [0, 0, len(ds) - 1]
    reference = _read(ds, order)
    assert fast_loading.enable()
    try:
        fast = _read(ds, order)
        if BATCHED:  # the fast items were served, not LeRobot's after a failed first-batch check
            state = ds.reader._pocketdp3_marker
            assert state.checked and not state.use_lerobots
    finally:
        fast_loading.disable()
    assert_same_items(reference[0], fast[0])
    if BATCHED:
        assert_same_items(reference[1], fast[1])
    # The windows really are windows: an episode's first frame repeats in the window and is flagged as padding.
    first = fast[0][0]
    if name == "synthetic":
        assert first["observation.pointcloud"].shape == (2, 32, 3)
        assert first["observation.pointcloud_is_pad"].tolist() == [True, False]
        np.testing.assert_array_equal(first["observation.pointcloud"][0], first["observation.pointcloud"][1])
        last = fast[0][len(ds) - 1]
        assert last["action_is_pad"].tolist() == [False, False] + [True] * 14
    else:
        assert first["observation.state"].dtype == torch.float32 and first["observation.count"].dtype == torch.int64
        assert first["observation.image"].shape == (2, 3, 8, 8) and first["task"] == f"task {(episodes or [0])[0]}"


@pytest.mark.skipif(not BATCHED, reason="the first-batch check is the batched reader's (LeRobot 0.7)")
def test_batched_reader_keeps_lerobots_where_its_first_batch_differs(root, fast_reader, monkeypatch, caplog):
    """A LeRobot release that assembled items differently would show on the first batch: that reader then logs a
    warning and serves LeRobot's items from there on."""
    fast_items = fast_loading._fast_items

    def one_value_off(*args):
        items = fast_items(*args)
        items[0]["action"] = items[0]["action"] + 1
        return items

    monkeypatch.setattr(fast_loading, "_fast_items", one_value_off)
    ds = _open(root, "synthetic")
    with caplog.at_level(logging.WARNING, logger=fast_loading.__name__):
        first = ds.__getitems__([3, 4])
    assert "differs from LeRobot's" in caplog.text and "'action'" in caplog.text
    later = ds.__getitems__([5, 6])
    fast_loading.disable()
    assert_same_items(ds.__getitems__([3, 4]), first)
    assert_same_items(ds.__getitems__([5, 6]), later)


def test_switched_on_by_pocketdp3s_training_windows():
    """Building a PocketDP3 config changes nothing; LeRobot asking it for its training windows (what lerobot-train's
    dataset factory does) switches the reader on; disable() puts LeRobot's back."""
    fast_loading.disable()
    lerobots = {name: vars(DatasetReader)[name] for name in (PATCHED, "__init__")}
    config = make_config()
    assert {name: vars(DatasetReader)[name] for name in lerobots} == lerobots and not fast_loading.is_enabled()
    assert config.observation_delta_indices == [-1, 0]
    assert fast_loading.is_enabled()
    assert vars(DatasetReader)[PATCHED].__module__ == "lerobot_pocketdp3.fast_loading"
    fast_loading.disable()
    assert {name: vars(DatasetReader)[name] for name in lerobots} == lerobots and not fast_loading.is_enabled()


def test_switch_off_with_environment_variable(monkeypatch):
    fast_loading.disable()
    monkeypatch.setenv("POCKETDP3_FAST_LOADER", "0")
    assert fast_loading.enable() is False and not fast_loading.is_enabled()
    make_config().observation_delta_indices  # noqa: B018  as lerobot-train reads it
    assert not fast_loading.is_enabled()


def test_extracted_arrays_stay_out_of_the_datasets_pickle(root, fast_reader):
    ds = _open(root, "synthetic")
    size = len(pickle.dumps(ds))
    ds[0], ds[len(ds) - 1]  # noqa: B018  the arrays are extracted here
    extracted = sum(array.nbytes for array in ds.reader._pocketdp3_marker.arrays.values())
    assert extracted > 20_000  # the point clouds alone: 60 frames x 32 x 3 float32
    assert len(pickle.dumps(ds.reader._pocketdp3_marker)) < 200
    assert len(pickle.dumps(ds)) < size + extracted / 4  # what grows is LeRobot's own column views
    assert pickle.loads(pickle.dumps(ds)).reader._pocketdp3_marker.arrays == {}


def test_fast_reader_reaches_spawned_dataloader_workers(root):
    """lerobot-train spawns its DataLoader workers; the dataset's pickle carries the fast reader along, and the batch
    a worker makes is LeRobot's."""
    fast_loading.disable()
    reference = torch.utils.data.default_collate([_open(root, "synthetic")[i] for i in range(4)])
    assert fast_loading.enable()
    try:
        ds = _open(root, "synthetic")
        loader = torch.utils.data.DataLoader(
            ds,
            batch_size=4,
            num_workers=1,
            multiprocessing_context="spawn",
            worker_init_fn=assert_fast_reader_in_worker,
        )
        batch = next(iter(loader))
    finally:
        fast_loading.disable()
    assert batch["observation.pointcloud"].shape == (4, 2, 32, 3) and batch["action"].shape == (4, 16, 4)
    assert list(batch) == list(reference)
    for key, value in reference.items():
        if isinstance(value, torch.Tensor):
            assert batch[key].dtype == value.dtype, key
            torch.testing.assert_close(batch[key], value, rtol=0, atol=0, msg=key)
        else:
            assert batch[key] == value, key
