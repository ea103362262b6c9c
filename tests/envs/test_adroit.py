"""The Adroit point-cloud env: task table, observations per task, door placement, errors, LeRobot config (the
contract it shares with MetaWorld is tests/envs/test_sim_envs.py)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_pocketdp3.envs import AdroitPointCloudEnv, AdroitPointCloudEnvConfig
from lerobot_pocketdp3.envs import adroit as adroit_mod
from lerobot_pocketdp3.envs.adroit_tasks import TASKS, get_task

# DP3's shapes (config/task/adroit_*.yaml) and the episode lengths mj_envs' time limits give at action repeat 2.
SHAPES = {"door": (28, 100), "hammer": (26, 100), "pen": (24, 50)}


def test_task_table_matches_dp3_and_the_simulator():
    assert set(TASKS) == set(SHAPES)
    for name, (action_dim, length) in SHAPES.items():
        row = get_task(name)
        assert (row.action_dim, row.episode_length, row.action_repeat, row.state_dim) == (action_dim, length, 2, 24)
    assert get_task("adroit-door") is get_task("door") is get_task("AdroitHandDoor-v1")
    # Door and hammer: DP3's top camera, added to the model; pen: vil_camera moved to mj_envs' pose.
    assert get_task("door").camera.name == get_task("hammer").camera.name == "top"
    assert get_task("pen").camera.name == "vil_camera" and get_task("pen").camera.position == (0.0, -0.8, 0.8)


@pytest.mark.parametrize("bad", ["relocate-x", "adroit-dor", "drawer"])
def test_unknown_task_lists_the_known_ones(bad):
    with pytest.raises(ValueError, match=r"unknown Adroit task .*known tasks: door, hammer, pen"):
        get_task(bad)
    with pytest.raises(ValueError, match="known tasks: door, hammer, pen"):
        AdroitPointCloudEnvConfig(task=bad)
    with pytest.raises(ValueError, match="known tasks: door, hammer, pen"):
        AdroitPointCloudEnv(bad)


def test_close_match_is_suggested():
    with pytest.raises(ValueError, match="did you mean door"):
        get_task("adroit-dor")


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(SHAPES))
def test_observations_per_task(task):
    action_dim, length = SHAPES[task]
    env = AdroitPointCloudEnv(task, use_pixels=True, image_size=64)
    try:
        obs, info = env.reset(seed=0)
        assert set(obs) == {"pointcloud", "agent_pos", "pixels"}
        assert obs["pointcloud"].shape == (512, 3) and obs["pointcloud"].dtype == np.float32
        assert obs["agent_pos"].shape == (24,) and obs["agent_pos"].dtype == np.float32
        assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
        assert env.observation_space.contains(obs) and env.action_space.shape == (action_dim,)
        assert info == {"is_success": False, "success_steps": 0}
        box = env.row.box
        assert np.all(obs["pointcloud"] >= np.float32(box.low)) and np.all(obs["pointcloud"] <= np.float32(box.high))
        # The state is DP3's slice of qpos.
        start, stop = env.row.qpos_slice
        np.testing.assert_array_equal(obs["agent_pos"], env._sim.env.data.qpos[start:stop].astype(np.float32))
        obs, reward, terminated, truncated, info = env.step(np.zeros(action_dim, dtype=np.float32))
        assert env.observation_space.contains(obs) and isinstance(reward, float)
        assert (terminated, truncated, info["is_success"]) == (False, False, False)
        assert env._max_episode_steps == length
        with pytest.raises(ValueError, match=rf"action must have shape \({action_dim},\), got \(3,\)"):
            env.step(np.zeros(3))
    finally:
        env.close()


@pytest.mark.slow
def test_seed_places_the_door_and_streams_differ():
    env = AdroitPointCloudEnv("door")
    demo = AdroitPointCloudEnv("door", scene_stream="demo")
    try:
        a, _ = env.reset(seed=3)
        door_a = env._sim.env.model.body_pos[env._sim.env.door_body_id].copy()
        env.reset(seed=4)
        door_c = env._sim.env.model.body_pos[env._sim.env.door_body_id].copy()
        assert not np.allclose(door_a, door_c)
        # The demo stream's scene 3 is another scene than the eval stream's scene 3 (2*3 vs 2*3+1).
        d, _ = demo.reset(seed=3)
        door_d = demo._sim.env.model.body_pos[demo._sim.env.door_body_id].copy()
        assert not np.allclose(door_a, door_d)
        # ... and the door placement moves the points: the cloud sees the door where the model put it.
        assert not np.array_equal(a["pointcloud"], d["pointcloud"])
    finally:
        env.close()
        demo.close()


@pytest.mark.slow
def test_expert_succeeds_on_a_seeded_episode_and_success_is_scored_at_the_end():
    env = AdroitPointCloudEnv("door")
    try:
        env.reset(seed=0)
        expert = env.make_expert()
        infos = []
        for _ in range(env.episode_length):
            _, _, terminated, truncated, info = env.step(expert.get_action(env.expert_observation))
            infos.append(info)
            assert not terminated
        assert truncated and info["is_success"] is True
        assert info["success_steps"] >= get_task("door").min_goal_steps
        # DP3's rule: success only at the final step, even though the goal held earlier.
        assert not any(i["is_success"] for i in infos[:-1]) and any(i["goal_achieved"] for i in infos[:-1])
        with pytest.raises(RuntimeError, match="call reset"):
            env.step(np.zeros(28))
    finally:
        env.close()


def test_missing_gymnasium_robotics_names_the_extra(monkeypatch):
    # gymnasium-robotics is installed here; the check is made to see it missing.
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "gymnasium_robotics" else real(name, *a)
    )
    with pytest.raises(ImportError, match=r"pip install 'lerobot_policy_pocketdp3\[adroit\]'"):
        AdroitPointCloudEnvConfig(task="door")
    with pytest.raises(ImportError, match="adroit extra"):
        AdroitPointCloudEnv("door")
    with pytest.raises(ImportError) as err:
        adroit_mod.require_gymnasium_robotics()
    assert adroit_mod.ADROIT_EXTRA_HINT in str(err.value)


def test_lerobot_config_features_follow_the_task():
    from lerobot.envs.configs import EnvConfig

    assert EnvConfig.get_choice_class("adroit_pointcloud") is AdroitPointCloudEnvConfig
    cfg = AdroitPointCloudEnvConfig(task="adroit-hammer")
    assert cfg.tasks == ["hammer"] and cfg.task == "hammer" and cfg.features["action"].shape == (26,)
    assert cfg.features["pointcloud"].shape == (512, 3) and cfg.features["agent_pos"].shape == (24,)
    assert "pixels" not in cfg.features and cfg.gym_kwargs["episode_length"] is None
    assert AdroitPointCloudEnvConfig(task="pen", use_pixels=True, image_size=64).features["pixels"].shape == (64, 64, 3)
    with pytest.raises(ValueError, match=r"mixes action sizes \[26, 28\]"):
        AdroitPointCloudEnvConfig(task="door,hammer")
    with pytest.raises(ValueError, match="episode_length must be >= 0"):
        AdroitPointCloudEnvConfig(task="door", episode_length=-1)
