"""The CPU recipe search: which training settings learn most at a fixed budget of training samples per run.

Every run trains PocketDP3 with the stock ``lerobot-train`` for ``budget // batch`` optimizer steps (the same number
of training samples for every setting), evaluates ``--evaluations`` times during training on fresh evaluation-stream
scenes (each evaluation its own round, none a demo's), and scores the run by its SR5 over those evaluations and the
success of its final weights (the last evaluation). A setting is a named set of ``--policy.*`` flags and a batch size
(:data:`SETTINGS`); ``paper`` is the config's defaults (the paper's) at the same budget. The paper's defaults in
``PocketDP3Config`` are never changed here: a setting is only flags on the command line.

The search runs in two phases over the tasks (default Adroit door, MetaWorld assembly-v3 and push-v3):

* ``--phase screen``: every setting of ``--settings`` with seed 0;
* ``--phase confirm``: the two settings with the best mean final success over the tasks in the screen, with seeds
  1 and 2 (the screen's seed 0 counts as the third).

The default ``--settings`` (:data:`DEFAULT_SCREEN`) is the learning-rate axis: the paper's defaults, lr 3e-4 and
lr 1e-3: 9 screen runs and 12 confirm runs of about 16 minutes each on 2 cores. The winner's 6 confirm runs are the
main table's own (``benchmarks.main_table`` trains the ``cpu`` recipe's seeds in the same folders), so the search by
itself costs about 4 CPU hours. The batch and EMA settings of
:data:`SETTINGS` are defined for a longer search and run only when ``--settings`` names them.

It is resumable: each finished run writes ``record.json`` last, a run without one is trained again from the start,
and ``--report-only`` tables what exists. The results file keeps every finished run's record, and a run found there
(same setting, flags, batch, steps, variant, task and seed; :func:`ledger`) counts as done, so a sitting on a fresh
machine, whose ``--work`` is empty, goes on where the last one stopped. The report names every setting, how many of
the planned runs are done and which are missing. Results: ``benchmarks/results/recipe_<tag>.md`` and ``.json``
(tag: the device by default).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from benchmarks._common import base_parser, machine_info, md_table, write_results
from benchmarks.success import ROOT, collect, train

DEFAULT_TASKS = ("adroit-door", "assembly-v3", "push-v3")
CONFIRM_SEEDS = (1, 2)


@dataclass(frozen=True)
class Setting:
    """A named training recipe: a batch size and ``--policy.*`` flags on top of the config's defaults."""

    name: str
    batch_size: int
    flags: tuple[str, ...]
    about: str

    def steps(self, budget_samples: int) -> int:
        """Optimizer steps of a run of ``budget_samples`` training samples (at least one)."""
        return max(budget_samples // self.batch_size, 1)

    def schedule(self, budget_samples: int, evaluations: int) -> tuple[int, int]:
        """(evaluation period, steps) of a run: the steps a multiple of the period, so that the last evaluation is
        at the last step (the final weights), at most ``evaluations - 1`` steps short of the budget."""
        period = max(self.steps(budget_samples) // evaluations, 1)
        return period, period * evaluations


SETTINGS: dict[str, Setting] = {
    s.name: s
    for s in (
        Setting("paper", 128, (), "the config's defaults: lr 1e-4, cosine, 500 warm-up steps, EMA power 0.75"),
        Setting("lr3e-4", 128, ("--policy.optimizer_lr=3e-4", "--policy.scheduler_warmup_steps=100"), "lr 3e-4"),
        Setting("lr1e-3", 128, ("--policy.optimizer_lr=1e-3", "--policy.scheduler_warmup_steps=100"), "lr 1e-3"),
        Setting(
            "lr1e-3-bs64", 64, ("--policy.optimizer_lr=1e-3", "--policy.scheduler_warmup_steps=100"), "twice the steps"
        ),
        Setting(
            "lr2e-3-bs256", 256, ("--policy.optimizer_lr=2e-3", "--policy.scheduler_warmup_steps=50"), "half the steps"
        ),
        Setting(
            "lr1e-3-fast-ema",
            128,
            ("--policy.optimizer_lr=1e-3", "--policy.scheduler_warmup_steps=100", "--policy.ema_power=0.5"),
            "an EMA that forgets faster (power 0.5: decay 0.97 at step 1000, against 0.994)",
        ),
        Setting(
            "lr1e-3-no-ema",
            128,
            ("--policy.optimizer_lr=1e-3", "--policy.scheduler_warmup_steps=100", "--policy.use_ema=false"),
            "the raw weights",
        ),
    )
}


DEFAULT_SCREEN = ("paper", "lr3e-4", "lr1e-3")

# The library's named recipes (lerobot_pocketdp3.recipes) -> the setting of this search each was shipped from.
SHIPPED = {"paper": "paper", "cpu": "lr1e-3"}


def run_dir(work: Path, variant: str, task: str, setting: Setting, seed: int, budget: int) -> Path:
    return work / "runs" / variant / task / f"{setting.name}_samples{budget}_seed{seed}"


def plan(phase: str, settings: list[Setting], records: dict[tuple[str, str, int], dict], tasks: list[str]):
    """The (setting, seed) pairs of a phase. ``confirm`` needs the whole screen (seed 0 of every setting and task)."""
    if phase == "screen":
        return [(s, 0) for s in settings]
    missing = [(s.name, t) for s in settings for t in tasks if (s.name, t, 0) not in records]
    if missing:
        raise SystemExit(f"--phase confirm needs the finished screen; missing (setting, task): {missing}")
    best = sorted(settings, key=lambda s: -statistics.mean(records[(s.name, t, 0)]["final"] for t in tasks))[:2]
    return [(s, seed) for s in best for seed in CONFIRM_SEEDS]


def ledger(out: Path, tag: str, names: tuple[str, ...] = ("recipe", "main_table")) -> list[dict]:
    """The finished runs' records that the results files ``<out>/<name>_<tag>.json`` keep (by default both drivers'
    that share these runs), tabled (``runs``) or not (``other_runs``); missing files keep none."""
    rows = []
    for name in names:
        path = out / f"{name}_{tag}.json"
        if path.exists():
            data = json.loads(path.read_text())
            rows += data.get("runs", []) + data.get("other_runs", [])
    return rows


def _identity(row: dict) -> tuple:
    """What makes two records the same run: setting name, flags, batch, steps, variant, task, seed."""
    keys = ("setting", "batch_size", "steps", "variant", "task", "seed")
    return (*(row.get(k) for k in keys), tuple(row.get("flags", ())))


def other_runs(out: Path, name: str, tag: str, records: dict) -> list[dict]:
    """The runs ``<out>/<name>_<tag>.json`` keeps that are none of ``records`` (other budgets, seeds, tasks or
    settings): written back beside the tabled runs, so that a sitting with other options loses none."""
    tabled = {_identity(r) for r in records.values()}
    return [r for r in ledger(out, tag, (name,)) if _identity(r) not in tabled]


def kept(
    rows: list[dict], variant: str, task: str, setting: Setting, seed: int, budget: int, needs: tuple[str, ...] = ()
) -> dict | None:
    """The record in ``rows`` of exactly this run (setting name, flags, batch, variant, task, seed, and the steps
    ``budget`` gives with the record's number of evaluations) holding every key of ``needs``, or None."""
    for row in rows:
        steps = setting.schedule(budget, max(len(row.get("evaluations", ())), 1))[1]
        run = {"setting": setting.name, "flags": setting.flags, "batch_size": setting.batch_size, "steps": steps}
        run |= {"variant": variant, "task": task, "seed": seed}
        if _identity(row) == _identity(run) and all(k in row for k in needs):
            return {k: v for k, v in row.items() if k != "key"}
    return None


def load_records(
    work: Path, variant: str, tasks: list[str], budget: int, rows: list[dict] = ()
) -> dict[tuple[str, str, int], dict]:
    """Every finished run's record, keyed by (setting, task, seed): from ``work``, else from ``rows``
    (:func:`ledger`)."""
    out = {}
    for task in tasks:
        for setting in SETTINGS.values():
            for seed in (0, *CONFIRM_SEEDS):
                path = run_dir(work, variant, task, setting, seed, budget) / "record.json"
                record = (
                    json.loads(path.read_text()) if path.exists() else kept(rows, variant, task, setting, seed, budget)
                )
                if record is not None:
                    out[(setting.name, task, seed)] = record
    return out


def run_one(
    work: Path, variant: str, task: str, setting: Setting, seed: int, budget: int, evaluations: int, episodes: int
) -> dict:
    """Train one run (again from the start if an earlier one stopped) and write its record last."""
    from lerobot_pocketdp3.metrics import parse_train_log, sr5_or_none
    from lerobot_pocketdp3.precision import describe_device

    run = run_dir(work, variant, task, setting, seed, budget)
    shutil.rmtree(run, ignore_errors=True)
    data = collect(task, work, images=False)
    eval_freq, steps = setting.schedule(budget, evaluations)
    t0 = time.time()
    train(
        variant,
        task,
        data,
        steps,
        seed,
        setting.batch_size,
        run / "train",
        run / "train.log",
        eval_freq,
        episodes,
        extra=setting.flags,
    )
    points = parse_train_log(run / "train.log")
    if not points:
        raise RuntimeError(f"{run / 'train.log'} holds no evaluation")
    record = {
        "setting": setting.name,
        "flags": list(setting.flags),
        "batch_size": setting.batch_size,
        "task": task,
        "seed": seed,
        "variant": variant,
        "steps": steps,
        "samples": steps * setting.batch_size,
        "evaluations": [{"step": p.step, "success": p.success, "n_episodes": p.n_episodes} for p in points],
        "sr5": sr5_or_none(points),
        "final": points[-1].success,
        "final_step": points[-1].step,
        "minutes": (time.time() - t0) / 60,
        "trained_on": describe_device("cpu"),  # the CPU model and class: runs of one table may come from several
    }
    (run / "record.json").write_text(json.dumps(record, indent=1))
    return record


def trained_on(records: dict) -> str:
    """One sentence naming the CPUs the tabled runs trained on, with how many runs each, most first."""
    counts = Counter(record.get("trained_on", "a CPU not recorded") for record in records.values())
    parts = [f"{cpu}: {n} run{'s' * (n != 1)}" for cpu, n in counts.most_common()]
    return f"Trained on {'; '.join(parts)}." if parts else ""


def _cell(record: dict) -> str:
    """``final (SR5)`` of one run, in percent."""
    sr5 = "-" if record["sr5"] is None else f"{record['sr5']:.0f}"
    return f"{record['final']:.0f} ({sr5})"


def report(
    records: dict[tuple[str, str, int], dict], tasks: list[str], planned: int, settings: list[Setting]
) -> tuple[str, dict]:
    """The markdown table (one row per setting searched and per setting with a finished run: per task final / SR5 per
    seed, and their means over the tasks, each task weighted alike however many seeds it has) and its data."""
    rows = []
    for setting in SETTINGS.values():
        if setting not in settings and not any(k[0] == setting.name for k in records):
            continue
        cells, finals, sr5s, n_runs = [], [], [], 0
        for task in tasks:
            runs = [records[k] for k in sorted(records) if k[0] == setting.name and k[1] == task]
            n_runs += len(runs)
            if runs:
                finals.append(statistics.mean(r["final"] for r in runs))
            if scored := [r["sr5"] for r in runs if r["sr5"] is not None]:
                sr5s.append(statistics.mean(scored))
            cells.append(" / ".join(_cell(r) for r in runs) or "not run")
        mean = f"{statistics.mean(finals):.1f} ({n_runs} run{'s' * (n_runs != 1)})" if finals else "-"
        mean_sr5 = f"{statistics.mean(sr5s):.1f}" if sr5s else "-"
        rows.append([setting.name, setting.batch_size, " ".join(setting.flags) or "(defaults)", *cells, mean, mean_sr5])
    headers = [
        "setting",
        "batch",
        "flags",
        *[f"{t}: final (SR5) per seed" for t in tasks],
        "mean final (tasks alike)",
        "mean SR5 (tasks alike)",
    ]
    curves = [
        [
            r["setting"],
            r["task"],
            r["seed"],
            r["steps"],
            ", ".join(f"{e['step']}: {e['success']:.0f}" for e in r["evaluations"]),
        ]
        for r in (records[k] for k in sorted(records))
    ]
    body = (
        f"{len(records)} of {planned} planned runs done.\n\n"
        + md_table(headers, rows)
        + "\n\nEvery run's evaluations (step: success %):\n\n"
        + md_table(["setting", "task", "seed", "steps", "evaluations"], curves)
    )
    return body, {"runs": [records[k] for k in sorted(records)]}


def plot_curves(records: dict[tuple[str, str, int], dict], tasks: list[str], out: Path, title: str) -> Path | None:
    """Success during training against training samples: one panel per task, one colour per setting, one line per
    seed. None when no run has finished."""
    if not records:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [s for s in SETTINGS if any(k[0] == s for k in records)]
    colours = dict(zip(names, plt.get_cmap("tab10").colors, strict=False))
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks), 3.2), sharey=True, squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for (name, t, seed), r in sorted(records.items()):
            if t != task:
                continue
            xs = [e["step"] * r["batch_size"] / 1000 for e in r["evaluations"]]
            label = name if seed == min(k[2] for k in records if k[:2] == (name, t)) else None
            ax.plot(xs, [e["success"] for e in r["evaluations"]], marker="o", ms=3, color=colours[name], label=label)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("training samples (thousands)", fontsize=8)
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("success during training (%)", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options of the drivers that run this search's runs (this one and ``benchmarks.main_table``)."""
    p.add_argument("--budget-samples", type=int, default=200_000, help="training samples per run (steps x batch)")
    p.add_argument("--episodes", type=int, default=20, help="episodes of each evaluation during training")
    p.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs (one sitting)")
    p.add_argument("--work", type=Path, default=ROOT / "outputs" / "recipe", help="the runs, shared by the drivers")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="train nothing: table the finished runs (in --work and the results files)",
    )


def main() -> None:
    p = base_parser(__doc__.splitlines()[0], quick=False, threads=False)
    p.add_argument("--phase", choices=["screen", "confirm"], default="screen")
    p.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    p.add_argument(
        "--settings",
        default=",".join(DEFAULT_SCREEN),
        help=f"which settings (default: {','.join(DEFAULT_SCREEN)}; all: {','.join(SETTINGS)})",
    )
    p.add_argument("--variant", choices=["tiny", "base"], default="base")
    p.add_argument("--evaluations", type=int, default=5, help="evaluations during training (SR5 needs >= 5)")
    add_run_arguments(p)
    args = p.parse_args()
    tasks = args.tasks.split(",")
    unknown = [s for s in args.settings.split(",") if s not in SETTINGS]
    if unknown:
        p.error(f"unknown settings {unknown}; choose from {sorted(SETTINGS)}")
    settings = [SETTINGS[s] for s in args.settings.split(",")]
    rows = ledger(args.out, args.tag or args.device)
    records = load_records(args.work, args.variant, tasks, args.budget_samples, rows)
    todo = [(s, seed, t) for s, seed in plan(args.phase, settings, records, tasks) for t in tasks]
    new = 0
    for setting, seed, task in todo:
        if args.report_only or (setting.name, task, seed) in records:
            continue
        if args.max_runs is not None and new >= args.max_runs:
            break
        print(f"run {len(records) + 1}: {setting.name}, {task}, seed {seed}", flush=True)
        records[(setting.name, task, seed)] = run_one(
            args.work, args.variant, task, setting, seed, args.budget_samples, args.evaluations, args.episodes
        )
        new += 1
    planned = len(settings) * len(tasks) + 2 * len(CONFIRM_SEEDS) * len(tasks)
    body, data = report(records, tasks, planned, settings)
    data["other_runs"] = other_runs(args.out, "recipe", args.tag or args.device, records)
    header = (
        f"PocketDP3-{args.variant}, {args.budget_samples:,} training samples per run, {args.evaluations} evaluations "
        f"of {args.episodes} fresh evaluation-stream episodes during training (each its own round); final = the "
        "last evaluation, SR5 = mean of the 5 best evaluations."
        + (" Tabled with --report-only from the finished runs." if args.report_only else "")
        + f" {trained_on(records)}\n\n"
    )
    png = plot_curves(
        records,
        tasks,
        args.out / f"recipe_{args.tag or args.device}.png",
        f"PocketDP3-{args.variant}, {args.budget_samples:,} samples a run, {args.episodes} fresh scenes an evaluation",
    )
    if png is not None:
        body += f"\n\nLearning curves: `{png.relative_to(ROOT) if png.is_relative_to(ROOT) else png}`."
    write_results(args, "recipe", "CPU recipe search", header + body, data, machine_info(args.device))


if __name__ == "__main__":
    main()
