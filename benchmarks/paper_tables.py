"""The paper's three Adroit/MetaWorld tables next to ours: the main table, the denoiser ablation and the NFE study.

    python -m benchmarks.paper_tables [--steps 1000 --batch-size 64 --eval-freq 500 --episodes 20 --seeds 0]

Trains nothing: it tables the runs `benchmarks/paper_tables_cpu.sh` made (`benchmarks/success.py` runs cached under
outputs/bench_success, `benchmarks/nfe.py` results in benchmarks/results/nfe_partial_cpu_*.json); a cell whose run
is missing says "not run". Every number of ours comes with its budget: optimizer steps, epochs (steps x batch /
dataset frames) and the fraction of the paper's 3000 epochs that is. Results: benchmarks/results/paper_tables_<tag>.md
and .json, and a PNG of ours against the paper per task.
"""

from __future__ import annotations

import json
import re
import statistics
from pathlib import Path

from benchmarks._common import base_parser, machine_info, md_table, write_results
from benchmarks.nfe import PAPER_NFE
from lerobot_pocketdp3.precision import bf16_is_native, precision_name

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
PAPER_EPOCHS = 3000  # Adroit and MetaWorld, batch 128, 3 seeds, SR5 from an evaluation every 200 epochs

# (our task name, the paper's column name); the order of the paper's table
TASKS = [
    ("adroit-hammer", "Hammer"),
    ("adroit-door", "Door"),
    ("adroit-pen", "Pen"),
    ("assembly-v3", "Assembly"),
    ("disassemble-v3", "Disassemble"),
    ("hand-insert-v3", "Hand-Insert"),
    ("pick-place-wall-v3", "Pick-Place-Wall"),
    ("push-v3", "Push"),
    ("reach-wall-v3", "Reach-Wall"),
    ("stick-push-v3", "Stick-Push"),
]
ADROIT = [t for t, _ in TASKS[:3]]
# Paper, Tab. "Evaluation on the Adroit and MetaWorld benchmark": SR5 (%), mean of 3 seeds; None where it has "--".
PAPER_MAIN: dict[str, list[float | None]] = {
    "DP": [45.0, 37.0, 13.0, 15.0, 43.0, 9.0, 5.0, 11.0, 59.0, 63.0],
    "DP3": [100.0, 62.0, 43.7, 99.6, 75.0, 25.3, 82.7, 71.3, 70.7, 100.0],
    "FlowPolicy": [100.0, 65.3, 48.2, 92.7, 60.7, 18.6, 88.3, 79.7, 72.7, 100.0],
    "PocketDP3-tiny": [99.7, 49.7, 40.7, 96.3, 77.7, 13.3, 88.0, 85.7, 78.3, 100.0],
    "PocketDP3-base": [100.0, 54.3, 48.7, 100.0, 87.7, 33.3, 88.7, 83.0, 78.3, 100.0],
}
# Paper, Tab. "Ablation on design choices": (SR5 %, final training loss) on door, hammer, pen.
PAPER_ABLATION: dict[str, dict[str, tuple[float, float]]] = {
    "base": {"adroit-door": (54.3, 6e-4), "adroit-hammer": (100.0, 2e-4), "adroit-pen": (48.7, 5e-4)},
    "base-mlp": {"adroit-door": (0.0, 3e-2), "adroit-hammer": (0.0, 1e-2), "adroit-pen": (0.0, 3e-2)},
    "base-unet": {"adroit-door": (25.7, 3e-3), "adroit-hammer": (93.3, 3e-4), "adroit-pen": (42.0, 1e-3)},
}
ABLATION_LABELS = {"base": "PocketDP3-base (DiM)", "base-mlp": "Vanilla-MLP", "base-unet": "Vanilla-UNet"}
_LOSS = re.compile(r"step:\s*\S+ .*?loss:([0-9.e+-]+)")


def paper(method: str, task: str) -> float | None:
    return PAPER_MAIN[method][[t for t, _ in TASKS].index(task)]


def dataset_frames(work: Path, task: str) -> int | None:
    info = work / "data_no_image" / task / "meta" / "info.json"
    return json.loads(info.read_text())["total_frames"] if info.exists() else None


def final_loss(log: Path, last: int = 5) -> float | None:
    """Mean of the last `last` training losses lerobot-train logged (every --log_freq steps)."""
    losses = [float(x) for x in _LOSS.findall(log.read_text(errors="replace"))] if log.exists() else []
    return statistics.mean(losses[-last:]) if losses else None


def load_runs(work: Path, task: str, policy: str, run_name: str, seeds: list[int]) -> list[dict]:
    """The cached success.py records of one task and policy at this budget, one per seed that ran, with the
    evaluations lerobot-train made during training and the final loss."""
    from lerobot_pocketdp3.metrics import parse_train_log

    out = []
    for seed in seeds:
        run = work / "runs" / task / policy / run_name.format(seed=seed)
        if not (run / "record.json").exists():
            continue
        rec = json.loads((run / "record.json").read_text())
        rec["evals"] = [(p.step, p.success) for p in parse_train_log(run / "train.log")]
        rec["final_loss"] = final_loss(run / "train.log")
        out.append(rec)
    return out


def _mean(rs: list[dict], key: str) -> float | None:
    values = [r[key] for r in rs if r.get(key) is not None]
    return statistics.mean(values) if values else None


def _pct(x: float | None) -> str:
    return "not run" if x is None else f"{x:.1f}"


def _cell(rs: list[dict], key: str) -> str:
    """Mean over the seeds that ran; with several, their range and count too."""
    values = [r[key] for r in rs if r.get(key) is not None]
    if len(values) <= 1:
        return _pct(values[0] if values else None)
    return f"{statistics.mean(values):.1f} ({min(values):.0f}-{max(values):.0f}, {len(values)} seeds)"


def main_table(work: Path, run_name: str, seeds: list[int], steps: int, batch: int) -> tuple[str, dict, list[str]]:
    rows, data, gaps = [], {}, []
    for task, name in TASKS:
        frames = dataset_frames(work, task)
        epochs = steps * batch / frames if frames else None
        base = load_runs(work, task, "base", run_name, seeds)
        tiny = load_runs(work, task, "tiny", run_name, seeds) if task in ADROIT else []
        dp = sorted(
            (
                json.loads(p.read_text())
                for p in (work / "runs" / task / "diffusion-small").glob("steps*_bs64_seed0/record.json")
            ),
            key=lambda r: r["steps"],
        )
        dp_cell = (
            f"{dp[-1]['success']:.0f} ({dp[-1]['steps']} steps, {dp[-1]['train_minutes']:.1f} min)" if dp else "not run"
        )
        minutes = _mean(base, "train_minutes")
        rows.append(
            [
                name,
                _cell(base, "sr5"),
                _pct(paper("PocketDP3-base", task)),
                _cell(base, "success"),
                _cell(tiny, "sr5") if task in ADROIT else "-",
                _pct(paper("PocketDP3-tiny", task)),
                dp_cell,
                _pct(paper("DP", task)),
                _pct(paper("DP3", task)),
                f"{epochs:.0f} ({100 * epochs / PAPER_EPOCHS:.1f}%)" if epochs else "-",
                f"{minutes:.1f}" if minutes is not None else "-",
            ]
        )
        data[task] = {
            "paper_name": name,
            "frames": frames,
            "epochs": epochs,
            "base": base,
            "tiny": tiny,
            "diffusion_small": dp,
            "paper": {m: paper(m, task) for m in PAPER_MAIN},
        }
        ours = _mean(base, "sr5")
        if ours is not None and epochs:
            ref = paper("PocketDP3-base", task)
            where = (
                "within 5 points of"
                if abs(ours - ref) < 5
                else f"{ours - ref:.1f} points above"
                if ours > ref
                else f"{ref - ours:.1f} points below"
            )
            final = _mean(base, "success")
            gaps.append(
                f"- **{name}**: base SR5 {ours:.1f}% (final weights {final:.0f}%) against the paper's "
                f"{ref:.1f}%: {where} the paper, after {steps} steps at batch {batch} = {epochs:.0f} epochs, "
                f"{100 * epochs / PAPER_EPOCHS:.1f}% of the paper's 3000 ({minutes:.1f} min of lerobot-train "
                f"here)."
            )
        else:
            gaps.append(f"- **{name}**: not run yet (`bash benchmarks/paper_tables_cpu.sh` trains it).")
    done = [data[t]["base"] for t, _ in TASKS if data[t]["base"]]
    full = len(done) == len(TASKS)
    avg = statistics.mean(_mean(b, "sr5") for b in done) if full else None
    avg_final = statistics.mean(_mean(b, "success") for b in done) if full else None
    rows.append(
        [
            "Avg.",
            _pct(avg),
            _pct(statistics.mean(PAPER_MAIN["PocketDP3-base"])),
            _pct(avg_final),
            "",
            _pct(statistics.mean(PAPER_MAIN["PocketDP3-tiny"])),
            "",
            _pct(statistics.mean(PAPER_MAIN["DP"])),
            _pct(statistics.mean(PAPER_MAIN["DP3"])),
            "",
            "",
        ]
    )
    headers = [
        "task",
        "base SR5 (ours)",
        "base (paper)",
        "base final (ours)",
        "tiny SR5 (ours)",
        "tiny (paper)",
        "LeRobot DP-small (ours, 3 CPU min)",
        "DP (paper)",
        "DP3 (paper)",
        "epochs (of paper's 3000)",
        "lerobot-train min",
    ]
    return md_table(headers, rows), data, gaps


def ablation_table(work: Path, run_name: str, seeds: list[int]) -> tuple[str, dict]:
    rows, data = [], {}
    for policy, label in ABLATION_LABELS.items():
        row, data[policy] = [label], {}
        sr5s = []
        for task in ADROIT:
            rs = load_runs(work, task, policy, run_name, seeds)
            ours, loss = _mean(rs, "sr5"), _mean(rs, "final_loss")
            ref_sr5, ref_loss = PAPER_ABLATION[policy][task]
            row += [_cell(rs, "sr5"), f"{ref_sr5:.1f}", "-" if loss is None else f"{loss:.1e}", f"{ref_loss:.0e}"]
            data[policy][task] = {"runs": rs, "paper": {"sr5": ref_sr5, "loss": ref_loss}}
            if ours is not None:
                sr5s.append(ours)
        params = next((r["params"] for t in ADROIT for r in data[policy][t]["runs"]), None)
        row.insert(1, "-" if params is None else f"{params / 1e6:.2f}M")
        row.append(_pct(statistics.mean(sr5s)) if len(sr5s) == len(ADROIT) else "-")
        rows.append(row)
    headers = (
        ["denoiser", "params (ours)"]
        + [
            h
            for t in ADROIT
            for h in (f"{t[7:]} SR5 (ours)", f"{t[7:]} SR5 (paper)", f"{t[7:]} loss (ours)", f"{t[7:]} loss (paper)")
        ]
        + ["avg SR5 (ours)"]
    )
    return md_table(headers, rows), data


def nfe_table(results_dir: Path) -> tuple[str, dict]:
    results: dict[str, dict[int, dict]] = {}
    for task in ADROIT:
        f = results_dir / f"nfe_partial_cpu_{task[7:]}.json"
        if f.exists():
            results.update(
                {t: {int(k): v for k, v in r.items()} for t, r in json.loads(f.read_text())["results"].items()}
            )
    rows = []
    for k in sorted(PAPER_NFE):
        row = [str(k)]
        for task in ADROIT:
            r = results.get(task[7:], {}).get(k)
            row += [
                "not run"
                if r is None
                else f"{100 * r['rate']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}] ({r['episodes']})",
                f"{PAPER_NFE[k][task[7:]]:.1f}",
            ]
        rows.append(row)
    headers = ["NFE"] + [h for t in ADROIT for h in (f"{t[7:]} (ours, 95% CI, episodes)", f"{t[7:]} (paper)")]
    return md_table(headers, rows), results


def plot(data: dict, out: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = range(len(TASKS))
    fig, ax = plt.subplots(figsize=(11, 4.2))
    series = [
        ("PocketDP3-base, paper (3000 epochs)", [paper("PocketDP3-base", t) for t, _ in TASKS], "#9ecae1"),
        ("PocketDP3-base, ours", [_mean(data[t]["base"], "sr5") for t, _ in TASKS], "#08519c"),
        ("PocketDP3-tiny, paper", [paper("PocketDP3-tiny", t) if t in ADROIT else None for t, _ in TASKS], "#fdae6b"),
        ("PocketDP3-tiny, ours", [_mean(data[t]["tiny"], "sr5") if t in ADROIT else None for t, _ in TASKS], "#d94801"),
    ]
    width = 0.2
    for i, (label, values, color) in enumerate(series):
        xs = [j + (i - 1.5) * width for j in x if values[j] is not None]
        ax.bar(xs, [v for v in values if v is not None], width, label=label, color=color)
    ax.set_xticks(
        list(x), [f"{n}\n{data[t]['epochs']:.0f} ep" if data[t]["epochs"] else n for t, n in TASKS], fontsize=8
    )
    ax.set_ylabel("SR5 (%)")
    ax.set_ylim(0, 105)
    seeds = max((len(data[t]["base"]) for t, _ in TASKS), default=0)
    ax.set_title(
        f"Ours ({seeds} seed{'s' if seeds != 1 else ''} at most, {title}) against the paper (3 seeds, 3000 epochs)",
        fontsize=9,
    )
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    p = base_parser(__doc__.splitlines()[0], quick=False, threads=False)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--eval-freq", type=int, default=500)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seeds", default="0")
    p.add_argument("--work", type=Path, default=ROOT / "outputs" / "bench_success")
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    run_name = f"steps{args.steps}_bs{args.batch_size}_seed{{seed}}_ev{args.eval_freq}x{args.episodes}_no_image"
    main_md, main_data, gaps = main_table(args.work, run_name, seeds, args.steps, args.batch_size)
    abl_md, abl_data = ablation_table(args.work, run_name, seeds)
    nfe_md, nfe_data = nfe_table(args.out)
    tag = args.tag or args.device
    args.out.mkdir(parents=True, exist_ok=True)
    png = plot(
        main_data, args.out / f"paper_tables_{tag}.png", f"{args.steps} steps at batch {args.batch_size}, 2-core CPU"
    )
    precision = precision_name(bf16_is_native("cpu"))
    budget = (
        f"{args.steps} optimizer steps at batch {args.batch_size}, {precision}, seed(s) "
        f"{args.seeds}, 10 demos (demo scenes 0-9); lerobot-train evaluated every {args.eval_freq} steps on "
        f"{args.episodes} evaluation-stream scenes (seeds 0-{args.episodes - 1}); SR5 is the mean of the best "
        f"five of those evaluations, here all {args.steps // args.eval_freq} of them"
    )
    body = "\n\n".join(
        [
            f"Budget of every cell of ours: {budget}. The paper: 3 seeds, {PAPER_EPOCHS} epochs at batch 128, an "
            "evaluation of 20 rollouts every 200 epochs, SR5 over those.",
            "### Main table (SR5 %)",
            main_md,
            "base final: the success of the final weights (lerobot-train's last evaluation). lerobot-train min: the "
            "run's wall time with its start-up and its evaluations, as run (two jobs side by side on the 2 cores, one "
            "torch thread each, by `benchmarks/paper_tables_cpu.sh`). LeRobot DP-small: "
            "LeRobot's DiffusionPolicy with down_dims 64/128/256, trained for 3 CPU minutes (its step count in "
            "brackets), final lerobot-eval on seeds 1000-1019; at 1.6 s per step (its door calibration), 1000 steps "
            "would cost it about 27 minutes per task, which is why it is not at this table's budget. DP and DP3 "
            "(paper) are the paper's numbers.",
            "### Where we are below the paper",
            "\n".join(gaps),
            "### Denoiser ablation (Adroit, same budget)",
            abl_md,
            "loss (ours): mean of the last 5 logged training losses (every 10 steps) of the run, the diffusion MSE "
            "lerobot-train logs; the paper's loss is at 3000 epochs.",
            "### NFE study (the base checkpoints of the main table)",
            nfe_md,
            f"Plot: `{png.relative_to(ROOT) if png.is_relative_to(ROOT) else png}`.",
        ]
    )
    write_results(
        args,
        "paper_tables",
        "The paper's tables, side by side",
        body,
        {"main": main_data, "ablation": abl_data, "nfe": nfe_data, "budget": budget},
        machine_info("cpu"),
    )


if __name__ == "__main__":
    main()
