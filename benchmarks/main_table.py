"""The paper's main table rerun with the CPU recipe: PocketDP3-base on the ten tasks, PocketDP3-tiny on the three
Adroit ones, 3 training seeds each, at the recipe search's budget of training samples.

    python -m benchmarks.main_table [--seeds 0,1,2] [--tasks T,..] [--variants base,tiny] [--max-runs N] [--report-only]

Every run is a run of the recipe search (:func:`benchmarks.recipe.run_one` with the setting the ``cpu`` recipe was
shipped from, in the same ``--work`` folder), so the search's seed-0 runs of that setting count here and are not
trained again. A run trains with the stock lerobot-train, evaluates 5 times during training on fresh
evaluation-stream scenes (SR5, the paper's way, over those 5), then lerobot-eval scores its final weights on
``--final-episodes`` evaluation-stream episodes (seeds 1000..). Resumable over several sittings: a run's training
record is written when its training ends and ``final_eval.json`` when its lerobot-eval ends; a rerun does only what
is missing, seed 0 of every task first (``--evaluate-only`` trains nothing and scores what is trained). The results
file keeps every finished run with its final evaluation, so a sitting on a fresh machine, whose ``--work`` is empty,
trains only the runs the file lacks. Results: ``benchmarks/results/main_table_<tag>.md`` and ``.json``.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from benchmarks._common import base_parser, machine_info, md_table, write_results
from benchmarks.paper_tables import ADROIT, TASKS, paper
from benchmarks.recipe import (
    SETTINGS,
    SHIPPED,
    add_run_arguments,
    kept,
    ledger,
    other_runs,
    run_dir,
    run_one,
    trained_on,
)
from benchmarks.success import ROOT, evaluate

RECIPE = "cpu"
SETTING = SETTINGS[SHIPPED[RECIPE]]  # the search's setting the recipe was shipped from: its runs count here
EVALUATIONS = 5  # during training: SR5 over all of them
EVAL_SEED = 1000  # lerobot-eval's first scene: the evaluation stream, as examples/evaluate.sh


def plan(seeds: list[int]) -> list[tuple[str, str, int]]:
    """(variant, task, seed) of every run, one seed at a time: base on the ten tasks, then tiny on Adroit."""
    return [(v, t, s) for s in seeds for v, ts in (("base", [t for t, _ in TASKS]), ("tiny", ADROIT)) for t in ts]


def load(work: Path, budget: int, seeds: list[int], rows: list[dict] = ()) -> dict[tuple[str, str, int], dict]:
    """The finished runs (training record and final evaluation), keyed by (variant, task, seed): from ``work``, else
    from ``rows`` (the results files' records, :func:`benchmarks.recipe.ledger`) where one holds its final
    evaluation."""
    out = {}
    for variant, task, seed in plan(seeds):
        run = run_dir(work, variant, task, SETTING, seed, budget)
        if (run / "record.json").exists() and (run / "final_eval.json").exists():
            out[(variant, task, seed)] = {
                **json.loads((run / "record.json").read_text()),
                "final_eval": json.loads((run / "final_eval.json").read_text()),
            }
        elif (record := kept(rows, variant, task, SETTING, seed, budget, needs=("final_eval",))) is not None:
            out[(variant, task, seed)] = record
    return out


def run(work: Path, variant: str, task: str, seed: int, budget: int, episodes: int, final_episodes: int) -> dict:
    """Train the run unless its training record exists, then score its final weights; ``final_eval.json`` last."""
    folder = run_dir(work, variant, task, SETTING, seed, budget)
    if (folder / "record.json").exists():
        record = json.loads((folder / "record.json").read_text())
    else:
        record = run_one(work, variant, task, SETTING, seed, budget, evaluations=EVALUATIONS, episodes=episodes)
    ckpt = folder / "train" / "checkpoints" / "last" / "pretrained_model"
    overall = evaluate(
        ckpt, task, final_episodes, EVAL_SEED, folder / "final_eval", folder / "final_eval.log", pixels=False
    )
    final = {"success": overall["pc_success"], "n_episodes": overall["n_episodes"], "first_seed": EVAL_SEED}
    (folder / "final_eval.json").write_text(json.dumps(final, indent=1))
    return {**record, "final_eval": final}


def _cell(values: list[float]) -> str:
    if not values:
        return "not run"
    if len(values) == 1:
        return f"{values[0]:.1f} (1 seed)"
    return f"{statistics.mean(values):.1f} ({min(values):.0f}-{max(values):.0f}, {len(values)} seeds)"


def report(records: dict[tuple[str, str, int], dict], seeds: list[int]) -> tuple[str, dict]:
    """One row per task: SR5 and final success of base (and tiny on Adroit) over the seeds that ran, the paper's
    SR5 beside them; the ten-task averages over the tasks with at least one run."""

    def runs(variant: str, task: str) -> list[dict]:
        return _runs(records, variant, task, seeds)

    rows, averages = [], {"sr5": [], "final": [], "paper": []}
    for task, name in TASKS:
        base = runs("base", task)
        sr5 = [r["sr5"] for r in base if r["sr5"] is not None]
        final = [r["final_eval"]["success"] for r in base]
        if sr5:
            averages["sr5"].append(statistics.mean(sr5))
            averages["final"].append(statistics.mean(final))
            averages["paper"].append(paper("PocketDP3-base", task))
        tiny = runs("tiny", task)
        rows.append(
            [
                name,
                _cell(sr5),
                _cell(final),
                f"{paper('PocketDP3-base', task):.1f}",
                _cell([r["sr5"] for r in tiny if r["sr5"] is not None]) if task in ADROIT else "-",
                _cell([r["final_eval"]["success"] for r in tiny]) if task in ADROIT else "-",
                f"{paper('PocketDP3-tiny', task):.1f}",
            ]
        )
    n = len(averages["sr5"])
    rows.append(
        [
            f"**average ({n} of {len(TASKS)} tasks)**",
            f"{statistics.mean(averages['sr5']):.1f}" if n else "-",
            f"{statistics.mean(averages['final']):.1f}" if n else "-",
            f"{statistics.mean(averages['paper']):.1f}" if n else "-",
            "",
            "",
            "",
        ]
    )
    headers = [
        "task",
        "base SR5 (fresh scenes, 5 evaluations)",
        "base final weights (lerobot-eval)",
        "paper base SR5",
        "tiny SR5",
        "tiny final weights",
        "paper tiny SR5",
    ]
    body = f"{len(records)} of {len(plan(seeds))} planned runs done.\n\n" + md_table(headers, rows)
    data = {"runs": [{**records[k], "key": list(k)} for k in sorted(records)], "ten_task_average": averages}
    return body, data


def plot(records: dict[tuple[str, str, int], dict], seeds: list[int], out: Path, title: str) -> Path | None:
    """Per task, PocketDP3-base: the paper's SR5, ours (SR5 and final weights, mean over the seeds that ran, a dot
    per seed). None when no run has finished."""
    if not records:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.2))
    width = 0.27
    series = [
        ("paper SR5 (3000 epochs)", lambda task: [paper("PocketDP3-base", task)], "#9ecae1"),
        (
            "ours SR5 (fresh scenes)",
            lambda task: [r["sr5"] for r in _runs(records, "base", task, seeds) if r["sr5"] is not None],
            "#08519c",
        ),
        (
            "ours final weights (lerobot-eval)",
            lambda task: [r["final_eval"]["success"] for r in _runs(records, "base", task, seeds)],
            "#31a354",
        ),
    ]
    for i, (label, values_of, colour) in enumerate(series):
        xs, means = [], []
        for j, (task, _) in enumerate(TASKS):
            values = values_of(task)
            if not values:
                continue
            x = j + (i - 1) * width
            xs.append(x)
            means.append(statistics.mean(values))
            if len(values) > 1:
                ax.plot([x] * len(values), values, "k.", ms=3)
        ax.bar(xs, means, width, label=label, color=colour)
    for j, (task, _) in enumerate(TASKS):
        if not _runs(records, "base", task, seeds):
            ax.text(j + width / 2, 2, "not run", ha="center", fontsize=7, rotation=90, color="0.4")
    ax.set_xticks(range(len(TASKS)), [name for _, name in TASKS], fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, frameon=False)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _runs(records: dict[tuple[str, str, int], dict], variant: str, task: str, seeds: list[int]) -> list[dict]:
    """The finished runs of a variant on a task, in seed order."""
    return [records[(variant, task, s)] for s in seeds if (variant, task, s) in records]


def main() -> None:
    p = base_parser(__doc__.splitlines()[0], quick=False, threads=False)
    p.add_argument("--seeds", default="0,1,2")
    add_run_arguments(p)
    p.add_argument("--final-episodes", type=int, default=50, help="lerobot-eval episodes of the final weights")
    p.add_argument(
        "--tasks",
        default=None,
        help="train and score only these tasks, comma-separated (default: all); the table keeps every finished run",
    )
    p.add_argument("--variants", default="base,tiny", help="train and score only these variants (default: both)")
    p.add_argument(
        "--evaluate-only",
        action="store_true",
        help="train nothing: score the final weights of the trained runs that lack it, then table",
    )
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    known = [t for t, _ in TASKS]
    only = known if args.tasks is None else args.tasks.split(",")
    if unknown := [t for t in only if t not in known]:
        p.error(f"unknown tasks {unknown}; choose from {known}")
    variants = args.variants.split(",")
    if unknown := [v for v in variants if v not in ("base", "tiny")]:
        p.error(f"unknown variants {unknown}; choose from ['base', 'tiny']")
    records = load(args.work, args.budget_samples, seeds, ledger(args.out, args.tag or args.device))
    new = 0
    for key in plan(seeds):
        variant, task, seed = key
        trained = (run_dir(args.work, variant, task, SETTING, seed, args.budget_samples) / "record.json").exists()
        if (
            args.report_only
            or key in records
            or task not in only
            or variant not in variants
            or (args.evaluate_only and not trained)
        ):
            continue
        if args.max_runs is not None and new >= args.max_runs:
            break
        print(f"run {len(records) + 1} of {len(plan(seeds))}: PocketDP3-{variant}, {task}, seed {seed}", flush=True)
        records[key] = run(args.work, variant, task, seed, args.budget_samples, args.episodes, args.final_episodes)
        new += 1
    _, steps = SETTING.schedule(args.budget_samples, EVALUATIONS)
    header = (
        f"The `{RECIPE}` recipe ({SETTING.batch_size} per batch, {' '.join(SETTING.flags)}), "
        f"{args.budget_samples:,} training samples per run ({steps} steps), 10 demos (demo-stream scenes), "
        f"training seeds {args.seeds}. SR5: mean of the 5 best of {EVALUATIONS} evaluations during training, each "
        f"on {args.episodes} fresh evaluation-stream scenes; final weights: lerobot-eval on "
        f"{args.final_episodes} evaluation-stream scenes from seed {EVAL_SEED}. Cells: mean over the seeds that ran "
        "(their range). The paper: 3000 epochs, 3 seeds, SR5 over 15 evaluations."
        + (" Tabled with --report-only." if args.report_only else "")
        + (" Runs without training were left out (--evaluate-only)." if args.evaluate_only else "")
        + f" {trained_on(records)}\n\n"
    )
    body, data = report(records, seeds)
    data["other_runs"] = other_runs(args.out, "main_table", args.tag or args.device, records)
    png = plot(
        records,
        seeds,
        args.out / f"main_table_{args.tag or args.device}.png",
        f"PocketDP3-base, the `{RECIPE}` recipe at {args.budget_samples:,} samples a run (seeds {args.seeds}, as many "
        "as finished), against the paper's 3000 epochs",
    )
    if png is not None:
        body += f"\n\nPicture: `{png.relative_to(ROOT) if png.is_relative_to(ROOT) else png}`."
    write_results(args, "main_table", "Main table with the CPU recipe", header + body, data, machine_info(args.device))


if __name__ == "__main__":
    main()
