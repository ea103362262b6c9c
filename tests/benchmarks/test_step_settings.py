"""benchmarks/step_settings.py: every training-step setting runs in one process, in turn, against the default."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.revision import Worker
from benchmarks.step_settings import CPU_ONLY, SETTINGS, baseline_name, measure

ROOT = Path(__file__).resolve().parents[2]


def test_each_setting_takes_its_turn_and_the_results_file_names_them(tmp_path):
    out = tmp_path / "results"
    cmd = [sys.executable, "-m", "benchmarks.step_settings", "--quick", "--batch-sizes", "2", "--threads", "1"]
    subprocess.run([*cmd, "--out", str(out), "--tag", "t"], cwd=ROOT, check=True, capture_output=True, text=True)
    (json_path,) = out.glob("step_settings_cpu-*_t.json")
    data = {k: v for k, v in json.loads(json_path.read_text()).items() if k.startswith("bs")}
    assert {v["setting"] for v in data.values()} == set(SETTINGS)
    assert data["bs2_default"]["vs_default"] == 1.0
    assert all(v["step"]["n"] == 2 and v["samples_per_s"] > 0 for v in data.values())  # 2 rounds of 1 step each
    text = json_path.with_suffix(".md").read_text()
    assert "winners recomputed" in text and "torch CPU capability" in text


def test_the_settings_interleave_round_by_round(monkeypatch):
    """Steps are taken a round at a time, each setting in turn, not one setting's steps all together."""
    import benchmarks.speed as speed

    order = []
    real = speed.TrainingImpl.steps

    def steps(self, n):
        order.append((self.label, n))
        return real(self, n)

    real_init = speed.TrainingImpl.__init__

    def init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        self.label = next(name for name, kw in SETTINGS.items() if kw == kwargs)

    monkeypatch.setattr(speed.TrainingImpl, "steps", steps)
    monkeypatch.setattr(speed.TrainingImpl, "__init__", init)
    times = measure(2, "cpu", False, rounds=2, per_round=1, warmup=1)
    names = list(SETTINGS)
    assert order == [(n, 1) for n in names] * 3  # warm-up, then two rounds
    assert set(times) == set(names) and all(len(t) == 2 for t in times.values())
    assert set(CPU_ONLY) <= set(names)


@pytest.mark.parametrize("bad", [["--rounds", "0"], ["--steps-per-round", "0"], ["--batch-sizes", "0"]])
def test_bad_counts_are_one_clear_error(bad):
    cmd = [sys.executable, "-m", "benchmarks.step_settings", *bad]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2
    assert "must be >= 1" in proc.stderr


def test_a_baseline_revision_takes_its_turn_from_a_worker_of_its_own():
    """`--baseline-rev`: that revision's default steps in its own process, round by round with the settings (here
    the working tree's own, `Worker(None)`, so that no revision is extracted)."""
    with Worker(None) as worker:
        times = measure(2, "cpu", False, rounds=2, per_round=1, warmup=1, baseline=worker, threads=1)
        name = baseline_name(worker)
    assert set(times) == set(SETTINGS) | {name}
    assert len(times[name]) == 2 and all(t > 0 for t in times[name])


def test_an_unknown_baseline_revision_is_one_clear_error():
    cmd = [sys.executable, "-m", "benchmarks.step_settings", "--quick", "--baseline-rev", "no-such-revision-here"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2
    assert "no-such-revision-here" in proc.stderr and "Traceback" not in proc.stderr
