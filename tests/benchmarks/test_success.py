"""benchmarks/success.py without training: how budgets turn into step counts, and the table of cached runs."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.success import _steps_for, seconds_per_step

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "budget,sps,cap,expected",
    [
        ("minutes:5", 0.38, None, (789, None)),  # 300 s / 0.38 s
        ("minutes:5", 3.01, 5.0, (99, None)),  # the cap is for steps: budgets only
        ("steps:400", 0.38, None, (400, 400)),
        ("steps:400", 0.38, 5.0, (400, 400)),  # fits the cap: the budget is reached
        ("steps:400", 3.01, 5.0, (99, 400)),  # too slow: what fits 5 minutes, and what was asked
        ("minutes:0.001", 10.0, None, (1, None)),  # never zero steps
    ],
)
def test_budget_to_steps(budget, sps, cap, expected):
    assert _steps_for(budget, sps, cap) == expected


def test_unknown_budget_kind_is_one_error():
    with pytest.raises(SystemExit, match="steps:N or minutes:M"):
        _steps_for("epochs:3", 0.4, None)


def test_seconds_per_step_skips_warm_up_and_a_slow_window(tmp_path):
    log = tmp_path / "train.log"
    log.write_text(
        "\n".join(
            [
                "INFO step:10 smpl:640 loss:1.0 updt_s:3.000 data_s:1.000 smp/s:16",  # warm-up: left out
                "INFO step:20 smpl:1K loss:0.9 updt_s:0.300 data_s:0.100 smp/s:160",
                "INFO step:30 smpl:2K loss:0.8 updt_s:1.900 data_s:0.100 smp/s:32",  # something else ran: the median
                "INFO step:40 smpl:2K loss:0.8 updt_s:0.350 data_s:0.000 smp/s:180",
            ]
        )
    )
    assert seconds_per_step(log) == pytest.approx(0.4)


def _cached_run(work: Path, task: str, policy: str, steps: int, success: float) -> None:
    calib = work / "runs" / task / policy / "calibration_bs64_no_image"
    calib.mkdir(parents=True)
    (calib / "train.log").write_text(
        "num_learnable_params=523972\n"
        "step:10 updt_s:9.0 data_s:0.0\nstep:20 updt_s:0.375 data_s:0.0\nstep:30 updt_s:0.375 data_s:0.0\n"
        "End of training\n"
    )
    run = work / "runs" / task / policy / f"steps{steps}_bs64_seed0_no_image"
    run.mkdir(parents=True)
    (run / "record.json").write_text(
        json.dumps(
            {
                "task": task,
                "policy": policy,
                "label": policy,
                "dataset": "same episodes, no RGB column",
                "seed": 0,
                "steps": steps,
                "seconds_per_step": 0.375,
                "params": 523972,
                "train_minutes": 5.5,
                "eval_minutes": 1.0,
                "success": success,
                "n_episodes": 20,
            }
        )
    )


def test_report_only_tables_cached_runs_and_marks_the_rest_not_run(tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    _cached_run(work, "assembly-v3", "tiny", 800, 95.0)  # 5 min / 0.375 s = 800 steps
    stopped = work / "runs" / "assembly-v3" / "base" / "calibration_bs64_no_image"  # a calibration cut short
    stopped.mkdir(parents=True)
    (stopped / "train.log").write_text("num_learnable_params=1728900\nTraining:   3%|")
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.success",
        "--report-only",
        "--work",
        str(work),
        "--out",
        str(out),
        "--tasks",
        "assembly-v3",
        "--policies",
        "tiny,base",
        "--budget",
        "minutes:5",
        "steps:400",
        "--batch-size",
        "64",
        "--tag",
        "t",
    ]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    data = json.loads((out / "success_t.json").read_text())
    assert [(r["policy"], r["budget"], r["steps"], r["success"]) for r in data["records"]] == [
        ("tiny", "minutes:5", 800, 95.0)
    ]
    table = (out / "success_t.md").read_text()
    row = "| assembly-v3 | PocketDP3-tiny (2 DDIM steps) | same episodes, no RGB column | 0.52M | minutes:5 | 0 | 800 |"
    assert row in table
    summary, detail = table.split("| task | policy |")
    assert detail.count("not run") == 2  # tiny at 400 steps, and base (its calibration did not finish)
    assert "| tiny | 95% (800 steps) | not run |" in summary  # one row per policy with a run, budgets x tasks
    assert "--budget minutes:5 steps:400" in data["command"]
