"""End to end with the stock LeRobot commands: collect -> lerobot-train (a few steps) -> lerobot-eval.

lerobot-eval runs on ``--env.type=metaworld_pointcloud`` and must write ``eval_info.json``.
"""

from __future__ import annotations

import json

import pytest

from fixtures.cli import run_cli, small_eval_command, tiny_train_command
from lerobot_pocketdp3.collect import CollectConfig, collect

TASK = "coffee-button-v3"  # its expert succeeds within 50 steps


@pytest.mark.slow
def test_lerobot_eval_on_the_point_cloud_env_writes_eval_info(tmp_path):
    data = tmp_path / "data"
    collect(CollectConfig(task=TASK, episodes=2, max_steps=50, root=data, repo_id="local/mw-eval", progress=False))
    run = tmp_path / "run"
    run_cli(tiny_train_command(data, "local/mw-eval", run))
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "config.json").is_file()

    out = tmp_path / "eval"
    run_cli(
        small_eval_command(
            ckpt,
            "metaworld_pointcloud",
            TASK,
            2,
            out,
            "--env.episode_length=12",
            "--seed=1000",
        )
    )
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0
    episodes = [ep for task in info["per_task"] for ep in task["metrics"]["successes"]]
    assert len(episodes) == 2
    assert any(task["task_group"] == TASK for task in info["per_task"])
