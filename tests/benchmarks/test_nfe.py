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


def test_a_finished_cell_is_reused_and_a_changed_one_reruns(tmp_path, monkeypatch):
    """Resumable: the lerobot-eval subprocess is replaced by a recorder that writes what lerobot-eval writes."""
    import subprocess

    from benchmarks import nfe

    calls = []

    def fake_run(cmd, stdout, stderr, env, cwd):
        calls.append(cmd)
        out = Path(next(c for c in cmd if c.startswith("--output_dir=")).split("=", 1)[1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval_info.json").write_text(json.dumps({"overall": {"pc_success": 50.0, "n_episodes": 4}}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(nfe.subprocess, "run", fake_run)
    ckpt, out = tmp_path / "ckpt", tmp_path / "cell"
    first = nfe.evaluate(ckpt, "adroit_pointcloud", "door", 5, 4, 4, 100, "cpu", out, "legacy")
    assert first["successes"] == 2 and "--policy.ddim_variant=legacy" in calls[0]
    assert nfe.evaluate(ckpt, "adroit_pointcloud", "door", 5, 4, 4, 100, "cpu", out, "legacy") == first
    assert len(calls) == 1  # reused
    nfe.evaluate(ckpt, "adroit_pointcloud", "door", 5, 4, 4, 100, "cpu", out, "textbook")
    assert len(calls) == 2 and "--policy.ddim_variant=textbook" in calls[1]


def test_parse_runs_needs_a_checkpoint_dir(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    assert parse_runs([f"door={tmp_path}"]) == {"door": tmp_path}
    with pytest.raises(SystemExit, match="TASK=CHECKPOINT_DIR"):
        parse_runs(["door"])
    with pytest.raises(SystemExit, match="not a checkpoint"):
        parse_runs([f"pen={tmp_path / 'nope'}"])
