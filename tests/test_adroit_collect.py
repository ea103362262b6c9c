"""Adroit demos through the one collector, and the stock LeRobot commands on ``--env.type=adroit_pointcloud``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fixtures.cli import run_cli, small_eval_command, tiny_train_command
from lerobot_pocketdp3.collect import COLLECTION_INFO_FILE, CollectConfig, CollectionError, Suite, collect, main
from lerobot_pocketdp3.envs import env_type_for

# The door expert opens the door from about env step 27 on, so 40-step episodes pass DP3's keep rule (goal on >= 10
# simulator steps) with room to spare.
STEPS = 40


@pytest.fixture(scope="module")
def door_data(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("HF_HUB_OFFLINE", "1")
    root = tmp_path_factory.mktemp("adroit") / "adroit-door"
    result = collect(
        CollectConfig(task="adroit-door", episodes=2, max_steps=STEPS, root=root, repo_id="local/ad", progress=False)
    )
    assert result.episodes == 2 and result.frames == 2 * STEPS and result.task == "adroit-door"
    yield root
    mp.undo()


def test_suite_defaults_follow_the_task():
    assert Suite.of("door") == Suite.of("adroit-door")
    # DP3 collects 100 frames per episode, pen too (past its 50-step evaluation limit).
    assert (Suite.of("adroit-pen").max_steps, Suite.of("adroit-pen").min_success_steps) == (100, 10)
    assert (Suite.of("assembly-v3").name, Suite.of("assembly-v3").max_steps) == ("metaworld", 200)
    config = CollectConfig(task="adroit-hammer", root=Path("unused"), repo_id="local/x")
    assert (config.max_steps, config.min_success_steps) == (100, 10)
    assert env_type_for("adroit-door") == "adroit_pointcloud" and env_type_for("reach-v3") == "metaworld_pointcloud"
    with pytest.raises(ValueError, match="known tasks: door, hammer, pen"):
        Suite.of("adroit-relocat")
    with pytest.raises(ValueError, match="Adroit tasks: adroit-door, adroit-hammer, adroit-pen"):
        Suite.of("no-such-task-v3")


@pytest.mark.slow
def test_collection_writes_a_loadable_adroit_dataset(door_data):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/ad", root=door_data)
    assert len(ds) == 2 * STEPS and ds.num_episodes == 2 and ds.fps == 50
    assert ds.features["observation.state"]["shape"] == (24,) and ds.features["action"]["shape"] == (28,)
    item = ds[STEPS + 1]
    assert item["observation.pointcloud"].shape == (512, 3) and item["observation.state"].shape == (24,)
    assert item["task"] == "adroit-door" and int(item["episode_index"]) == 1
    stats = ds.meta.stats["observation.pointcloud"]
    assert np.asarray(stats["min"]).shape == (3,) and np.asarray(stats["min"])[2] >= 0.01 - 1e-5  # above the table
    assert np.all(np.abs(np.asarray(ds.meta.stats["action"]["max"])) <= 1.0)
    info = json.loads((door_data / COLLECTION_INFO_FILE).read_text())
    assert info["suite"] == "adroit" and info["scene_stream"] == "demo" and info["episode_seeds"] == [0, 1]
    assert info["success_rule"] == "dp3"  # the rule the keep test counted goals with
    assert all(n >= 10 for n in info["success_steps"]) and info["config"]["max_steps"] == STEPS
    assert sorted(p.name for p in door_data.parent.iterdir() if p.name.startswith(".")) == []


@pytest.mark.slow
def test_an_expert_that_cannot_succeed_is_rejected(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    # 5 env steps: the door cannot open, so every seed fails DP3's keep rule.
    config = CollectConfig(
        task="adroit-door",
        episodes=1,
        max_steps=5,
        max_retries=1,
        root=tmp_path / "d",
        repo_id="local/x",
        progress=False,
    )
    with pytest.raises(CollectionError, match=r"expert for adroit-door failed 2 episodes \(seeds \[0, 1\]"):
        collect(config)
    assert not (tmp_path / "d").exists()


def test_unknown_adroit_task_is_a_clear_cli_error(tmp_path, capsys):
    assert main(["--task", "adroit-dor", "--root", str(tmp_path / "d"), "--repo-id", "local/x"]) == 2
    assert "did you mean door" in capsys.readouterr().err and not (tmp_path / "d").exists()


@pytest.mark.slow
def test_lerobot_train_and_eval_on_adroit_pointcloud(door_data, tmp_path):
    run = tmp_path / "run"
    # lerobot-train evaluates on the env during training (2 steps, one 4-step evaluation of 2 episodes) ...
    run_cli(
        tiny_train_command(
            door_data,
            "local/ad",
            run,
            "--env.type=adroit_pointcloud",
            "--env.task=adroit-door",
            "--env.episode_length=4",
            "--env_eval_freq=2",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
        )
    )
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((ckpt / "config.json").read_text())["output_features"]["action"]["shape"] == [28]
    # ... and lerobot-eval scores the checkpoint on evaluation scenes.
    out = tmp_path / "eval"
    run_cli(
        small_eval_command(
            ckpt,
            "adroit_pointcloud",
            "door",
            2,
            out,
            "--env.episode_length=6",
            "--seed=1000",
        )
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and 0.0 <= info["overall"]["pc_success"] <= 100.0
    assert [task["task_group"] for task in info["per_task"]] == ["door"]
