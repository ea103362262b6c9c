"""The MetaWorld point-cloud env: task table, observations, seeding, LeRobot integration."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from lerobot_pocketdp3.envs import (
    TASKS,
    MetaWorldPointCloudEnv,
    MetaWorldPointCloudEnvConfig,
    RenderingUnavailableError,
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


def test_env_is_lazy_and_pickles():
    e = MetaWorldPointCloudEnv("assembly-v3")
    assert e._sim is None  # no simulator, no GL context until the first reset
    clone = pickle.loads(pickle.dumps(e))
    assert clone.task == "assembly-v3" and clone._sim is None


def test_observation_shapes_and_dtypes(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pointcloud", "agent_pos", "pixels"}
    assert obs["pointcloud"].shape == (512, 3) and obs["pointcloud"].dtype == np.float32
    assert obs["agent_pos"].shape == (9,) and obs["agent_pos"].dtype == np.float32
    assert obs["pixels"].shape == (128, 128, 3) and obs["pixels"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    assert info["is_success"] is False
    # The cloud lies in the task's crop box and the state is the three gripper sites.
    box = env.row.box
    assert np.all(obs["pointcloud"] >= np.float32(box.low)) and np.all(obs["pointcloud"] <= np.float32(box.high))
    assert np.linalg.norm(obs["agent_pos"][3:6] - obs["agent_pos"][6:9]) < 0.15  # the two fingers
    obs, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and isinstance(info["is_success"], bool)
    assert not truncated and env._max_episode_steps == 200
    assert env.render().shape == (128, 128, 3)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\), got \(3,\)"):
        env.step(np.zeros(3))


def test_seed_controls_the_scene(env):
    a, _ = env.reset(seed=3)
    goal_a = env.expert_observation[-3:].copy()
    b, _ = env.reset(seed=3)
    goal_b = env.expert_observation[-3:].copy()
    c, _ = env.reset(seed=4)
    goal_c = env.expert_observation[-3:].copy()
    np.testing.assert_array_equal(a["pointcloud"], b["pointcloud"])
    np.testing.assert_array_equal(a["pixels"], b["pixels"])
    np.testing.assert_array_equal(goal_a, goal_b)
    assert not np.allclose(goal_a, goal_c)  # reach-v3 randomises the goal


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


def test_rendering_failure_is_one_clear_error(monkeypatch):
    import mujoco

    def broken(*args, **kwargs):
        raise RuntimeError("gladLoadGL error")

    monkeypatch.setattr(mujoco, "Renderer", broken)
    e = MetaWorldPointCloudEnv(FAST_TASK)
    with pytest.raises(RenderingUnavailableError, match=r"MUJOCO_GL='egl'.*libegl1"):
        e.reset(seed=0)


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


def test_vector_env_gives_lerobot_batched_keys():
    from lerobot.envs import make_env

    from lerobot_pocketdp3.compat import policy_observation

    cfg = MetaWorldPointCloudEnvConfig(task=FAST_TASK, episode_length=5)
    envs = make_env(cfg, n_envs=2, use_async_envs=False)
    vec = envs[FAST_TASK][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        batch = policy_observation(vec, obs)
        assert batch["observation.pointcloud"].shape == (2, 512, 3)
        assert batch["observation.state"].shape == (2, 9)
        assert batch["observation.image"].shape == (2, 3, 128, 128)
        assert batch["observation.image"].max() <= 1.0
        assert vec.call("_max_episode_steps") == (5, 5)
        obs, _, _, _, info = vec.step(np.zeros((2, 4), dtype=np.float32))
        assert info["is_success"].shape == (2,)
    finally:
        vec.close()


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
