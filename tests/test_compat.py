"""The stock LeRobot commands on both env types, on whichever supported LeRobot release is installed (0.6 or 0.7).

`lerobot-train` with evaluation on the env during training, then `lerobot-eval` of its checkpoint, for
`metaworld_pointcloud` and `adroit_pointcloud`, through the examples' scripts and the flags of the installed
release from :mod:`lerobot_pocketdp3.compat`; and those flags themselves against the installed lerobot-train's config.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_pocketdp3 import compat
from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config
from lerobot_pocketdp3.precision import resolve_use_amp
from lerobot_pocketdp3.recipes import RECIPES

BIN = Path(sys.executable).parent
TRAIN_FIELDS = {f.name for f in dataclasses.fields(TrainPipelineConfig)}

EXAMPLES = Path(__file__).parents[1] / "examples"
# env type -> (the examples' TASK, its task group in eval_info.json, state size, action size)
ENVS = {
    "metaworld_pointcloud": ("reach-v3", "reach-v3", 9, 4),
    "adroit_pointcloud": ("adroit-door", "door", 24, 28),
}


def _run(cmd: list[str], **extra_env: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl", **extra_env}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, f"{cmd[0]} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def _write_dataset(root: Path, state_dim: int, action_dim: int, n_points: int = 512) -> None:
    """Two short random-walk episodes with the env's feature shapes, written by LeRobot's own writer."""
    rng = np.random.default_rng(0)
    features = {
        "observation.pointcloud": {"dtype": "float32", "shape": (n_points, 3), "names": ["x", "y", "z"]},
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/releases", fps=10, features=features, root=root, use_videos=False)
    for _ in range(2):
        for _ in range(16):
            ds.add_frame(
                {
                    "observation.pointcloud": rng.uniform(-0.5, 0.5, (n_points, 3)).astype(np.float32),
                    "observation.state": rng.uniform(-1, 1, state_dim).astype(np.float32),
                    "action": rng.uniform(-1, 1, action_dim).astype(np.float32),
                    "task": "move",
                }
            )
        ds.save_episode()
    ds.finalize()


@pytest.mark.parametrize("amp", ["auto", "true", "false"])
def test_train_flags_are_the_installed_releases_and_follow_the_precision_rule(amp):
    flags = compat.train_flags(amp, "cpu")
    names = {flag.split("=")[0].lstrip("-").split(".")[0] for flag in flags}
    assert names <= TRAIN_FIELDS, (flags, sorted(TRAIN_FIELDS))
    tracker = "trackio" if "trackio" in TRAIN_FIELDS else "wandb"
    assert f"--{tracker}.enable=false" in flags
    expected = resolve_use_amp(None if amp == "auto" else amp, "cpu")
    if "accelerator" in TRAIN_FIELDS:  # LeRobot 0.7 trains in the accelerator's precision (default "no")
        assert ("--accelerator.mixed_precision=bf16" in flags) == expected
    else:  # LeRobot 0.6 trains under autocast when the policy's use_amp is set
        assert not any(flag.startswith("--accelerator") for flag in flags)
    assert (f"--policy.use_amp={amp}" in flags) == (amp != "auto")


def test_compat_cli_prints_the_flags_on_one_line():
    out = _run([sys.executable, "-m", "lerobot_pocketdp3.release_flags", "train-flags", "--amp", "false"]).stdout
    assert out.split() == compat.train_flags("false", "cpu")
    version = _run([sys.executable, "-m", "lerobot_pocketdp3.release_flags", "version"]).stdout.strip()
    assert version == compat.lerobot_version()


def test_env_configs_build_envs_the_way_the_installed_release_asks():
    from lerobot.envs.configs import EnvConfig

    for env_type in ENVS:
        cls = EnvConfig.get_choice_class(env_type)
        overrides = cls.create_envs is not EnvConfig.create_envs
        assert overrides != compat.ENVS_FROM_SIM_SETTINGS  # LeRobot 0.7's make_env refuses an override
    if compat.ENVS_FROM_SIM_SETTINGS:
        cfg = EnvConfig.get_choice_class("metaworld_pointcloud")(task="reach-v3,push-v3")
        with pytest.raises(ValueError, match="one task per env config"):
            cfg.sim_settings()


@pytest.mark.slow
@pytest.mark.parametrize("env_type", list(ENVS))
def test_examples_train_with_evaluation_then_evaluate(env_type, tmp_path):
    """examples/train.sh (lerobot-train with evaluation, its flags from compat, a named recipe's flags) and
    examples/evaluate.sh. One env trains with the ``cpu`` recipe, the other with the default (``paper``)."""
    task, group, state_dim, action_dim = ENVS[env_type]
    recipe = "cpu" if env_type == "metaworld_pointcloud" else None
    data, run, out = tmp_path / "data", tmp_path / "run", tmp_path / "eval"
    _write_dataset(data, state_dim, action_dim)
    scripts = {"PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}", "TASK": task, "USE_PIXELS": "false"}
    train = _run(
        [str(EXAMPLES / "train.sh")],
        **scripts,
        DATA=str(data),
        REPO_ID="local/releases",
        RUN=str(run),
        STEPS="2",
        BATCH="4",
        EVAL_FREQ="2",
        EVAL_EPISODES="2",
        WORKERS="0",
        AMP="false",
        TRAIN_ARGS="--env.episode_length=3",
        RECIPE=recipe or "",  # empty: train.sh's default
    )
    assert "Eval policy at step 2" in train.stdout, train.stdout[-3000:]
    assert "Eval policy at step 2" in Path(f"{run}.log").read_text()  # the log the report reads
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    train_config = json.loads((ckpt / "train_config.json").read_text())
    assert train_config["env"]["type"] == env_type and train_config["policy"]["use_amp"] is False
    assert train_config["env"]["video_envs"] == 4  # RGB only for the episodes lerobot-train records
    expected = RECIPES[recipe or "paper"].policy
    assert {k: train_config["policy"][k] for k in expected} == {k: float(v) for k, v in expected.items()}
    assert train_config["policy"]["optimizer_lr"] == (1e-3 if recipe else PocketDP3Config().optimizer_lr)
    if "accelerator" in train_config:  # LeRobot 0.7: trained in float32 as asked
        assert train_config["accelerator"]["mixed_precision"] == "no"

    _run(
        [str(EXAMPLES / "evaluate.sh")],
        **scripts,
        CKPT=str(ckpt),
        EVAL_OUT=str(out),
        EPISODES="2",
        EVAL_ARGS="--env.episode_length=3",
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and 0.0 <= info["overall"]["pc_success"] <= 100.0
    assert [g["task_group"] for g in info["per_task"]] == [group]
