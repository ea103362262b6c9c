"""Scene streams (envs/scenes.py): demo and evaluation seeds map to disjoint simulator seeds."""

import numpy as np
import pytest

from lerobot_pocketdp3.envs.scenes import DEMO_STREAM, EVAL_STREAM, SCENE_STREAMS, scene_seed, simulator_seed


def test_streams_are_disjoint_and_each_is_one_to_one():
    seeds = range(5000)
    demo = {scene_seed(s, DEMO_STREAM) for s in seeds}
    ev = {scene_seed(s, EVAL_STREAM) for s in seeds}
    assert len(demo) == len(ev) == len(seeds)  # no two seeds of a stream share a scene
    assert demo.isdisjoint(ev)
    assert all(x % 2 == 0 for x in demo) and all(x % 2 == 1 for x in ev)
    # The same user seed in both streams gives two different scenes (the case the issue found: 0-9 vs 0-19).
    assert all(scene_seed(s, DEMO_STREAM) != scene_seed(s, EVAL_STREAM) for s in range(20))


@pytest.mark.parametrize("seed", [0, 1, 7, 1000, 2**31 - 1, 2**40])
def test_scene_seed_values(seed):
    assert scene_seed(seed, "demo") == 2 * seed
    assert scene_seed(seed, "eval") == 2 * seed + 1
    assert scene_seed(np.int64(min(seed, 2**62)), "eval") == 2 * min(seed, 2**62) + 1  # numpy ints (vector envs)


def test_scene_seed_rejects_bad_input():
    with pytest.raises(ValueError, match=r"scene stream must be one of \('demo', 'eval'\), got 'train'"):
        scene_seed(0, "train")
    with pytest.raises(ValueError, match="reset seeds must be >= 0, got -1"):
        scene_seed(-1, EVAL_STREAM)
    assert SCENE_STREAMS == ("demo", "eval")


@pytest.mark.parametrize("stream", SCENE_STREAMS)
def test_unseeded_resets_stay_in_their_stream(stream):
    rng = np.random.default_rng(123)
    drawn = [simulator_seed(None, stream, rng) for _ in range(200)]
    parity = 0 if stream == DEMO_STREAM else 1
    assert all(x % 2 == parity for x in drawn)
    assert len(set(drawn)) == len(drawn)  # fresh scenes, not one repeated
    # Reproducible from the generator's seed; a given seed ignores the generator.
    again = np.random.default_rng(123)
    assert [simulator_seed(None, stream, again) for _ in range(200)] == drawn
    assert simulator_seed(5, stream, rng) == scene_seed(5, stream)


def test_an_env_config_cannot_ask_for_the_demo_stream():
    """Every env LeRobot builds (lerobot-train, lerobot-eval) draws evaluation scenes: the config has no stream."""
    import dataclasses

    from lerobot_pocketdp3.envs import MetaWorldPointCloudEnvConfig
    from lerobot_pocketdp3.envs.metaworld import MetaWorldPointCloudEnvFactory

    cfg = MetaWorldPointCloudEnvConfig(task="reach-v3")
    assert "scene_stream" not in {f.name for f in dataclasses.fields(cfg)} and "scene_stream" not in cfg.gym_kwargs
    env = MetaWorldPointCloudEnvFactory("reach-v3", tuple(sorted(cfg.gym_kwargs.items())))()
    assert env.unwrapped.scene_stream == EVAL_STREAM
