"""The main-table driver's plan, resumption and table (benchmarks/main_table.py). Its training runs are the recipe
search's and its final evaluation is benchmarks/success.py's lerobot-eval, both run for real in their own tests;
here they are replaced by recorders so that the driver's bookkeeping is tested without hours of training."""

import json

import pytest

from benchmarks import main_table
from benchmarks.paper_tables import ADROIT, TASKS
from benchmarks.recipe import SETTINGS, SHIPPED, run_dir

SETTING = SETTINGS[SHIPPED["cpu"]]


def _write(work, variant, task, seed, sr5, final, final_eval=True):
    run = run_dir(work, variant, task, SETTING, seed, 200_000)
    (run / "train" / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
    record = {"setting": SETTING.name, "task": task, "seed": seed, "variant": variant, "sr5": sr5, "final": sr5}
    (run / "record.json").write_text(json.dumps(record))
    if final_eval:
        (run / "final_eval.json").write_text(json.dumps({"success": final, "n_episodes": 50, "first_seed": 1000}))
    return run


def test_the_plan_runs_seed_0_of_every_task_first_then_the_other_seeds():
    runs = main_table.plan([0, 1, 2])
    assert len(runs) == 3 * (len(TASKS) + len(ADROIT)) == 39
    assert runs[: len(TASKS)] == [("base", t, 0) for t, _ in TASKS]
    assert runs[len(TASKS) : len(TASKS) + 3] == [("tiny", t, 0) for t in ADROIT]
    assert {s for _, _, s in runs[13:26]} == {1}
    assert len(set(runs)) == len(runs)


def test_a_run_is_done_only_with_its_final_evaluation(tmp_path):
    _write(tmp_path, "base", "adroit-door", 0, 90.0, 94.0)
    _write(tmp_path, "base", "assembly-v3", 0, 80.0, 0.0, final_eval=False)  # stopped during lerobot-eval
    assert sorted(main_table.load(tmp_path, 200_000, [0])) == [("base", "adroit-door", 0)]


def test_a_trained_run_is_not_trained_again(tmp_path, monkeypatch):
    run = _write(tmp_path, "base", "assembly-v3", 0, 80.0, 0.0, final_eval=False)
    calls = []
    monkeypatch.setattr(main_table, "run_one", lambda *a, **k: calls.append("train") or {})

    def fake_eval(ckpt, task, episodes, seed, out, log, pixels):
        calls.append((ckpt, task, episodes, seed, pixels))
        return {"pc_success": 86.0, "n_episodes": episodes}

    monkeypatch.setattr(main_table, "evaluate", fake_eval)
    record = main_table.run(tmp_path, "base", "assembly-v3", 0, 200_000, episodes=20, final_episodes=50)
    assert calls == [(run / "train" / "checkpoints" / "last" / "pretrained_model", "assembly-v3", 50, 1000, False)]
    assert record["sr5"] == 80.0 and record["final_eval"]["success"] == 86.0
    assert json.loads((run / "final_eval.json").read_text())["n_episodes"] == 50


def test_the_table_averages_over_seeds_and_counts_the_tasks_done(tmp_path):
    _write(tmp_path, "base", "adroit-door", 0, 90.0, 94.0)
    _write(tmp_path, "base", "adroit-door", 1, 70.0, 80.0)
    _write(tmp_path, "base", "push-v3", 0, 50.0, 40.0)
    _write(tmp_path, "tiny", "adroit-pen", 0, 30.0, 20.0)
    records = main_table.load(tmp_path, 200_000, [0, 1, 2])
    body, data = main_table.report(records, [0, 1, 2])
    lines = body.splitlines()
    assert lines[0] == "4 of 39 planned runs done."
    door = next(line for line in lines if line.startswith("| Door |"))
    assert "80.0 (70-90, 2 seeds)" in door and "87.0 (80-94, 2 seeds)" in door and "| 54.3 |" in door
    pen = next(line for line in lines if line.startswith("| Pen |"))
    assert pen.count("not run") == 2 and "30.0 (1 seed)" in pen and "20.0 (1 seed)" in pen
    average = next(line for line in lines if "average" in line)
    # door's mean 80 and push's 50; final 87 and 40; the paper's 54.3 and 83.0 on the same two tasks
    assert "(2 of 10 tasks)" in average and "| 65.0 | 63.5 | 68.7 |" in average
    assert data["ten_task_average"]["sr5"] == pytest.approx([80.0, 50.0])


def test_evaluate_only_scores_the_trained_runs_and_trains_nothing(tmp_path, monkeypatch):
    _write(tmp_path, "base", "adroit-door", 0, 90.0, 94.0)  # done
    assembly = _write(tmp_path, "base", "assembly-v3", 0, 70.0, 0.0, final_eval=False)  # trained, not scored
    monkeypatch.setattr(main_table, "run_one", lambda *a, **k: pytest.fail("--evaluate-only trained a run"))
    scored = []

    def fake_eval(ckpt, task, episodes, seed, out, log, pixels):
        scored.append(task)
        return {"pc_success": 88.0, "n_episodes": episodes}

    monkeypatch.setattr(main_table, "evaluate", fake_eval)
    out = tmp_path / "results"
    argv = ["main_table", "--seeds", "0", "--work", str(tmp_path), "--out", str(out), "--evaluate-only"]
    monkeypatch.setattr("sys.argv", argv)
    main_table.main()
    assert scored == ["assembly-v3"]
    assert json.loads((assembly / "final_eval.json").read_text())["success"] == 88.0
    table = (out / "main_table_cpu.md").read_text()
    assert "2 of 13 planned runs done." in table and "Runs without training were left out" in table


@pytest.mark.parametrize(
    ("variants", "expected"),
    [
        ("base", [("base", "adroit-door", 1), ("base", "push-v3", 1), ("base", "adroit-door", 2)]),
        ("base,tiny", [("base", "adroit-door", 1), ("base", "push-v3", 1), ("tiny", "adroit-door", 1)]),
    ],
)
def test_tasks_and_variants_train_only_those_runs_in_plan_order(tmp_path, monkeypatch, variants, expected):
    trained = []
    monkeypatch.setattr(
        main_table, "run", lambda work, variant, task, seed, *a: trained.append((variant, task, seed)) or {}
    )
    monkeypatch.setattr(main_table, "report", lambda records, seeds: ("", {}))
    monkeypatch.setattr(main_table, "plot", lambda *a: None)
    argv = ["main_table", "--seeds", "1,2", "--tasks", "push-v3,adroit-door", "--variants", variants]
    monkeypatch.setattr("sys.argv", [*argv, "--work", str(tmp_path), "--out", str(tmp_path / "r"), "--max-runs", "3"])
    main_table.main()
    assert trained == expected


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [("--tasks", "door", "unknown tasks ['door']"), ("--variants", "big", "unknown variants ['big']")],
)
def test_an_unknown_task_or_variant_is_one_clear_error(tmp_path, monkeypatch, capsys, flag, value, message):
    monkeypatch.setattr("sys.argv", ["main_table", flag, value, "--work", str(tmp_path), "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main_table.main()
    assert message in capsys.readouterr().err


def test_the_picture_has_the_papers_bar_for_every_task_and_ours_where_runs_finished(tmp_path, drawn_axes):
    _write(tmp_path, "base", "adroit-door", 0, 90.0, 94.0)
    _write(tmp_path, "base", "adroit-door", 1, 70.0, 80.0)
    _write(tmp_path, "base", "push-v3", 0, 50.0, 40.0)
    records = main_table.load(tmp_path, 200_000, [0, 1, 2])
    assert main_table.plot({}, [0, 1, 2], tmp_path / "none.png", "t") is None
    png = main_table.plot(records, [0, 1, 2], tmp_path / "table.png", "t")
    axes = drawn_axes
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    heights = [round(bar.get_height(), 1) for bar in axes[0].patches]
    assert len(heights) == len(TASKS) + 2 + 2  # the paper's ten, ours SR5 and final on door and push
    assert heights[len(TASKS) :] == [80.0, 50.0, 87.0, 40.0]  # door's mean over its 2 seeds, push's one
    assert len(axes[0].lines) == 2  # door's two seeds as dots, for SR5 and for the final weights


def _kept(task, seed, **change):
    """A finished run as the results file keeps it (the shipped setting at 200,000 samples, 5 evaluations)."""
    period, steps = SETTING.schedule(200_000, main_table.EVALUATIONS)
    row = {
        "setting": SETTING.name,
        "flags": list(SETTING.flags),
        "batch_size": SETTING.batch_size,
        "task": task,
        "seed": seed,
        "variant": "base",
        "steps": steps,
        "evaluations": [{"step": period * (i + 1), "success": 50.0, "n_episodes": 20} for i in range(5)],
        "sr5": 50.0,
        "final": 50.0,
        "final_eval": {"success": 60.0, "n_episodes": 50, "first_seed": 1000},
        "key": ["base", task, seed],
    }
    return {**row, **change}


def test_a_sitting_on_a_fresh_machine_resumes_from_the_results_file(tmp_path, monkeypatch):
    out, work = tmp_path / "results", tmp_path / "empty-work"
    out.mkdir()
    first, second, third = (t for t, _ in TASKS[:3])
    rows = [
        _kept(first, 0),
        _kept(second, 0, flags=["--policy.optimizer_lr=3e-4"]),  # another setting's flags: not this run
        _kept(third, 0, steps=780),  # another budget: not this run
        _kept(TASKS[3][0], 1),
    ]
    rows[3].pop("final_eval")  # trained but never scored: its checkpoint is gone with the old machine
    (out / "main_table_cpu.json").write_text(json.dumps({"runs": rows}))
    records = main_table.load(work, 200_000, [0, 1], main_table.ledger(out, "cpu"))
    assert sorted(records) == [("base", first, 0)]
    assert "key" not in records[("base", first, 0)]

    trained = []

    def fake_train(work, variant, task, setting, seed, budget, **kwargs):  # lerobot-train, run for real elsewhere
        run_dir(work, variant, task, setting, seed, budget).mkdir(parents=True)
        trained.append(task)
        return _kept(task, seed)

    monkeypatch.setattr(main_table, "run_one", fake_train)
    monkeypatch.setattr(main_table, "evaluate", lambda *a, **k: {"pc_success": 70.0, "n_episodes": 50})
    argv = ["main_table", "--seeds", "0", "--work", str(work), "--out", str(out), "--max-runs", "1"]
    monkeypatch.setattr("sys.argv", argv)
    main_table.main()
    assert trained == [second]  # the kept run is not trained again; the next one in the plan is
    written = json.loads((out / "main_table_cpu.json").read_text())
    assert {tuple(r["key"]) for r in written["runs"]} == {("base", first, 0), ("base", second, 0)}
    # the runs this sitting did not table (another setting, budget, seed) stay in the file
    assert written["other_runs"] == rows[1:]
    assert main_table.ledger(out, "cpu") == written["runs"] + rows[1:]
