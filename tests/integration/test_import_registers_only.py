"""Importing the plugin registers its types and changes nothing else: no attribute of any LeRobot class or module, no
environment variable, no process-wide setting; a lerobot-train run of another policy keeps LeRobot's own reader."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fixtures.synthetic import write_synthetic_dataset
from lerobot_pocketdp3 import fast_loading

FIXTURES = Path(__file__).parents[1] / "fixtures"
SAVE_EPISODE = "lerobot.datasets.lerobot_dataset.LeRobotDataset.save_episode"


def _clean_env(**extra) -> dict:
    """This process's environment without what the plugin once set or read, so that setting it would show."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "POCKETDP3_FAST_LOADER")}
    return {**env, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **extra}


# Checked whether or not the plugin's import loads them: what lerobot-train and lerobot-record use.
ALWAYS_CHECKED = [
    "lerobot.datasets.dataset_reader",
    "lerobot.datasets.lerobot_dataset",
    "lerobot.datasets.factory",
    "lerobot.policies.factory",
    "lerobot.processor",
    "lerobot.envs.configs",
    "lerobot.envs.factory",
]


@pytest.fixture(scope="module")
def probe() -> dict:
    """import_probe.py's report, with every LeRobot module the plugin's import loads (and ALWAYS_CHECKED) imported
    before the snapshot."""
    listing = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, lerobot_pocketdp3; "
            "print(' '.join(m for m in sys.modules if m == 'lerobot' or m.startswith('lerobot.')))",
        ],
        capture_output=True,
        text=True,
        env=_clean_env(),
        timeout=300,
        check=True,
    )
    modules = ALWAYS_CHECKED + [m for m in listing.stdout.split() if m not in ALWAYS_CHECKED]
    result = subprocess.run(
        [sys.executable, str(FIXTURES / "import_probe.py"), *modules],
        capture_output=True,
        text=True,
        env=_clean_env(),
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["classes_checked"] > 100 and set(ALWAYS_CHECKED) <= set(report["loaded"])
    return report


def test_import_changes_no_lerobot_class_module_env_or_setting(probe):
    assert probe["class_changes"] == []
    assert probe["module_changes"] == []
    assert probe["env_changes"] == []  # MUJOCO_GL among them: the sim envs no longer set it
    assert probe["setting_changes"] == []


def test_import_leaves_save_episode_alone(probe):
    assert SAVE_EPISODE not in probe["class_changes"]  # the calibrated camera records without patching it


def test_import_registers_policy_processors_envs_and_camera():
    from lerobot.cameras.configs import CameraConfig
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.processor import ProcessorStepRegistry

    assert PreTrainedConfig.get_choice_class("pocketdp3").__module__ == "lerobot_pocketdp3.configuration_pocketdp3"
    for env_type in ("metaworld_pointcloud", "adroit_pointcloud"):
        assert EnvConfig.get_choice_class(env_type).__module__.startswith("lerobot_pocketdp3.envs")
    assert CameraConfig.get_choice_class("intelrealsense_calibrated").__module__.startswith("lerobot_pocketdp3")
    for step in ("pocketdp3_pointcloud_batch", "pocketdp3_depth_to_pointcloud", "pocketdp3_unset_normalisation_stats"):
        assert ProcessorStepRegistry.get(step).__module__ == "lerobot_pocketdp3.processor_pocketdp3"


def _write_state_dataset(root: Path) -> None:
    """A tiny dataset ACT can train on (ACT needs an image or an environment state), written with LeRobot's writer."""
    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (3,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/state", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(2):
        for _ in range(12):
            ds.add_frame(
                {
                    "observation.state": rng.standard_normal(4).astype(np.float32),
                    "observation.environment_state": rng.standard_normal(3).astype(np.float32),
                    "action": rng.standard_normal(2).astype(np.float32),
                    "task": "t",
                }
            )
        ds.save_episode()
    ds.finalize()


POLICY_ARGS = {
    "act": [
        "--policy.type=act",
        "--policy.dim_model=32",
        "--policy.n_heads=2",
        "--policy.dim_feedforward=64",
        "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1",
        "--policy.n_vae_encoder_layers=1",
        "--policy.chunk_size=4",
        "--policy.n_action_steps=4",
        "--dataset.repo_id=local/state",
    ],
    "pocketdp3": ["--policy.type=pocketdp3", "--dataset.repo_id=local/synthetic"],
}


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["act", "pocketdp3"])
def test_lerobot_train_keeps_lerobots_reader_unless_it_trains_pocketdp3(tmp_path, policy):
    """A real lerobot-train run (LeRobot's entry point, plugins discovered by LeRobot) reports which reader it had:
    LeRobot's own for ACT; PocketDP3's numeric reader for PocketDP3 (on LeRobot 0.6 and 0.7 alike)."""
    data = tmp_path / "data"
    _write_state_dataset(data) if policy == "act" else write_synthetic_dataset(data, n_episodes=2, episode_len=12)
    args = [
        *POLICY_ARGS[policy],
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.root={data}",
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--save_checkpoint=false",
        "--log_freq=1",
        f"--output_dir={tmp_path / 'run'}",
    ]
    result = subprocess.run(
        [sys.executable, str(FIXTURES / "train_probe.py"), *args],
        capture_output=True,
        text=True,
        env=_clean_env(),
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    line = next(x for x in result.stdout.splitlines() if x.startswith("TRAIN_PROBE "))
    report = json.loads(line.removeprefix("TRAIN_PROBE "))
    assert report["plugin_imported"]  # LeRobot's plugin discovery imported PocketDP3 in both runs
    assert report["lerobots_own"]["LeRobotDataset.save_episode"]
    fast = policy == "pocketdp3"
    method = fast_loading.patched_method()  # get_items on LeRobot 0.7, _query_hf_dataset on 0.6
    assert report["lerobots_own"][f"DatasetReader.{method}"] is not fast
    assert report["lerobots_own"]["DatasetReader.__init__"] is not fast
    assert report["lerobots_own"]["DatasetReader._query_hf_dataset"] is (method != "_query_hf_dataset" or not fast)
    assert (report["reader"] == "lerobot_pocketdp3.fast_loading") is fast
    assert "differs from LeRobot's" not in result.stderr + result.stdout  # the fast reader's first-batch check


@pytest.mark.slow
def test_rendering_without_mujoco_gl_says_what_to_set():
    """With MUJOCO_GL unset (the plugin no longer sets it) on a machine without a display, the first reset gives one
    clear error naming MUJOCO_GL=egl."""
    pytest.importorskip("metaworld")
    code = (
        "from lerobot_pocketdp3.envs import MetaWorldPointCloudEnv, RenderingUnavailableError\n"
        "try:\n    MetaWorldPointCloudEnv(task='reach-v3').reset(seed=0)\n"
        "except RenderingUnavailableError as err:\n    print('REFUSED', err)\n"
    )
    env = {k: v for k, v in _clean_env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    refused = [x for x in result.stdout.splitlines() if x.startswith("REFUSED")]
    assert refused, (result.stdout[-2000:], result.stderr[-2000:])
    assert "MUJOCO_GL unset" in refused[0] and "set MUJOCO_GL=egl" in refused[0]
