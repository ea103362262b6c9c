"""Scene streams (envs/scenes.py): demo and evaluation seeds map to disjoint simulator seeds."""

import numpy as np
import pytest

from lerobot_pocketdp3.envs.scenes import (
    DEMO_STREAM,
    EVAL_STREAM,
    SCENE_STREAMS,
    next_evaluation_round,
    scene_seed,
    simulator_seed,
)


def test_streams_are_disjoint_and_each_is_one_to_one():
    seeds = range(5000)
    demo = {scene_seed(s, DEMO_STREAM) for s in seeds}
    ev = {scene_seed(s, EVAL_STREAM) for s in seeds}
    assert len(demo) == len(ev) == len(seeds)  # no two seeds of a stream share a scene
    assert demo.isdisjoint(ev)
    assert all(x % 2 == 0 for x in demo) and all(x % 2 == 1 for x in ev)
    # The same user seed in both streams gives two different scenes (the case the issue found: 0-9 vs 0-19).
    assert all(scene_seed(s, DEMO_STREAM) != scene_seed(s, EVAL_STREAM) for s in range(20))


@pytest.mark.parametrize("seed", [0, 1, 7, 1000, 2**31 - 1])
def test_scene_seed_values(seed):
    assert scene_seed(seed, "demo") == 2 * seed
    assert scene_seed(seed, "eval") == 2 * seed + 1 == scene_seed(seed, "eval", 0)
    assert scene_seed(np.int64(seed), "eval") == 2 * seed + 1  # numpy ints (vector envs)
    assert scene_seed(seed, "eval", 3) == 2 * (3 * 2**31 + seed) + 1


def test_rounds_never_share_a_scene_with_each_other_or_the_demos():
    seeds = list(range(50)) + [2**31 - 1]
    per_round = [{scene_seed(s, EVAL_STREAM, r) for s in seeds} for r in range(4)]
    demo = {scene_seed(s, DEMO_STREAM) for s in seeds}
    everything = set().union(*per_round, demo)
    assert len(everything) == len(seeds) * 5  # one to one over (stream, round, seed)


def test_scene_seed_rejects_bad_input():
    with pytest.raises(ValueError, match=r"scene stream must be one of \('demo', 'eval'\), got 'train'"):
        scene_seed(0, "train")
    with pytest.raises(ValueError, match=r"reset seeds must be in \[0, 2\*\*31\), got -1"):
        scene_seed(-1, EVAL_STREAM)
    with pytest.raises(ValueError, match=r"reset seeds must be in \[0, 2\*\*31\), got 2147483648"):
        scene_seed(2**31, EVAL_STREAM)
    with pytest.raises(ValueError, match="scene_round must be an integer >= 0, got -1"):
        scene_seed(0, EVAL_STREAM, -1)
    with pytest.raises(ValueError, match="only the 'eval' stream has evaluation rounds"):
        scene_seed(0, DEMO_STREAM, 1)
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
    if stream == EVAL_STREAM:  # an unseeded reset of round 2 lands in round 2's scenes
        drawn2 = [simulator_seed(None, stream, np.random.default_rng(123), 2)]
        assert (drawn2[0] - 1) // 2 // 2**31 == 2


def test_each_build_of_a_config_takes_the_next_round():
    from lerobot_pocketdp3.envs import MetaWorldPointCloudEnvConfig

    first, second = MetaWorldPointCloudEnvConfig(task="reach-v3"), MetaWorldPointCloudEnvConfig(task="reach-v3")
    assert [next_evaluation_round(first) for _ in range(3)] == [0, 1, 2]
    assert next_evaluation_round(second) == 0  # counted per config object
    assert "_pocketdp3_evaluation_rounds" not in str(first)  # not a field: never serialized or printed


def test_an_env_config_cannot_ask_for_the_demo_stream():
    """Every env LeRobot builds (lerobot-train, lerobot-eval) draws evaluation scenes: the config has no stream."""
    import dataclasses

    from lerobot_pocketdp3.envs import MetaWorldPointCloudEnvConfig
    from lerobot_pocketdp3.envs.metaworld import MetaWorldPointCloudEnvFactory

    cfg = MetaWorldPointCloudEnvConfig(task="reach-v3")
    assert "scene_stream" not in {f.name for f in dataclasses.fields(cfg)} and "scene_stream" not in cfg.gym_kwargs
    env = MetaWorldPointCloudEnvFactory("reach-v3", tuple(sorted(cfg.gym_kwargs.items())))()
    assert env.unwrapped.scene_stream == EVAL_STREAM
