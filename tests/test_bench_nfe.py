"""benchmarks/nfe.py: the binomial intervals and the table (the lerobot-eval runs themselves are the stock CLI)."""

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
    text = table({"door": {2: r}}, [1, 2])
    lines = text.splitlines()
    assert lines[0] == "| NFE | door (ours) | door (paper) | avg (ours) |"
    assert lines[2] == "| 1 | not run | 34.2 | - |"
    assert lines[3] == "| 2 | 35.0% [18.0, 57.0] | 37.4 | 35.0% |"


def test_parse_runs_needs_a_checkpoint_dir(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    assert parse_runs([f"door={tmp_path}"]) == {"door": tmp_path}
    with pytest.raises(SystemExit, match="TASK=CHECKPOINT_DIR"):
        parse_runs(["door"])
    with pytest.raises(SystemExit, match="not a checkpoint"):
        parse_runs([f"pen={tmp_path / 'nope'}"])
