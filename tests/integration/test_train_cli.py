"""The real `lerobot-train --policy.type=pocketdp3` on a tiny point-cloud LeRobotDataset written here."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from fixtures.synthetic import write_synthetic_dataset
from lerobot_pocketdp3.compat import tracker_flags
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

BIN = Path(sys.executable).parent
STUB = Path(__file__).parents[1] / "fixtures" / "hub_stub"


def _env(**extra) -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **extra}
    return env


def _train(tmp_path: Path, *args: str, env=None) -> subprocess.CompletedProcess:
    cmd = [
        str(BIN / "lerobot-train"),
        "--policy.type=pocketdp3",
        "--policy.device=cpu",
        "--dataset.repo_id=local/synthetic",
        f"--dataset.root={tmp_path / 'data'}",
        "--steps=6",
        "--batch_size=4",
        "--save_freq=6",
        "--log_freq=3",
        "--num_workers=0",
        *tracker_flags(),
        f"--output_dir={tmp_path / 'run'}",
        *args,
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env or _env(), timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("train")
    write_synthetic_dataset(tmp_path / "data")
    _train(tmp_path, "--policy.push_to_hub=false")
    return tmp_path


@pytest.mark.slow
def test_lerobot_train_writes_a_checkpoint_that_loads_and_acts(trained):
    ckpt = trained / "run" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "pocketdp3" and cfg["variant"] == "tiny" and cfg["num_inference_steps"] == 2
    policy = PocketDP3Policy.from_pretrained(ckpt)
    assert int(policy.ema_step) == 6  # update() ran after each optimizer step
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    ds = LeRobotDataset("local/synthetic", root=trained / "data")
    frame = ds[0]
    obs = {k: frame[k] for k in ("observation.pointcloud", "observation.state")}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    # The checkpoint's point-cloud stats are per xyz axis.
    assert ds.meta.stats["observation.pointcloud"]["min"].shape == (3,)


@pytest.mark.slow
def test_push_to_hub_uploads_model_config_processors_and_card(trained):
    """lerobot-train with --policy.push_to_hub=true; the Hub client's upload is a local stub (see hub_stub)."""
    hub = trained / "hub"
    env = _env(
        PYTHONPATH=os.pathsep.join([str(STUB), os.environ.get("PYTHONPATH", "")]), POCKETDP3_HUB_STUB_DIR=str(hub)
    )
    run = trained / "run_push"
    result = _train(
        trained, "--policy.push_to_hub=true", "--policy.repo_id=user/pocketdp3-test", f"--output_dir={run}", env=env
    )
    repo = hub / "user" / "pocketdp3-test"
    names = {p.name for p in repo.iterdir()}
    assert {
        "model.safetensors",
        "config.json",
        "train_config.json",
        "README.md",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= names, (names, result.stderr[-2000:])
    assert "pocketdp3" in (repo / "README.md").read_text()
    # What was "uploaded" loads like any checkpoint.
    policy = PocketDP3Policy.from_pretrained(repo)
    assert policy.config.type == "pocketdp3"
