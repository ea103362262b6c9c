"""Bad data and files get one clear error each: what is wrong and what to do."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fixtures.configs import make_batch, make_config
from fixtures.synthetic import synthetic_features
from lerobot_pocketdp3.envs import MetaWorldPointCloudEnv, MetaWorldPointCloudEnvConfig
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy


def test_dataset_without_a_point_cloud_says_how_to_make_one(tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy

    features = synthetic_features()
    del features["observation.pointcloud"]
    ds = LeRobotDataset.create(
        repo_id="local/nopc", fps=10, features=features, root=tmp_path / "nopc", use_videos=False
    )
    for _ in range(3):
        ds.add_frame({"observation.state": np.zeros(9, np.float32), "action": np.zeros(4, np.float32), "task": "t"})
    ds.save_episode()
    ds.finalize()
    cfg = PreTrainedConfig.get_choice_class("pocketdp3")(device="cpu")
    with pytest.raises(
        ValueError,
        match=r"needs a point-cloud input feature `observation.pointcloud`.*got input "
        r"features \['observation.state'\].*lerobot-pocketdp3-collect.*"
        r"depth_to_world_points",
    ):
        make_policy(cfg, ds_meta=LeRobotDataset("local/nopc", root=tmp_path / "nopc").meta)  # as lerobot-train


def test_point_clouds_of_mixed_sizes(tmp_path):
    # Recording: LeRobot refuses a frame whose cloud has another size than the dataset's feature.
    ds = LeRobotDataset.create(
        repo_id="local/mixed", fps=10, features=synthetic_features(64), root=tmp_path / "mixed", use_videos=False
    )
    frame = {
        "observation.pointcloud": np.zeros((32, 3), np.float32),
        "observation.state": np.zeros(9, np.float32),
        "action": np.zeros(4, np.float32),
        "task": "t",
    }
    with pytest.raises(
        ValueError,
        match=r"'observation.pointcloud' of shape '\(32, 3\)' does not have the "
        r"expected shape '\(64, 3\)'",
    ):
        ds.add_frame(frame)
    # Training and inference: a policy configured for 64 points refuses clouds of 32, before any computation.
    policy = PocketDP3Policy(make_config(n_points=64))
    batch = make_batch(policy.config)
    batch["observation.pointcloud"] = batch["observation.pointcloud"][:, :, :32]
    message = r"has 32 points per cloud but this policy was configured for 64.*sample_fixed_size"
    with pytest.raises(ValueError, match=message):
        policy.forward(batch)
    with pytest.raises(ValueError, match=message):
        policy.eval().select_action(
            {"observation.pointcloud": torch.zeros(1, 32, 3), "observation.state": torch.zeros(1, 9)}
        )


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_truncated_or_corrupted_weights(tmp_path, damage):
    PocketDP3Policy(make_config()).save_pretrained(tmp_path / "ckpt")
    weights = tmp_path / "ckpt" / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(
        {"truncated": data[: len(data) // 2], "garbage": b"\x07" * 64 + data[64:], "empty": b""}[damage]
    )
    with pytest.raises(
        ValueError,
        match=r"model.safetensors cannot be read .*truncated or corrupted.*copy or "
        r"download it again",
    ):
        PocketDP3Policy.from_pretrained(tmp_path / "ckpt")


def test_checkpoint_of_another_policy_type(tmp_path):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    DiffusionConfig(device="cpu").save_pretrained(tmp_path / "diffusion")
    with pytest.raises(
        TypeError,
        match=r"needs a PocketDP3Config, got DiffusionConfig \(policy type 'diffusion'\)"
        r".*get_policy_class\('diffusion'\)",
    ):
        PocketDP3Policy.from_pretrained(tmp_path / "diffusion")


def test_unknown_env_task_lists_the_known_ones():
    with pytest.raises(
        ValueError,
        match=r"unknown MetaWorld task 'stack-the-cubes' \(50 v3 tasks known\); "
        r".*known tasks: assembly-v3, basketball-v3, .*window-open-v3",
    ):
        MetaWorldPointCloudEnvConfig(task="stack-the-cubes")
    with pytest.raises(ValueError, match=r"did you mean assembly-v3"):
        MetaWorldPointCloudEnvConfig(task="assembly-v2")


@pytest.mark.slow  # renders a MetaWorld scene
def test_dataset_with_another_action_dimension_than_the_env(tmp_path):
    # A policy trained on 3-d actions: its checkpoint refuses an env config's 4-d actions (lerobot-eval) ...
    PocketDP3Policy(make_config(action_dim=3)).save_pretrained(tmp_path / "ckpt3")
    with pytest.raises(
        ValueError,
        match=r"acts in 3 dimensions but the config \(from the env or dataset\) in 4.*"
        r"evaluate on the env the data came from",
    ):
        PocketDP3Policy.from_pretrained(tmp_path / "ckpt3", config=make_config(action_dim=4))
    # ... and the env refuses its actions (evaluation during lerobot-train).
    env = MetaWorldPointCloudEnv("reach-v3", use_pixels=False)
    try:
        env.reset(seed=0)
        with pytest.raises(
            ValueError,
            match=r"reach-v3: action must have shape \(4,\), got \(3,\).*dataset whose "
            r"action dimension is not 4.*lerobot-pocketdp3-collect",
        ):
            env.step(np.zeros(3, np.float32))
    finally:
        env.close()


def test_nan_in_a_training_batch_is_caught_on_the_first_batch():
    """The NaN check still runs on the first training batches (not on every step: see test_reliability_sync)."""
    policy = PocketDP3Policy(make_config())
    batch = make_batch(policy.config)
    batch["action"][0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"`action` contains 1 NaN or inf.*clean or drop those frames"):
        policy.forward(batch)


@pytest.mark.parametrize("env_type", ["metaworld_pointcloud", "adroit_pointcloud"])
def test_zero_envs_is_one_error(env_type):
    """`vector_envs(0)` of either suite: the one check in `envs.vector.make_vector_envs`, before any env is built."""
    from lerobot.envs.configs import EnvConfig

    cfg = EnvConfig.get_choice_class(env_type)()
    with pytest.raises(ValueError, match="n_envs must be at least 1, got 0"):
        cfg.vector_envs(0)
