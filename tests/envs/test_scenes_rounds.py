"""Every evaluation of a lerobot-train run meets fresh scenes, the same ones again for the same seed.

The training test runs the real lerobot-train (LeRobot's own entry point, in a subprocess) on a tiny synthetic
point-cloud dataset with two evaluations on the MetaWorld point-cloud env. The only addition is a recorder: the
subprocess wraps the env's ``reset`` to write each initial scene (the seed LeRobot passed, the env's evaluation
round and the placement MetaWorld drew, ``_last_rand_vec``: object and goal positions) to a file, then calls
lerobot-train's ``main``. Envs are synchronous there so the recorder sees every reset; the async test below
shows the round reaching forkserver workers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fixtures.synthetic import write_synthetic_dataset
from lerobot_pocketdp3.compat import policy_observation, tracker_flags
from lerobot_pocketdp3.envs.metaworld import MetaWorldPointCloudEnvConfig

TASK = "reach-v3"  # MetaWorld randomises the goal (and the puck) per scene
N_EPISODES = 3

_RECORDER = """
import json, os, sys
import numpy as np
from lerobot_pocketdp3.envs import metaworld as mw

original = mw.MetaWorldPointCloudEnv.reset

def reset(env, *, seed=None, options=None):
    out = original(env, seed=seed, options=options)
    if seed is not None:  # the seeded first reset of an episode, not a frozen sub-env's autoreset
        with open(os.environ["SCENE_LOG"], "a") as f:
            f.write(json.dumps({"seed": int(seed), "round": env.scene_round,
                                "placement": np.asarray(env._sim.env._last_rand_vec).tolist()}) + "\\n")
    return out

mw.MetaWorldPointCloudEnv.reset = reset
from lerobot.scripts.lerobot_train import main
sys.argv = ["lerobot-train", *sys.argv[1:]]
main()
"""


def _train(data: Path, out: Path, scene_log: Path, seed: int) -> list[list[dict]]:
    cmd = [
        sys.executable,
        "-c",
        _RECORDER,
        "--policy.type=pocketdp3",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--dataset.repo_id=local/synthetic",
        f"--dataset.root={data}",
        "--steps=4",
        "--batch_size=4",
        "--save_freq=4",
        "--log_freq=2",
        "--num_workers=0",
        *tracker_flags(),
        f"--output_dir={out}",
        f"--seed={seed}",
        "--env.type=metaworld_pointcloud",
        f"--env.task={TASK}",
        "--env.episode_length=1",
        "--env_eval_freq=2",
        f"--eval.n_episodes={N_EPISODES}",
        f"--eval.batch_size={N_EPISODES}",
        "--eval.use_async_envs=false",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "SCENE_LOG": str(scene_log)}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr[-4000:]
    assert result.stderr.count("Eval policy at step") == 2, result.stderr[-3000:]
    rows = [json.loads(line) for line in scene_log.read_text().splitlines()]
    evaluations: dict[int, list[dict]] = {}
    for row in rows:
        evaluations.setdefault(row["round"], []).append(row)
    return [evaluations[r] for r in sorted(evaluations)]


@pytest.mark.slow
def test_each_training_evaluation_meets_fresh_scenes_reproducibly(tmp_path):
    data = tmp_path / "data"
    write_synthetic_dataset(data, n_points=512, n_episodes=2, episode_len=12)
    first = _train(data, tmp_path / "run1", tmp_path / "scenes1.jsonl", seed=7)
    assert [len(e) for e in first] == [N_EPISODES, N_EPISODES] and [e[0]["round"] for e in first] == [0, 1]
    # LeRobot seeds every evaluation alike (start_seed = --seed) ...
    assert [r["seed"] for r in first[0]] == [r["seed"] for r in first[1]] == list(range(7, 7 + N_EPISODES))
    # ... but no scene of the second evaluation is one of the first's.
    placements = [[np.array(r["placement"]) for r in e] for e in first]
    for a in placements[1]:
        assert all(not np.allclose(a, b, atol=1e-6) for b in placements[0])
    # A second run with the same seed meets the same scenes, evaluation by evaluation.
    second = _train(data, tmp_path / "run2", tmp_path / "scenes2.jsonl", seed=7)
    assert second == first


def _first_scenes(cfg: MetaWorldPointCloudEnvConfig, use_async_envs: bool) -> tuple[np.ndarray, np.ndarray]:
    """(states, point clouds) of the first observations of N_EPISODES envs built from `cfg` by LeRobot's make_env."""
    from lerobot.envs import make_env

    vec = make_env(cfg, n_envs=N_EPISODES, use_async_envs=use_async_envs)[TASK][0]
    try:
        obs, _ = vec.reset(seed=list(range(N_EPISODES)))
        batch = policy_observation(vec, obs)
        return batch["observation.state"].numpy(), batch["observation.pointcloud"].numpy()
    finally:
        vec.close()


@pytest.mark.slow
def test_the_round_reaches_async_workers_and_a_fresh_config_starts_again():
    cfg = MetaWorldPointCloudEnvConfig(task=TASK, episode_length=1, use_pixels=False)
    first = _first_scenes(cfg, use_async_envs=True)
    second = _first_scenes(cfg, use_async_envs=True)
    assert not any(np.allclose(first[1][i], second[1][j]) for i in range(N_EPISODES) for j in range(N_EPISODES))
    again = _first_scenes(MetaWorldPointCloudEnvConfig(task=TASK, episode_length=1, use_pixels=False), False)
    np.testing.assert_array_equal(again[1], first[1])  # sync or async, round 0 is round 0
