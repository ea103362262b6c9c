"""The recipe search's plan, budget and report (benchmarks/recipe.py); its runs are the stock lerobot-train of
benchmarks/success.py, tested there."""

import dataclasses
import json

import pytest

from benchmarks import recipe
from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config

TASKS = ["adroit-door", "assembly-v3"]


def _record(setting: str, task: str, seed: int, final: float) -> dict:
    evaluations = [{"step": 10, "success": 0.0}, {"step": 20, "success": final}]
    return {
        "setting": setting,
        "task": task,
        "seed": seed,
        "final": final,
        "sr5": final - 1,
        "steps": 20,
        "batch_size": 128,
        "evaluations": evaluations,
    }


@pytest.mark.parametrize(("batch", "steps"), [(64, 3125), (128, 1562), (256, 781)])
def test_every_setting_trains_on_the_same_number_of_samples(batch, steps):
    assert recipe.Setting("x", batch, (), "").steps(200_000) == steps


@pytest.mark.parametrize("setting", list(recipe.SETTINGS.values()), ids=list(recipe.SETTINGS))
def test_a_setting_only_sets_config_fields_that_exist(setting):
    fields = {f.name for f in dataclasses.fields(PocketDP3Config)}
    for flag in setting.flags:
        key, _, value = flag.removeprefix("--policy.").partition("=")
        assert flag.startswith("--policy.") and key in fields and value, flag


def test_the_paper_setting_is_the_configs_defaults():
    assert recipe.SETTINGS["paper"].flags == ()


def test_confirm_takes_the_two_best_screened_settings_with_the_other_seeds():
    settings = list(recipe.SETTINGS.values())
    finals = {"lr1e-3": 80.0, "lr3e-4": 60.0}
    records = {(s.name, t, 0): _record(s.name, t, 0, finals.get(s.name, 10.0)) for s in settings for t in TASKS}
    pairs = recipe.plan("confirm", settings, records, TASKS)
    assert [(s.name, seed) for s, seed in pairs] == [("lr1e-3", 1), ("lr1e-3", 2), ("lr3e-4", 1), ("lr3e-4", 2)]
    assert [(s.name, seed) for s, seed in recipe.plan("screen", settings, {}, TASKS)] == [(s.name, 0) for s in settings]


def test_confirm_refuses_an_unfinished_screen_and_names_what_is_missing():
    settings = [recipe.SETTINGS["paper"], recipe.SETTINGS["lr1e-3"]]
    records = {("paper", t, 0): _record("paper", t, 0, 50.0) for t in TASKS}
    with pytest.raises(SystemExit, match=r"\('lr1e-3', 'adroit-door'\)"):
        recipe.plan("confirm", settings, records, TASKS)


def test_records_are_found_again_and_the_report_counts_what_is_done(tmp_path):
    setting = recipe.SETTINGS["lr1e-3"]
    for task, final in zip(TASKS, (40.0, 70.0), strict=True):
        run = recipe.run_dir(tmp_path, "base", task, setting, 0, 200_000)
        run.mkdir(parents=True)
        (run / "record.json").write_text(json.dumps(_record(setting.name, task, 0, final)))
    # a stopped run (no record.json) does not count
    recipe.run_dir(tmp_path, "base", TASKS[0], recipe.SETTINGS["paper"], 0, 200_000).mkdir(parents=True)
    records = recipe.load_records(tmp_path, "base", TASKS, 200_000)
    assert sorted(records) == [("lr1e-3", "adroit-door", 0), ("lr1e-3", "assembly-v3", 0)]
    settings = [recipe.SETTINGS[n] for n in recipe.DEFAULT_SCREEN]
    body, data = recipe.report(records, TASKS, planned=22, settings=settings)
    assert body.startswith("2 of 22 planned runs done.")
    row = next(line for line in body.splitlines() if line.startswith("| lr1e-3 |"))
    assert "40 (39)" in row and "70 (69)" in row and "| 55.0 (2 runs) | 54.0 |" in row
    assert next(line for line in body.splitlines() if line.startswith("| paper |")).count("not run") == 2
    assert len(data["runs"]) == 2
    assert "| lr1e-3 | assembly-v3 | 0 | 20 | 10: 0, 20: 70 |" in body
    assert "| lr1e-3-no-ema |" not in body  # neither searched nor run: no row
    body, _ = recipe.report(records, TASKS, planned=22, settings=[recipe.SETTINGS["lr1e-3-no-ema"]])
    assert "| lr1e-3-no-ema |" in body and "| lr1e-3 |" in body and "| paper |" not in body


@pytest.mark.parametrize(("batch", "period", "steps"), [(64, 625, 3125), (128, 312, 1560), (256, 156, 780)])
def test_a_runs_last_evaluation_is_at_its_last_step(batch, period, steps):
    assert recipe.Setting("x", batch, (), "").schedule(200_000, evaluations=5) == (period, steps)


def test_the_learning_curves_picture_has_a_panel_per_task_and_a_line_per_run(tmp_path, drawn_axes):
    records = {
        (name, task, seed): _record(name, task, seed, final)
        for name, seed, final in (("paper", 0, 40.0), ("lr1e-3", 0, 70.0), ("lr1e-3", 1, 60.0))
        for task in TASKS
    }
    assert recipe.plot_curves({}, TASKS, tmp_path / "none.png", "t") is None
    png = recipe.plot_curves(records, TASKS, tmp_path / "curves.png", "t")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    panels = drawn_axes[0][0]
    assert len(panels) == len(TASKS)
    for ax in panels:
        assert len(ax.lines) == 3  # paper seed 0, lr1e-3 seeds 0 and 1
        assert sorted(t.get_text() for t in ax.get_legend().get_texts()) == ["lr1e-3", "paper"]  # a setting once
        assert list(ax.lines[0].get_xdata()) == [1.28, 2.56]  # steps x batch 128, in thousands


def test_runs_kept_in_either_drivers_results_file_count_as_done_on_a_fresh_machine(tmp_path):
    setting = recipe.SETTINGS["lr1e-3"]
    period, steps = setting.schedule(200_000, 5)
    row = {
        "setting": setting.name,
        "flags": list(setting.flags),
        "batch_size": setting.batch_size,
        "variant": "base",
        "steps": steps,
        "evaluations": [{"step": period * (i + 1), "success": 40.0} for i in range(5)],
        "final": 40.0,
        "sr5": 40.0,
    }
    (tmp_path / "main_table_cpu.json").write_text(json.dumps({"runs": [row | {"task": TASKS[0], "seed": 0}]}))
    (tmp_path / "recipe_cpu.json").write_text(json.dumps({"runs": [row | {"task": TASKS[1], "seed": 1}]}))
    rows = recipe.ledger(tmp_path, "cpu")
    records = recipe.load_records(tmp_path / "empty-work", "base", TASKS, 200_000, rows)
    assert sorted(records) == [("lr1e-3", TASKS[0], 0), ("lr1e-3", TASKS[1], 1)]
    assert recipe.load_records(tmp_path / "empty-work", "base", TASKS, 100_000, rows) == {}  # another budget
    assert recipe.load_records(tmp_path / "empty-work", "tiny", TASKS, 200_000, rows) == {}  # another variant


def test_the_header_names_every_cpu_the_runs_trained_on_with_counts():
    amd, intel = "AMD EPYC (torch CPU capability AVX2)", "Intel Xeon (torch CPU capability AVX512)"
    records = {
        ("a", "door", 0): {"trained_on": intel},
        ("a", "door", 1): {"trained_on": amd},
        ("a", "door", 2): {"trained_on": amd},
        ("a", "push", 0): {},
    }
    assert recipe.trained_on(records) == f"Trained on {amd}: 2 runs; {intel}: 1 run; a CPU not recorded: 1 run."
    assert recipe.trained_on({}) == ""


def test_the_means_weigh_every_task_alike_however_many_seeds_it_has():
    records = {
        ("lr1e-3", TASKS[0], 0): _record("lr1e-3", TASKS[0], 0, 40.0),
        ("lr1e-3", TASKS[0], 1): _record("lr1e-3", TASKS[0], 1, 60.0),
        ("lr1e-3", TASKS[1], 0): _record("lr1e-3", TASKS[1], 0, 70.0),
    }
    body, _ = recipe.report(records, TASKS, planned=3, settings=[recipe.SETTINGS["lr1e-3"]])
    row = next(line for line in body.splitlines() if line.startswith("| lr1e-3 |"))
    # door's two seeds average 50, assembly's one 70: 60 (the three runs alike would give 56.7); SR5 one less each
    assert row.endswith("| 60.0 (3 runs) | 59.0 |")
