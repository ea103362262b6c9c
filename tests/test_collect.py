"""Expert demo collection into a LeRobotDataset, its failure modes, and the PNG picture (interrupts, --overwrite
and an existing --root: test_dataset_writer, for all three writers)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lerobot_pocketdp3.collect import COLLECTION_INFO_FILE, CollectConfig, CollectionError, collect, main

# coffee-button-v3's expert succeeds from step ~30-40, so 50-step episodes pass DP3's 5-step filter.
TASK = "coffee-button-v3"
STEPS = 50


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, monkeypatch_module):
    root = tmp_path_factory.mktemp("collect") / "mw-coffee"
    result = collect(
        CollectConfig(task=TASK, episodes=2, max_steps=STEPS, root=root, repo_id="local/mw-coffee", progress=False)
    )
    assert result.episodes == 2 and result.frames == 2 * STEPS
    assert result.frames_per_second > 0
    return root


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    mp.setenv("HF_HUB_OFFLINE", "1")
    yield mp
    mp.undo()


def leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_collection_reloads_with_per_xyz_stats(dataset_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/mw-coffee", root=dataset_dir)
    assert len(ds) == 2 * STEPS and ds.num_episodes == 2 and ds.fps == 80
    assert ds.features["observation.pointcloud"]["shape"] == (512, 3)
    assert ds.features["observation.image"]["dtype"] == "image"
    item = ds[STEPS + 3]
    assert item["observation.pointcloud"].shape == (512, 3)
    assert item["observation.state"].shape == (9,)
    assert item["observation.image"].shape == (3, 128, 128)
    assert item["action"].shape == (4,)
    assert item["task"] == TASK and int(item["episode_index"]) == 1
    stats = ds.meta.stats["observation.pointcloud"]
    for key in ("min", "max", "mean", "std"):
        assert np.asarray(stats[key]).shape == (3,), key
    assert np.all(np.asarray(stats["min"]) >= np.array([-0.55, 0.25, 0.005]) - 1e-5)
    assert np.all(np.abs(np.asarray(ds.meta.stats["action"]["max"])) <= 1.0)
    info = json.loads((dataset_dir / COLLECTION_INFO_FILE).read_text())
    assert info["episode_seeds"] == [0, 1] and info["task"] == TASK
    assert all(n >= 5 for n in info["success_steps"])
    assert leftovers(dataset_dir.parent) == []  # no staging directory left behind


def test_collection_without_images(tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = tmp_path / "ds"
    code = main(
        ["--task", TASK, "--episodes", "1", "--max-steps", str(STEPS), "--root", str(root)]
        + ["--repo-id", "local/noimg", "--no-image", "--no-progress", "--seed-start", "5"]
    )
    assert code == 0
    ds = LeRobotDataset("local/noimg", root=root)
    assert "observation.image" not in ds.features and len(ds) == STEPS
    assert json.loads((root / COLLECTION_INFO_FILE).read_text())["episode_seeds"] == [5]


def test_unknown_task_is_a_clear_cli_error(tmp_path, capsys):
    code = main(["--task", "coffee-buton-v3", "--root", str(tmp_path / "d"), "--repo-id", "local/x"])
    assert code == 2
    assert "did you mean coffee-button-v3" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_expert_that_keeps_failing_gives_up_naming_the_task(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = tmp_path / "ds"
    # 5-step episodes can never succeed on 5 steps: every seed is rejected.
    config = CollectConfig(task=TASK, episodes=1, max_steps=5, max_retries=1, root=root, repo_id="local/x")
    with pytest.raises(CollectionError, match=rf"expert for {TASK} failed 2 episodes \(seeds \[0, 1\]"):
        collect(config)
    assert not root.exists() and leftovers(tmp_path) == []


def test_viz_writes_png(dataset_dir, tmp_path, capsys):
    from lerobot_pocketdp3.viz import main as viz_main

    out = tmp_path / "frame.png"
    assert (
        viz_main(["--root", str(dataset_dir), "--repo-id", "local/mw-coffee", "--frame", "7", "--out", str(out)]) == 0
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert viz_main(["--root", str(dataset_dir), "--repo-id", "local/mw-coffee", "--frame", "999"]) == 2
    assert "out of range" in capsys.readouterr().err
