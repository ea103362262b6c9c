"""benchmarks/paper_tables.py without training: the paper's numbers as typed in, and the tables of cached runs."""

import json
from pathlib import Path

import pytest

from benchmarks.paper_tables import (
    PAPER_MAIN,
    TASKS,
    ablation_table,
    final_loss,
    main_table,
    nfe_table,
)

RUN = "steps1000_bs64_seed{seed}_ev500x20_no_image"


@pytest.mark.parametrize(
    ("method", "paper_avg"),
    [
        ("PocketDP3-base", 77.4),
        ("PocketDP3-tiny", 72.9),
        ("DP3", 73.0),
        ("FlowPolicy", 72.6),
        ("DP", 30.0),
    ],
)
def test_paper_rows_average_to_the_papers_avg_column(method, paper_avg):
    row = PAPER_MAIN[method]
    assert len(row) == len(TASKS)
    assert sum(row) / len(row) == pytest.approx(paper_avg, abs=0.06)


def _train_log(path: Path, rates: list[float], losses: list[float]) -> None:
    lines = ["INFO 2026-12-15 10:00:00 ot_train.py:597 Start offline training on a fixed dataset"]
    for i, loss in enumerate(losses):
        lines.append(f"INFO 2026-12-15 10:01:00 ot_train.py:641 step:{10 * (i + 1)} smpl:1K loss:{loss} grdn:1.0")
    for i, rate in enumerate(rates):
        lines.append(f"INFO 2026-12-15 10:0{2 + i}:00 ot_train.py:718 Eval policy at step {500 * (i + 1)}")
        lines.append(
            f"INFO 2026-12-15 10:0{2 + i}:30 ot_train.py:736 Suite overall aggregated: "
            f"{{'avg_sum_reward': 1.0, 'pc_success': {rate}, 'n_episodes': 20, 'eval_s': 30.0}}"
        )
    path.write_text("\n".join(lines) + "\n")


def _cached(
    work: Path,
    task: str,
    policy: str,
    rates: list[float],
    losses=(0.5, 0.1, 0.02, 0.04),
    frames: int = 1000,
    params: int = 1_735_514,
) -> None:
    run = work / "runs" / task / policy / RUN.format(seed=0)
    run.mkdir(parents=True)
    _train_log(run / "train.log", rates, list(losses))
    (run / "record.json").write_text(
        json.dumps(
            {
                "task": task,
                "policy": policy,
                "seed": 0,
                "steps": 1000,
                "params": params,
                "train_minutes": 4.0,
                "success": rates[-1],
                "n_episodes": 20,
                "sr5": sum(rates) / len(rates),
            }
        )
    )
    info = work / "data_no_image" / task / "meta" / "info.json"
    info.parent.mkdir(parents=True, exist_ok=True)
    info.write_text(json.dumps({"total_frames": frames}))


def test_main_table_cells_budget_and_gap_sentences(tmp_path):
    _cached(tmp_path, "adroit-door", "base", [10.0, 30.0])
    _cached(tmp_path, "adroit-door", "tiny", [0.0, 5.0])
    md, data, gaps = main_table(tmp_path, RUN, [0], steps=1000, batch=64)
    door = next(line for line in md.splitlines() if line.startswith("| Door "))
    cells = [c.strip() for c in door.strip("|").split("|")]
    # SR5 (ours), paper base, final (ours), tiny SR5 (ours), paper tiny, DP-small, DP, DP3, epochs, minutes
    assert cells[1:6] == ["20.0", "54.3", "30.0", "2.5", "49.7"]
    assert cells[6] == "not run"
    assert cells[9] == "64 (2.1%)"  # 1000 steps x 64 / 1000 frames = 64 epochs of the paper's 3000
    assert data["adroit-door"]["base"][0]["evals"] == [(500, 10.0), (1000, 30.0)]
    text = "\n".join(gaps)
    assert "**Door**: base SR5 20.0% (final weights 30%) against the paper's 54.3%: 34.3 points below" in text
    assert "64 epochs, 2.1% of the paper's 3000" in text
    hammer = next(line for line in md.splitlines() if line.startswith("| Hammer "))
    assert "not run" in hammer and "100.0" in hammer
    assert any("**Push**: not run yet" in g for g in gaps)
    avg = next(line for line in md.splitlines() if line.startswith("| Avg. "))
    assert "not run" in avg  # our average needs all ten tasks


def test_ablation_reads_sr5_loss_and_params(tmp_path):
    for task in ("adroit-door", "adroit-hammer", "adroit-pen"):
        _cached(tmp_path, task, "base-mlp", [0.0, 0.0], losses=(0.3, 0.2, 0.1, 0.1, 0.1, 0.1, 0.1), params=1_731_273)
    md, data = ablation_table(tmp_path, RUN, [0])
    row = next(line for line in md.splitlines() if line.startswith("| Vanilla-MLP "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "1.73M"
    assert cells[2:6] == ["0.0", "0.0", "1.0e-01", "1e-02"]  # hammer: ours SR5, paper SR5, ours loss, paper loss
    assert cells[-1] == "0.0"
    unet = next(line for line in md.splitlines() if line.startswith("| Vanilla-UNet "))
    assert unet.count("not run") == 3


def test_final_loss_is_the_mean_of_the_last_logged(tmp_path):
    log = tmp_path / "train.log"
    _train_log(log, [], [1.0, 0.5, 0.2, 0.4])
    assert final_loss(log, last=2) == pytest.approx(0.3)
    assert final_loss(tmp_path / "missing.log") is None


def test_nfe_table_reads_partial_results_and_marks_the_rest(tmp_path):
    (tmp_path / "nfe_partial_cpu_door.json").write_text(
        json.dumps(
            {
                "results": {
                    "door": {
                        "1": {"rate": 0.1, "ci_low": 0.04, "ci_high": 0.23, "episodes": 40},
                        "2": {"rate": 0.25, "ci_low": 0.14, "ci_high": 0.40, "episodes": 40},
                    }
                }
            }
        )
    )
    md, results = nfe_table(tmp_path)
    row2 = next(line for line in md.splitlines() if line.startswith("| 2 "))
    assert "25.0 [14.0, 40.0] (40)" in row2 and "37.4" in row2
    assert "not run" in row2  # hammer and pen
    row10 = next(line for line in md.splitlines() if line.startswith("| 10 "))
    assert row10.count("not run") == 3
