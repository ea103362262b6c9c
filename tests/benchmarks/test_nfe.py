"""benchmarks/nfe.py: the binomial intervals and the table (the lerobot-eval runs themselves are the stock CLI)."""

import json
from pathlib import Path

import pytest

from benchmarks.nfe import parse_runs, successes_of, table, wilson_interval


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [(10, 20, 0.2993, 0.7007), (0, 20, 0.0, 0.1611), (20, 20, 0.8389, 1.0), (37, 100, 0.2818, 0.4679)],
)
def test_wilson_interval_known_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-3) and hi == pytest.approx(high, abs=1e-3)
    assert lo <= k / n <= hi


def test_wilson_interval_narrows_with_more_episodes():
    w20 = wilson_interval(10, 20)
    w5000 = wilson_interval(2500, 5000)
    assert (w5000[1] - w5000[0]) < 0.1 * (w20[1] - w20[0])


@pytest.mark.parametrize(("k", "n"), [(1, 0), (-1, 5), (6, 5)])
def test_wilson_interval_rejects_impossible_counts(k, n):
    with pytest.raises(ValueError):
        wilson_interval(k, n)


def test_successes_from_eval_info_and_table_with_paper_column():
    assert successes_of({"overall": {"pc_success": 35.0, "n_episodes": 20}}) == (7, 20)
    r = {"rate": 0.35, "ci_low": 0.18, "ci_high": 0.57}
    q = {"rate": 0.40, "ci_low": 0.2, "ci_high": 0.6}
    text = table({"door": {"textbook": {2: r}, "legacy": {2: q}}}, [1, 2], ["textbook", "legacy"])
    lines = text.splitlines()
    assert lines[0] == "| NFE | door, textbook | door, legacy | door (paper) | avg, textbook | avg, legacy |"
    assert lines[2] == "| 1 | not run | not run | 34.2 | - | - |"
    assert lines[3] == "| 2 | 35.0% [18.0, 57.0] | 40.0% [20.0, 60.0] | 37.4 | 35.0% | 40.0% |"


def _fake_lerobot_eval(monkeypatch, calls):
    """The lerobot-eval subprocess replaced by a recorder that writes what lerobot-eval writes (2 of 4 succeed)."""
    import subprocess

    from benchmarks import nfe

    real_run = subprocess.run

    def fake_run(cmd, **kwargs):
        if not str(cmd[0]).endswith("lerobot-eval"):
            return real_run(cmd, **kwargs)  # the results header's git and machine queries
        calls.append(cmd)
        out = Path(next(c for c in cmd if c.startswith("--output_dir=")).split("=", 1)[1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval_info.json").write_text(json.dumps({"overall": {"pc_success": 50.0, "n_episodes": 4}}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(nfe.subprocess, "run", fake_run)


def test_a_finished_cell_is_reused_and_a_changed_one_reruns(tmp_path, monkeypatch):
    from benchmarks import nfe

    calls = []
    _fake_lerobot_eval(monkeypatch, calls)
    ckpt, work = tmp_path / "ckpt", tmp_path / "cells"
    first = nfe.evaluate(ckpt, "adroit_pointcloud", "door", 5, 4, 4, 100, "cpu", work, "legacy")
    assert first["successes"] == 2 and "--policy.ddim_variant=legacy" in calls[0]
    assert nfe.evaluate(ckpt, "adroit_pointcloud", "door", 5, 4, 4, 100, "cpu", work, "legacy") == first
    assert len(calls) == 1  # reused
    nfe.evaluate(ckpt, "adroit_pointcloud", "door", 5, 4, 4, 100, "cpu", work, "textbook")
    assert len(calls) == 2 and "--policy.ddim_variant=textbook" in calls[1]
    nfe.evaluate(ckpt, "adroit_pointcloud", "door", 5, 4, 4, 101, "cpu", work, "textbook")
    assert len(calls) == 3  # another seed is another cell


def test_per_task_studies_merge_into_one_under_another_tag(tmp_path, monkeypatch):
    """Cells are found by what they were asked, not by the tag or the other tasks of the call."""
    import sys

    from benchmarks import nfe

    calls = []
    _fake_lerobot_eval(monkeypatch, calls)
    runs = {}
    for task in ("door", "pen"):
        runs[task] = tmp_path / task
        runs[task].mkdir()
        (runs[task] / "config.json").write_text("{}")

    def study(tag, *tasks):
        argv = ["nfe", "--nfe", "1,2", "--ddim-variants", "textbook", "--episodes", "4", "--tag", tag]
        argv += ["--out", str(tmp_path / "results"), "--work", str(tmp_path / "cells")]
        argv += [a for t in tasks for a in ("--run", f"{t}={runs[t]}")]
        monkeypatch.setattr(sys, "argv", argv)
        nfe.main()

    study("door_only", "door")
    study("pen_only", "pen")
    assert len(calls) == 4
    study("both", "door", "pen")
    assert len(calls) == 4  # nothing measured again
    merged = json.loads(next((tmp_path / "results").glob("nfe*both*.json")).read_text())["results"]
    assert sorted(merged) == ["door", "pen"] and all(merged[t]["textbook"]["2"]["successes"] == 2 for t in merged)


def test_parse_runs_needs_a_checkpoint_dir(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    assert parse_runs([f"door={tmp_path}"]) == {"door": tmp_path}
    with pytest.raises(SystemExit, match="TASK=CHECKPOINT_DIR"):
        parse_runs(["door"])
    with pytest.raises(SystemExit, match="not a checkpoint"):
        parse_runs([f"pen={tmp_path / 'nope'}"])
