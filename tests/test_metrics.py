"""SR5, final success and the success curve, read from lerobot-train's log and lerobot-eval's output."""

import json
import math

import pytest

from lerobot_pocketdp3 import metrics

LOG = """\
INFO 2026-12-14 10:00:00 ot_train.py:597 Start offline training on a fixed dataset, with effective batch size: 128
INFO 2026-12-14 10:02:00 ot_train.py:641 step:250 smpl:32K ep:16 epch:16 loss:0.05
INFO 2026-12-14 10:02:00 ot_train.py:718 Eval policy at step {s1}
INFO 2026-12-14 10:02:30 ot_train.py:736 Suite per_group aggregated: {{'metaworld_pointcloud': {{'pc_success': 99.0}}}}
INFO 2026-12-14 10:02:30 ot_train.py:736 Suite overall aggregated: {{'avg_sum_reward': 1.0, 'pc_success': {r1}, \
'n_episodes': 20, 'eval_s': 30.0, 'eval_ep_s': 1.5, 'video_paths': ['a.mp4']}}
INFO 2026-12-14 10:04:30 ot_train.py:718 Eval policy at step {s2}
INFO 2026-12-14 10:05:00 ot_train.py:736 Suite overall aggregated: {{'avg_sum_reward': 2.0, 'pc_success': {r2}, \
'n_episodes': 20, 'eval_s': 30.0, 'eval_ep_s': 1.5, 'video_paths': []}}
"""


def write_log(tmp_path, s1=250, r1=40.0, s2=500, r2=85.0):
    path = tmp_path / "train.log"
    path.write_text(LOG.format(s1=s1, r1=r1, s2=s2, r2=r2))
    return path


def test_parse_train_log_reads_steps_rates_and_training_minutes(tmp_path):
    points = metrics.parse_train_log(write_log(tmp_path))
    assert [(p.step, p.success, p.n_episodes) for p in points] == [(250, 40.0, 20), (500, 85.0, 20)]
    # 2 min to the first eval; the second starts 4.5 min in, minus the first eval's 30 s.
    assert points[0].train_minutes == pytest.approx(2.0)
    assert points[1].train_minutes == pytest.approx(4.0)


def _points(rates):
    return [metrics.EvalPoint(step=i, success=r, n_episodes=20) for i, r in enumerate(rates)]


@pytest.mark.parametrize(
    "rates,expected",
    [
        ([10, 20, 30, 40, 50, 60, 70], 50.0),
        ([100, 0, 0, 0, 0, 0], 20.0),
        ([50, 60, 70, 80, 90], 70.0),
    ],
)
def test_sr5_is_the_mean_of_the_five_best(rates, expected):
    assert metrics.sr5(_points(rates)) == pytest.approx(expected)
    assert metrics.sr5_or_none(_points(rates)) == pytest.approx(expected)


@pytest.mark.parametrize("rates", [[80, 90], [10, 20, 30, 40], [10, 20, 30, 40, float("nan")]])
def test_sr5_needs_five_scored_evaluations(rates):
    n = sum(1 for r in rates if r == r)
    with pytest.raises(ValueError, match=f"at least 5 evaluations, got {n} "):
        metrics.sr5(_points(rates))
    assert metrics.sr5_or_none(_points(rates)) is None
    assert metrics.sr5(_points(rates), min_evaluations=1) == pytest.approx(sum(sorted(rates[:n])[-5:]) / n)


def test_sr5_without_evaluations_says_why():
    with pytest.raises(ValueError, match="env_eval_freq"):
        metrics.sr5([])
    with pytest.raises(ValueError, match="min_evaluations must be >= 1, got k=5 min_evaluations=0"):
        metrics.sr5(_points([1, 2, 3, 4, 5]), min_evaluations=0)


def test_nan_evaluations_are_ignored(tmp_path):
    points = metrics.parse_train_log(write_log(tmp_path, r1="nan"))
    assert math.isnan(points[0].success)
    assert metrics.sr5(points, min_evaluations=1) == 85.0


def test_cli_writes_json_and_plot(tmp_path, capsys):
    eval_info = tmp_path / "eval_info.json"
    eval_info.write_text(json.dumps({"overall": {"pc_success": 95.0, "n_episodes": 20}}))
    metrics.main(
        [
            str(write_log(tmp_path)),
            "--final-eval",
            str(eval_info),
            "--plot",
            str(tmp_path / "c.png"),
            "--json",
            str(tmp_path / "r.json"),
        ]
    )
    out = capsys.readouterr().out
    # Two evaluations: no SR5, and the report says how many there were.
    assert "SR5: not reported, 2 scored evaluation(s); it is taken over at least 5" in out and "95.0% of 20" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["sr5"] is None and report["sr5_evaluations"] == 2 and report["final"]["success"] == 95.0
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_reports_sr5_with_its_evaluation_count(tmp_path, capsys):
    head, first = LOG.split("INFO 2026-12-14 10:04:30")[0].split("INFO 2026-12-14 10:02:00", 1)
    evals = "".join(
        ("INFO 2026-12-14 10:02:00" + first).replace("{s1}", str(100 * (i + 1))).replace("{r1}", str(r))
        for i, r in enumerate([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    )
    log = tmp_path / "train.log"
    log.write_text((head + evals).replace("{{", "{").replace("}}", "}"))
    metrics.main([str(log), "--json", str(tmp_path / "r.json")])
    assert "SR5 (mean of the 5 best of 6 evaluations): 40.0%" in capsys.readouterr().out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["sr5"] == 40.0 and report["sr5_evaluations"] == 6
