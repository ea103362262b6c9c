"""End to end with the stock LeRobot commands: collect -> lerobot-train (a few steps) -> lerobot-eval.

lerobot-eval runs on ``--env.type=metaworld_pointcloud`` and must write ``eval_info.json``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_pocketdp3.collect import CollectConfig, collect
from lerobot_pocketdp3.compat import tracker_flags

BIN = Path(sys.executable).parent
TASK = "coffee-button-v3"  # its expert succeeds within 50 steps


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, f"{cmd[0]} failed:\n{result.stderr[-4000:]}"
    return result


@pytest.mark.slow
def test_lerobot_eval_on_the_point_cloud_env_writes_eval_info(tmp_path):
    data = tmp_path / "data"
    collect(CollectConfig(task=TASK, episodes=2, max_steps=50, root=data, repo_id="local/mw-eval", progress=False))
    run = tmp_path / "run"
    _run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=pocketdp3",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            "--dataset.repo_id=local/mw-eval",
            f"--dataset.root={data}",
            "--steps=2",
            "--batch_size=4",
            "--save_freq=2",
            "--log_freq=1",
            "--num_workers=0",
            *tracker_flags(),
            f"--output_dir={run}",
        ]
    )
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "config.json").is_file()

    out = tmp_path / "eval"
    _run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--env.type=metaworld_pointcloud",
            f"--env.task={TASK}",
            "--env.episode_length=12",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            "--seed=1000",
            f"--output_dir={out}",
        ]
    )
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0
    episodes = [ep for task in info["per_task"] for ep in task["metrics"]["successes"]]
    assert len(episodes) == 2
    assert any(task["task_group"] == TASK for task in info["per_task"])
