"""benchmarks/gpu_check.py runs end to end (on the CPU, a dry run), so the GPU check cannot rot between GPU loans."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_gpu_check_dry_run_writes_one_results_file_with_every_section(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.gpu_check", "--device", "cpu", "--dry-run", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    (json_file,) = tmp_path.glob("gpu_check_*.json")
    data = json.loads(json_file.read_text())
    assert data["dry_run"] is True
    checks = {c["check"]: c for c in data["checks"]}
    assert all(c["ok"] for c in checks.values()), checks
    assert {
        "winners-only backward vs dense, fp32",
        "winners-only backward vs dense, bf16",
        "compiled backend vs eager, fp32",
        "training steps without a device-to-host sync",
    } == set(checks)
    assert {r["policy"] for r in data["training"]} == {"PocketDP3-tiny", "PocketDP3-base", "LeRobot DiffusionPolicy"}
    assert all(r["samples_per_s"] > 0 for r in data["training"])
    assert {(r["variant"], r["paper_ms"]) for r in data["latency"]} == {("tiny", 4.23), ("base", 4.80)}
    md = json_file.with_suffix(".md").read_text()
    assert "torch CPU capability" in md and "dry run" in md
