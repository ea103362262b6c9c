"""lerobot-pocketdp3-report and the demo summary say which scenes each number was measured on."""

import json

import pytest

from lerobot_pocketdp3 import metrics

# The head of a lerobot-train log (its pretty-printed config), then one evaluation.
LOG = """\
INFO 2026-12-15 01:27:12 ot_train.py:272 {{'batch_size': 64,
 'dataset': {{'repo_id': 'local/mw-button-press-topdown-v3',
             'root': 'outputs/demo/data/button-press-topdown-v3'}},
 'env': {{'disable_env_checker': True,
         'episode_length': 200,
         'features': {{'action': {{'shape': (4,),
                                 'type': <FeatureType.ACTION: 'ACTION'>}}}},
         'task': 'button-press-topdown-v3',
         'type': '{env}',
         'use_pixels': False}},
 'eval': {{'batch_size': 20, 'n_episodes': 20, 'use_async_envs': False}},
 'seed': {seed},
 'steps': 1500}}
INFO 2026-12-15 01:27:20 ot_train.py:597 Start offline training on a fixed dataset, with effective batch size: 64
INFO 2026-12-15 01:30:00 ot_train.py:718 Eval policy at step 750
INFO 2026-12-15 01:30:40 ot_train.py:736 Suite overall aggregated: {{'avg_sum_reward': 1.0, 'pc_success': 90.0, \
'n_episodes': 20, 'eval_s': 40.0}}
"""


FRESH = "fresh scenes at every evaluation (round k at the k-th)"


@pytest.mark.parametrize(
    "env,seed,expected",
    [
        ("metaworld_pointcloud", "0", "20 evaluation-stream episodes, seeds 0-19, " + FRESH),
        ("metaworld_pointcloud", "1000", "20 evaluation-stream episodes, seeds 1000-1019, " + FRESH),
        ("metaworld_pointcloud", "None", "20 evaluation-stream episodes, unseeded, " + FRESH),
        # LeRobot's own MetaWorld env passes seeds straight to the simulator: no guarantee, and the report says so.
        ("metaworld", "0", "20 episodes of metaworld, seeds 0-19 (no scene streams: they may replay demo scenes)"),
    ],
)
def test_training_evaluations_name_their_scenes(tmp_path, env, seed, expected):
    log = tmp_path / "train.log"
    log.write_text(LOG.format(env=env, seed=seed))
    scenes = metrics.training_eval_scenes(log, 20)
    assert scenes.env_type == env and scenes.start_seed == (None if seed == "None" else int(seed))
    assert metrics.describe_scenes(scenes) == expected


def test_report_cli_prints_the_scenes_of_every_number(tmp_path, capsys):
    log = tmp_path / "train.log"
    log.write_text(LOG.format(env="metaworld_pointcloud", seed=0))
    eval_info = tmp_path / "eval_info.json"
    eval_info.write_text(json.dumps({"overall": {"pc_success": 95.0, "n_episodes": 20}}))
    metrics.main([str(log), "--final-eval", str(eval_info), "--final-seed", "1000", "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert f"scenes of each evaluation during training: 20 evaluation-stream episodes, seeds 0-19, {FRESH}" in out
    assert "final (lerobot-eval): 95.0% of 20 episodes (20 evaluation-stream episodes, seeds 1000-1019, round 0)" in out
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["final_scenes"]["start_seed"] == 1000 and saved["training_eval_scenes"]["start_seed"] == 0
    metrics.main([str(log), "--final-eval", str(eval_info)])
    assert "scenes unknown: pass --final-seed" in capsys.readouterr().out
