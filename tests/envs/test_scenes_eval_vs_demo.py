"""The evaluation a lerobot-train run makes never starts from a demonstration's scene.

Demos come from the real collector (seeds 0-9, as `make demo` collects them). The evaluation resets come from
LeRobot's own `eval_policy_all` on envs built by LeRobot's `make_env`, with the start seed, episode count and
vector-env size lerobot-train 0.6.1 uses (`start_seed=cfg.seed`, `n_episodes=cfg.eval.n_episodes`,
`n_envs=cfg.eval.batch_size`), read from LeRobot's own config defaults, not copied here. A spy on the env's
`reset` records each initial scene: the placement vector MetaWorld drew (`_last_rand_vec`: object and goal
positions) and the first point cloud; the demos' first clouds are also read back from the dataset on disk.
Episodes are cut to 1 step (`episode_length=1`): only initial scenes matter, and a 200-step rollout of 50
episodes would take minutes. Envs are synchronous (LeRobot's default is async; the seeds it passes are the same,
but a spy cannot see into worker processes).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lerobot_pocketdp3.collect import CollectConfig, collect
from lerobot_pocketdp3.envs import metaworld as mw
from lerobot_pocketdp3.envs.metaworld import MetaWorldPointCloudEnvConfig
from lerobot_pocketdp3.envs.scenes import DEMO_STREAM, EVAL_STREAM

TASK = "button-press-topdown-v3"  # the demo's task; MetaWorld randomises the button's position
N_DEMOS = 10


def _lerobot_train_defaults():
    from lerobot.configs.train import TrainPipelineConfig

    fields = {f.name: f for f in dataclasses.fields(TrainPipelineConfig)}
    return fields["seed"].default, fields["eval"].default_factory()


def _runs():
    from lerobot.configs.default import EvalConfig

    seed, eval_cfg = _lerobot_train_defaults()
    return {
        # `lerobot-train --env.type=metaworld_pointcloud ...` with nothing else said.
        "lerobot-train defaults": (seed, eval_cfg),
        # examples/train.sh (and benchmarks/success.py): --seed=0, 20 episodes in one batch of 20 envs. Before the
        # scene streams, 10 of these 20 episodes replayed demo scenes.
        "examples/train.sh": (0, EvalConfig(n_episodes=20, batch_size=20, use_async_envs=False)),
    }


class _SceneSpy:
    """Wraps MetaWorldPointCloudEnv.reset and records every initial scene with its stream."""

    def __init__(self, monkeypatch):
        self.scenes: list[dict] = []
        original = mw.MetaWorldPointCloudEnv.reset

        def reset(env, *, seed=None, options=None):
            obs, info = original(env, seed=seed, options=options)
            self.scenes.append(
                {
                    "stream": env.scene_stream,
                    "seed": seed,
                    "placement": np.array(env._sim.env._last_rand_vec, dtype=np.float64).copy(),
                    "pointcloud": obs["pointcloud"].copy(),
                }
            )
            return obs, info

        monkeypatch.setattr(mw.MetaWorldPointCloudEnv, "reset", reset)


def _same(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=0.0, atol=atol))


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """The real collector, demos from seeds 0-9 (2-step episodes kept whatever the expert did)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    mp = pytest.MonkeyPatch()
    spy = _SceneSpy(mp)
    root = tmp_path_factory.mktemp("scenes") / "demos"
    try:
        result = collect(
            CollectConfig(
                task=TASK,
                root=root,
                repo_id="local/scenes",
                episodes=N_DEMOS,
                max_steps=2,
                min_success_steps=0,
                include_image=False,
                progress=False,
            )
        )
    finally:
        mp.undo()
    assert result.seeds == list(range(N_DEMOS))
    ds = LeRobotDataset("local/scenes", root=root)
    first = [ds[int(i)]["observation.pointcloud"].numpy() for i in ds.meta.episodes["dataset_from_index"]]
    assert len(first) == N_DEMOS and {s["stream"] for s in spy.scenes} == {DEMO_STREAM}
    # The spy saw what the collector recorded.
    for scene, cloud in zip(spy.scenes, first, strict=True):
        np.testing.assert_array_equal(scene["pointcloud"], cloud)
    return ds, spy.scenes, first


def _evaluation_scenes(ds, start_seed: int, eval_cfg, monkeypatch) -> list[dict]:
    from lerobot.configs.types import FeatureType
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    features = dataset_to_policy_features(ds.meta.features)
    cfg = PocketDP3Config(
        device="cpu",
        input_features={k: v for k, v in features.items() if v.type is not FeatureType.ACTION},
        output_features={k: v for k, v in features.items() if v.type is FeatureType.ACTION},
    )
    torch.manual_seed(0)
    policy = PocketDP3Policy(cfg).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    env_cfg = MetaWorldPointCloudEnvConfig(task=TASK, use_pixels=False, episode_length=1)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, cfg)
    spy = _SceneSpy(monkeypatch)
    envs = make_env(env_cfg, n_envs=eval_cfg.batch_size, use_async_envs=False)
    try:
        with torch.no_grad():
            info = eval_policy_all(
                envs=envs,
                policy=policy,
                env_preprocessor=env_pre,
                env_postprocessor=env_post,
                preprocessor=pre,
                postprocessor=post,
                n_episodes=eval_cfg.n_episodes,
                start_seed=start_seed,
            )
    finally:
        for group in envs.values():
            for vec in group.values():
                vec.close()
    assert info["overall"]["n_episodes"] == eval_cfg.n_episodes
    # One reset per sub-env per batch; the last batch may run more envs than episodes left (LeRobot drops those).
    n_batches = -(-eval_cfg.n_episodes // eval_cfg.batch_size)
    assert len(spy.scenes) == n_batches * eval_cfg.batch_size
    assert [s["seed"] for s in spy.scenes] == list(range(start_seed, start_seed + len(spy.scenes)))
    return spy.scenes


@pytest.mark.slow
@pytest.mark.parametrize("run", list(_runs()))
def test_no_evaluation_scene_of_a_lerobot_train_run_is_a_demo_scene(run, demos, monkeypatch):
    ds, demo_scenes, demo_clouds = demos
    start_seed, eval_cfg = _runs()[run]
    scenes = _evaluation_scenes(ds, start_seed, eval_cfg, monkeypatch)
    assert {s["stream"] for s in scenes} == {EVAL_STREAM}
    # Placements are drawn uniformly in a box of centimetres: a clash would be an exact (or 1e-9 m) match.
    for ev in scenes:
        for demo, cloud in zip(demo_scenes, demo_clouds, strict=True):
            assert not _same(ev["placement"], demo["placement"], atol=1e-9), (run, ev["seed"], demo["seed"])
            assert not _same(ev["pointcloud"], cloud, atol=1e-6), (run, ev["seed"], demo["seed"])
    # The evaluation scenes are themselves all different (50 or 20 scenes, not a few repeated).
    placements = np.stack([s["placement"] for s in scenes])
    assert len(np.unique(placements.round(9), axis=0)) == len(scenes)


@pytest.mark.slow
def test_the_comparison_would_catch_a_replayed_demo_scene(demos):
    """Control: an env that draws demo scenes reproduces each demo's placement and first cloud exactly."""
    _, demo_scenes, demo_clouds = demos
    env = mw.MetaWorldPointCloudEnv(TASK, use_pixels=False, scene_stream=DEMO_STREAM)
    try:
        for demo, cloud in zip(demo_scenes[:3], demo_clouds[:3], strict=True):
            obs, _ = env.reset(seed=demo["seed"])
            assert _same(np.asarray(env._sim.env._last_rand_vec, dtype=np.float64), demo["placement"], atol=1e-9)
            assert _same(obs["pointcloud"], cloud, atol=1e-6)
        # ...and the same seed in the evaluation stream is another scene.
        obs, _ = mw.MetaWorldPointCloudEnv.reset(env, seed=demo_scenes[0]["seed"])  # still the demo stream
        env.scene_stream = EVAL_STREAM
        obs, _ = env.reset(seed=demo_scenes[0]["seed"])
        assert not _same(obs["pointcloud"], demo_clouds[0], atol=1e-6)
    finally:
        env.close()


@pytest.mark.slow
def test_unseeded_resets_draw_evaluation_scenes():
    """`reset()` without a seed (e.g. `--seed=null`) still seeds the simulator from the evaluation stream."""
    env = mw.MetaWorldPointCloudEnv(TASK, use_pixels=False)
    try:
        env.reset(seed=0)
        seeds = []
        original = env._sim.env.seed
        env._sim.env.seed = lambda s: seeds.append(s) or original(s)
        for _ in range(4):
            env.reset()
        assert len(seeds) == 4 and all(s % 2 == 1 for s in seeds) and len(set(seeds)) == 4
    finally:
        env.close()
