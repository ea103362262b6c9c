"""Parameters and latency against success, from the result files of `success.py` and `latency.py`.

    python -m benchmarks.plot_success [--success benchmarks/results/success_cpu_3tasks.json ...] [--out PNG]

One point per policy, budget and dataset: the mean success over the tasks in the files, with a bar from the worst
to the best task. Latency is the batch-1 end-to-end median of `latency.py` for the policies it measured
(PocketDP3 tiny/base at 2 steps, DiffusionPolicy with its defaults at 10 DDIM steps); a policy it did not measure
is left out of the latency panel rather than guessed.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
LATENCY_KEY = {"tiny": "pocketdp3_tiny_2", "base": "pocketdp3_base_2", "diffusion": "diffusion_ddim_10"}
COLORS = {"tiny": "tab:blue", "base": "tab:green", "diffusion": "tab:red", "diffusion-small": "tab:orange"}
MARKERS = {"minutes": "o", "steps": "s"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--success", type=Path, nargs="+", default=[RESULTS / "success_cpu_3tasks.json"])
    p.add_argument("--latency", type=Path, default=RESULTS / "latency_cpu-amx-bf16.json")
    p.add_argument("--out", type=Path, default=RESULTS / "success_vs_size_and_latency.png")
    args = p.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [r for f in args.success for r in json.loads(f.read_text())["records"]]
    latency = json.loads(args.latency.read_text())["results"] if args.latency.exists() else {}
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["policy"], r["budget"], r.get("dataset", "with RGB"))].append(r)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 5.2), sharey=True)
    for (policy, budget, dataset), rs in groups.items():
        rates = [r["success"] for r in rs]
        mean = statistics.mean(rates)
        yerr = [[mean - min(rates)], [max(rates) - mean]]
        style = {
            "color": COLORS.get(policy, "gray"),
            "marker": MARKERS.get(budget.split(":")[0], "^"),
            "markersize": 7,
            "capsize": 3,
            "linestyle": "none",
        }
        label = f"{rs[0]['label']}, {budget}, {dataset}, {len(rs)} task{'s' if len(rs) > 1 else ''}"
        ax1.errorbar(rs[0]["params"], mean, yerr=yerr, label=label, **style)
        key = LATENCY_KEY.get(policy)
        if key in latency:
            ax2.errorbar(latency[key]["end_to_end"]["median_ms"], mean, yerr=yerr, **style)
    ax1.set_xscale("log")
    ax1.set_xlabel("parameters")
    ax2.set_xscale("log")
    ax2.set_xlim(3, 1e5)
    ax2.set_xlabel("one action chunk, batch 1, end to end (ms, CPU)")
    missing = sorted({r["policy"] for r in records if LATENCY_KEY.get(r["policy"]) not in latency})
    if missing:
        ax2.text(
            0.98,
            0.95,
            "latency not measured: " + ", ".join(missing),
            transform=ax2.transAxes,
            ha="right",
            va="top",
            fontsize=7,
        )
    for ax in (ax1, ax2):
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    tasks = sorted({r["task"] for r in records})
    ax1.set_ylabel("lerobot-eval success (%), task mean")
    fig.suptitle(
        f"{', '.join(tasks)}: success ({records[0]['n_episodes']} episodes per task) against size and latency",
        fontsize=9,
    )
    fig.legend(loc="lower center", ncol=1, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.32, 1, 1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
