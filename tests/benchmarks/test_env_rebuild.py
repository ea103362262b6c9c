"""benchmarks/env_rebuild.py runs end to end on real envs of both suites (2 envs, one round) and times both sides."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_env_rebuild_quick_run_times_new_and_kept_simulators_for_each_task(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.env_rebuild",
            "--quick",
            "--tasks",
            "reach-v3,adroit-pen",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    (json_file,) = tmp_path.glob("env_rebuild_cpu-*.json")
    data = json.loads(json_file.read_text())
    assert list(data["tasks"]) == ["reach-v3", "adroit-pen"] and data["envs"] == 2
    for task in data["tasks"].values():
        assert [len(task["seconds"][side]) for side in ("new", "kept")] == [1, 1]
        assert all(s > 0 for side in task["seconds"].values() for s in side)


def test_env_rebuild_refuses_an_empty_batch():
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.env_rebuild", "--envs", "0"], cwd=ROOT, capture_output=True, text=True
    )
    assert result.returncode != 0 and "--envs and --rounds must be positive, got args.envs=0" in result.stderr
