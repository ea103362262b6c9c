"""The MetaWorld point-cloud env: task table, its own observations and seeding, LeRobot integration (the contract
it shares with Adroit is tests/envs/test_sim_envs.py)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_pocketdp3.envs import (
    TASKS,
    MetaWorldPointCloudEnv,
    MetaWorldPointCloudEnvConfig,
    get_task,
)

FAST_TASK = "reach-v3"


@pytest.fixture(scope="module")
def env():
    e = MetaWorldPointCloudEnv(FAST_TASK)
    yield e
    e.close()


def test_task_table_has_all_50_v3_tasks_with_real_experts():
    import metaworld.policies
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert set(TASKS) == set(ALL_V3_ENVIRONMENTS)
    for row in TASKS.values():
        assert hasattr(metaworld.policies, row.expert), row
    assert get_task("metaworld-assembly-v3").name == "assembly-v3"


def test_unknown_task_lists_close_matches():
    with pytest.raises(ValueError, match=r"unknown MetaWorld task 'asembly-v3'.*assembly-v3"):
        get_task("asembly-v3")
    with pytest.raises(ValueError, match="did you mean push-v3"):
        MetaWorldPointCloudEnvConfig(task="push-v2")
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        MetaWorldPointCloudEnv("no-such-task-v3")


def test_state_is_the_gripper_sites_and_a_wrong_action_names_the_collector(env):
    """MetaWorld's own: the state is the three gripper sites, episodes last 200 steps, and a wrong action size
    says where a fitting dataset comes from (the shared observation contract is tests/envs/test_sim_envs.py)."""
    obs, _ = env.reset(seed=0)
    assert np.linalg.norm(obs["agent_pos"][3:6] - obs["agent_pos"][6:9]) < 0.15  # the two fingers
    np.testing.assert_array_equal(
        obs["agent_pos"], np.concatenate([env._sim.env.data.site_xpos[i] for i in env._sim.site_ids]).astype(np.float32)
    )
    assert env._max_episode_steps == 200
    with pytest.raises(ValueError, match=r"action must have shape \(4,\), got \(3,\).*lerobot-pocketdp3-collect"):
        env.step(np.zeros(3))


def test_seed_moves_objects_in_the_point_cloud():
    e = MetaWorldPointCloudEnv("assembly-v3", use_pixels=False)  # only the peg is randomised
    try:
        a, _ = e.reset(seed=0)
        b, _ = e.reset(seed=1)
        assert "pixels" not in a
        assert not np.array_equal(a["pointcloud"], b["pointcloud"])
    finally:
        e.close()


def test_episode_is_truncated_at_episode_length():
    e = MetaWorldPointCloudEnv(FAST_TASK, episode_length=3, use_pixels=False)
    try:
        e.reset(seed=0)
        flags = [e.step(np.zeros(4))[3] for _ in range(3)]
        assert flags == [False, False, True]
        with pytest.raises(RuntimeError, match="call reset"):
            e.step(np.zeros(4))
    finally:
        e.close()


def test_env_config_registered_and_maps_features():
    from lerobot.configs import FeatureType
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.utils import env_to_policy_features

    assert EnvConfig.get_choice_class("metaworld_pointcloud") is MetaWorldPointCloudEnvConfig
    cfg = MetaWorldPointCloudEnvConfig(task="assembly-v3")
    assert cfg.type == "metaworld_pointcloud" and cfg.fps == 80
    feats = env_to_policy_features(cfg)
    assert feats["observation.pointcloud"].shape == (512, 3)
    assert feats["observation.state"].shape == (9,)
    assert feats["observation.image"].type is FeatureType.VISUAL
    assert feats["observation.image"].shape == (3, 128, 128)
    assert feats["action"].type is FeatureType.ACTION and feats["action"].shape == (4,)


@pytest.mark.slow
def test_async_vector_env_with_forkserver():
    from lerobot.envs import make_env

    from lerobot_pocketdp3.compat import policy_observation

    cfg = MetaWorldPointCloudEnvConfig(task=FAST_TASK, episode_length=5, use_pixels=False)
    vec = make_env(cfg, n_envs=2, use_async_envs=True)[FAST_TASK][0]
    try:
        obs, _ = vec.reset(seed=[7, 7])
        points = policy_observation(vec, obs)["observation.pointcloud"]
        assert points.shape == (2, 512, 3)
        np.testing.assert_array_equal(points[0], points[1])
    finally:
        vec.close()
