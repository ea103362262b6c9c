"""The contract every simulated suite keeps (MetaWorld and Adroit through the same tests): observations, the one
depth -> points converter, seeded and unseeded resets in the scene stream, the rendering error, dataset features
that match the observation, pickling, and vector envs built from the suite's LeRobot config. Real MuJoCo
rendering (``MUJOCO_GL=egl``)."""

from __future__ import annotations

import copy
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD
from lerobot_pocketdp3.depth import DepthToPointCloud
from lerobot_pocketdp3.envs import (
    AdroitPointCloudEnv,
    AdroitPointCloudEnvConfig,
    MetaWorldPointCloudEnv,
    MetaWorldPointCloudEnvConfig,
    RenderingUnavailableError,
)
from lerobot_pocketdp3.envs.scenes import DEMO_STREAM, EVAL_STREAM, SCENES_PER_ROUND, scene_seed

# suite: (env class, config class, a fast task, state size, action size)
SUITES = {
    "metaworld": (MetaWorldPointCloudEnv, MetaWorldPointCloudEnvConfig, "reach-v3", 9, 4),
    "adroit": (AdroitPointCloudEnv, AdroitPointCloudEnvConfig, "pen", 24, 24),
}


@pytest.fixture(scope="module", params=sorted(SUITES))
def suite(request):
    return request.param


@pytest.fixture(scope="module")
def env(suite):
    env_class, _, task, _, _ = SUITES[suite]
    e = env_class(task, use_pixels=True, image_size=96)
    yield e
    e.close()


def test_observation_keys_shapes_and_dtypes(suite, env):
    _, _, _, state_dim, action_dim = SUITES[suite]
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pointcloud", "agent_pos", "pixels"}
    assert obs["pointcloud"].shape == (512, 3) and obs["pointcloud"].dtype == np.float32
    assert obs["agent_pos"].shape == (state_dim,) and obs["agent_pos"].dtype == np.float32
    assert obs["pixels"].shape == (96, 96, 3) and obs["pixels"].dtype == np.uint8
    assert env.observation_space.contains(obs) and env.action_space.shape == (action_dim,)
    assert info == {"is_success": False, "success_steps": 0}
    box = env.row.box
    assert np.all(obs["pointcloud"] >= np.float32(box.low)) and np.all(obs["pointcloud"] <= np.float32(box.high))
    obs, reward, terminated, truncated, info = env.step(np.zeros(action_dim, dtype=np.float32))
    assert env.observation_space.contains(obs) and isinstance(reward, float) and isinstance(info["is_success"], bool)
    assert env.render().shape == (96, 96, 3)
    with pytest.raises(ValueError, match=rf"action must have shape \({action_dim},\), got \(3,\)"):
        env.step(np.zeros(3))


def test_points_are_the_converters_of_the_rendered_depth(env):
    obs, _ = env.reset(seed=1)
    sim = env._sim
    _, depth = sim.render(rgb=False)
    assert isinstance(sim.camera.points, DepthToPointCloud)
    np.testing.assert_array_equal(obs["pointcloud"], sim.camera.points.from_metres(depth, sim.camera_pose()))


def test_seeded_reset_is_reproducible(env):
    a, _ = env.reset(seed=3)
    state_a = env.expert_observation.copy()
    env.step(np.zeros(env.action_dim))
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(state_a, env.expert_observation)  # another scene
    assert not np.array_equal(a["pointcloud"], c["pointcloud"]) or not np.array_equal(a["pixels"], c["pixels"])


def test_unseeded_reset_draws_its_scene_from_the_scene_stream(env, monkeypatch):
    seeds = []
    reset_sim = env._reset_sim
    monkeypatch.setattr(env, "_reset_sim", lambda sim, sim_seed: seeds.append(sim_seed) or reset_sim(sim, sim_seed))
    env.reset(seed=5)
    rng = copy.deepcopy(env.np_random)
    unseeded, _ = env.reset()
    scene = int(rng.integers(0, SCENES_PER_ROUND))
    assert seeds == [scene_seed(5, EVAL_STREAM), scene_seed(scene, EVAL_STREAM)]
    seeded, _ = env.reset(seed=scene)  # the same scene, asked for by its number
    np.testing.assert_array_equal(unseeded["pointcloud"], seeded["pointcloud"])


def test_rendering_unavailable_is_one_clear_error(suite, monkeypatch):
    # A machine without EGL cannot be made here: the renderer's constructor fails as mujoco's does without GL.
    import mujoco

    def no_gl(*args, **kwargs):
        raise mujoco.FatalError("gladLoadGL error")

    from lerobot_pocketdp3.envs import base

    base.close_idle_simulations()  # no kept simulator: this env builds its own
    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    env_class, _, task, _, _ = SUITES[suite]
    e = env_class(task)
    with pytest.raises(RenderingUnavailableError, match=r"MUJOCO_GL=.*gladLoadGL error.*MUJOCO_GL=egl.*libegl1"):
        e.reset(seed=0)


def _random_episode(env, seed: int, steps: int = 12) -> list[dict[str, np.ndarray]]:
    """Observations, rewards and success counts of ``steps`` seeded random actions from the scene ``seed``."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, _, _, info = env.step(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
        out.append({**obs, "reward": np.asarray(reward), "success_steps": np.asarray(info["success_steps"])})
    return out


def test_a_closed_envs_simulator_serves_the_next_env_of_its_settings_with_the_same_episodes(suite):
    """A closed env leaves its simulator to the next env of the same settings in the process (LeRobot builds a new
    batch for every evaluation): after another scene and other steps, it gives the episode a new simulator gives.
    Other settings get their own simulator; close_idle_simulations frees the kept ones (their GL contexts)."""
    from lerobot_pocketdp3.envs import base

    env_class, _, task, _, _ = SUITES[suite]
    make = lambda **kw: env_class(task, use_pixels=True, image_size=40, **kw)  # noqa: E731
    base.close_idle_simulations()
    new = make()
    expected = _random_episode(new, seed=7)
    new.close()
    base.close_idle_simulations()
    used = make()
    _random_episode(used, seed=3, steps=20)
    sim = used._sim
    used.close()
    assert used._sim is None and base._idle_simulations[used._sim_key()] == [sim]
    other_settings = make(n_points=256)
    other_settings.reset(seed=0)
    assert other_settings._sim is not sim
    kept = make()
    got = _random_episode(kept, seed=7)
    assert kept._sim is sim
    for step, (a, b) in enumerate(zip(expected, got, strict=True)):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"step {step}, {key}")
    kept.close()
    other_settings.close()
    base.close_idle_simulations()
    assert not any(base._idle_simulations.values()) and sim.camera.renderer._mjr_context is None


def test_kept_simulators_stay_in_their_process_and_within_the_limit(suite, monkeypatch):
    from lerobot_pocketdp3.envs import base

    env_class, _, task, _, _ = SUITES[suite]
    base.close_idle_simulations()
    monkeypatch.setattr(base, "MAX_IDLE_SIMULATIONS", 1)
    first, second = env_class(task, image_size=32), env_class(task, image_size=32)
    for e in (first, second):
        e.reset(seed=0)
    kept, freed = first._sim, second._sim
    first.close()
    second.close()  # beyond the limit: freed at once
    assert base._idle_simulations[first._sim_key()] == [kept] and freed.camera.renderer._mjr_context is None
    real_pid = base.os.getpid()
    monkeypatch.setattr(base.os, "getpid", lambda: real_pid + 1)  # as in a forked child
    assert base._take_idle_simulation(first._sim_key()) is None
    monkeypatch.undo()
    base.close_idle_simulations()


def test_dataset_features_match_the_observation(env):
    obs, _ = env.reset(seed=0)
    features = env.dataset_features()
    assert list(features) == [OBS_POINTCLOUD, OBS_STATE, OBS_IMAGE, ACTION]
    for key, value in ((OBS_POINTCLOUD, obs["pointcloud"]), (OBS_STATE, obs["agent_pos"]), (OBS_IMAGE, obs["pixels"])):
        assert tuple(features[key]["shape"]) == value.shape, key
    assert features[OBS_STATE]["dtype"] == features[OBS_POINTCLOUD]["dtype"] == "float32"
    assert len(features[OBS_STATE]["names"]) == obs["agent_pos"].shape[0]
    assert features[ACTION]["shape"] == env.action_space.shape == (len(features[ACTION]["names"]),)
    assert OBS_IMAGE not in env.dataset_features(include_image=False)


def test_env_is_lazy_pickles_and_demonstration_envs_use_the_demo_stream(suite):
    env_class, _, task, _, _ = SUITES[suite]
    e = env_class(task, scene_stream=DEMO_STREAM)
    assert e._sim is None  # no simulator, no GL context until the first reset
    clone = pickle.loads(pickle.dumps(e))
    assert clone.task == e.task and clone._sim is None and clone.scene_stream == DEMO_STREAM
    demo = env_class.for_demonstrations(task, n_points=256, image_size=64, episode_length=7, use_pixels=False)
    assert (demo.scene_stream, demo.n_points, demo.episode_length, demo.use_pixels) == (DEMO_STREAM, 256, 7, False)
    assert getattr(demo, "terminate_on_success", False) is False  # whole episodes


def test_vector_env_from_the_config_matches_its_features(suite):
    from lerobot.envs import make_env

    from lerobot_pocketdp3.compat import policy_observation

    _, config_class, task, state_dim, action_dim = SUITES[suite]
    cfg = config_class(task=task, episode_length=3, use_pixels=True, image_size=64)
    assert cfg.features["pointcloud"].shape == (512, 3) and cfg.features["agent_pos"].shape == (state_dim,)
    assert cfg.features["pixels"].shape == (64, 64, 3) and cfg.features[ACTION].shape == (action_dim,)
    vec = make_env(cfg, n_envs=2)[task][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        batch = policy_observation(vec, obs)
        assert batch["observation.pointcloud"].shape == (2, 512, 3)
        assert batch["observation.state"].shape == (2, state_dim)
        assert batch["observation.image"].shape == (2, 3, 64, 64)
        assert vec.call("_max_episode_steps") == (3, 3)
        assert not np.array_equal(batch["observation.pointcloud"][0], batch["observation.pointcloud"][1])
        for _ in range(3):
            _, _, terminated, truncated, info = vec.step(np.zeros((2, action_dim), dtype=np.float32))
        assert (truncated | terminated).all() and info["is_success"].shape == (2,)
    finally:
        vec.close()


def test_video_frames_render_rgb_in_the_first_envs_of_a_build_only(suite):
    """``video_build`` (pixels off, LeRobot 0.7's videos): the first ``video_envs`` envs of one build render the RGB a
    ``use_pixels`` env renders, the later ones return black frames of its shape, a new build starts over, and the
    point cloud is the same in every env as without pixels."""
    from lerobot_pocketdp3.envs import base

    env_class, _, task, _, action_dim = SUITES[suite]
    make = lambda **kw: env_class(task, image_size=48, episode_length=5, **kw)  # noqa: E731
    build = next(base._video_builds)  # a build no other test made
    first, second, third = (make(use_pixels=False, video_build=build, video_envs=2) for _ in range(3))
    next_build = make(use_pixels=False, video_build=next(base._video_builds), video_envs=2)
    rendered, plain = make(use_pixels=True), make(use_pixels=False)
    envs = (first, second, third, next_build, rendered, plain)
    try:
        for step in range(2):
            if step == 0:
                obs = [e.reset(seed=3)[0] for e in envs]
            else:
                obs = [e.step(np.full(action_dim, 0.3, dtype=np.float32))[0] for e in envs]
            for o in obs[:4]:
                assert o["pixels"].shape == (48, 48, 3) and o["pixels"].dtype == np.uint8
            assert obs[0]["pixels"].any()
            for o in (obs[0], obs[1], obs[3]):
                np.testing.assert_array_equal(o["pixels"], obs[4]["pixels"])
            assert not obs[2]["pixels"].any()
            assert "pixels" not in obs[5]
            for o in obs:
                np.testing.assert_array_equal(o["pointcloud"], obs[5]["pointcloud"])
            assert all(e.observation_space.contains(o) for e, o in zip(envs[:5], obs[:5], strict=True))
        np.testing.assert_array_equal(third.render(), rendered.render())  # render() still renders on demand
    finally:
        for e in envs:
            e.close()


def test_sim_settings_ask_for_video_frames_not_pixels(suite):
    from lerobot_pocketdp3 import compat

    if not compat.ENVS_FROM_SIM_SETTINGS:
        pytest.skip("this LeRobot builds the envs through create_envs and renders its videos with render()")
    _, config_class, task, _, _ = SUITES[suite]
    cfg = config_class(task=task, use_pixels=False)
    builds = [cfg.sim_settings()["kwargs"]["gym_kwargs"] for _ in range(2)]
    assert all(not kw["use_pixels"] for kw in builds)
    assert builds[0]["video_build"] != builds[1]["video_build"]
    assert [kw["video_envs"] for kw in builds] == [cfg.video_envs] * 2 == [10] * 2
    four = config_class(task=task, use_pixels=False, video_envs=4).sim_settings()["kwargs"]["gym_kwargs"]
    assert four["video_envs"] == 4
    assert "video_build" not in config_class(task=task, use_pixels=True).sim_settings()["kwargs"]["gym_kwargs"]


@pytest.mark.parametrize("video_envs", [0, 1])
def test_video_envs_sets_how_many_envs_of_a_build_render_rgb(suite, video_envs):
    """``video_envs`` (the config's ``--env.video_envs``) overrides VIDEO_ENVS: 1 renders the first env of a build
    and blacks out the second, 0 blacks out both."""
    from lerobot_pocketdp3.envs import base

    env_class, _, task, _, _ = SUITES[suite]
    build = next(base._video_builds)
    envs = [
        env_class(task, image_size=32, episode_length=3, use_pixels=False, video_build=build, video_envs=video_envs)
        for _ in range(2)
    ]
    try:
        rendered = [bool(e.reset(seed=1)[0]["pixels"].any()) for e in envs]
        assert rendered == [video_envs >= 1, False]
    finally:
        for e in envs:
            e.close()


def test_video_envs_must_not_be_negative(suite):
    env_class, config_class, task, _, _ = SUITES[suite]
    with pytest.raises(ValueError, match=r"video_envs must be 0 or more, got self.video_envs=-1"):
        config_class(task=task, video_envs=-1)
    with pytest.raises(ValueError, match="video_envs must be 0 or more, got -2"):
        env_class(task, use_pixels=False, video_build=0, video_envs=-2)


def test_lerobot_vector_env_records_real_frames_from_the_first_envs(suite):
    """Through LeRobot's own make_env, pixels off, ``--env.video_envs=2``: the frames LeRobot's evaluation records
    (the first envs' ``render()``) are real RGB, the rest of the batch black."""
    from lerobot.envs import make_env

    _, config_class, task, _, action_dim = SUITES[suite]
    vec = make_env(config_class(task=task, episode_length=3, use_pixels=False, image_size=48, video_envs=2), n_envs=3)[
        task
    ][0]
    try:
        vec.reset(seed=[0, 1, 2])
        vec.step(np.zeros((3, action_dim), dtype=np.float32))
        if isinstance(vec, gym.vector.SyncVectorEnv):  # LeRobot 0.6: render() renders
            frames = [e.render() for e in vec.envs]
            assert all(f.any() for f in frames)
        else:
            frames = vec.call("render")
            assert [f.shape for f in frames] == [(48, 48, 3)] * 3
            assert frames[0].any() and frames[1].any() and not frames[2].any()
    finally:
        vec.close()


def test_video_envs_cover_every_episode_lerobot_records():
    """VIDEO_ENVS is at least the number of episodes of a batch that LeRobot 0.7's lerobot-eval and lerobot-train
    record (read from their source), so no recorded video is black after a LeRobot upgrade unnoticed."""
    import inspect
    import re

    from lerobot_pocketdp3 import compat
    from lerobot_pocketdp3.envs import base

    if not compat.ENVS_FROM_SIM_SETTINGS:
        pytest.skip("this LeRobot renders its videos with render(), not from the RGB observation")
    from lerobot.scripts import lerobot_eval, lerobot_train

    counts = [int(n) for n in re.findall(r"max_episodes_rendered=(\d+)", inspect.getsource(lerobot_train))]
    counts += [int(n) for n in re.findall(r"max_episodes_rendered = .*?else (\d+)", inspect.getsource(lerobot_eval))]
    assert len(counts) >= 2, counts
    assert max(counts) <= base.VIDEO_ENVS
    train_counts = re.findall(r"max_episodes_rendered=(\d+)", inspect.getsource(lerobot_train))
    assert [int(n) for n in train_counts] == [base.TRAIN_VIDEO_ENVS]


def test_training_commands_render_rgb_only_for_the_videos_lerobot_train_records(tmp_path, monkeypatch):
    """examples/train.sh and the benchmark drivers' lerobot-train pass ``--env.video_envs`` = TRAIN_VIDEO_ENVS (what
    lerobot-train records, pinned above) when it evaluates; one that does not evaluate passes no env flag."""
    import re

    from benchmarks import success
    from lerobot_pocketdp3.envs import TRAIN_VIDEO_ENVS

    script = (Path(__file__).resolve().parents[2] / "examples" / "train.sh").read_text()
    assert re.findall(r"--env\.video_envs=(\d+)", script) == [str(TRAIN_VIDEO_ENVS)]
    commands = []
    monkeypatch.setattr(success, "_run", lambda cmd, log: commands.append(cmd))  # no lerobot-train started
    for eval_freq in (10, 0):
        success.train("tiny", "assembly-v3", tmp_path, 10, 0, 8, tmp_path / "out", tmp_path / "log", eval_freq, 4)
    with_evaluations, without = commands
    assert f"--env.video_envs={TRAIN_VIDEO_ENVS}" in with_evaluations
    assert not any(flag.startswith("--env.") for flag in without)
