"""The paper's success metrics from a lerobot-train run: SR5, final success, success against steps.

lerobot-train (0.6.1) evaluates every `--env_eval_freq` steps on `--env.type` and logs, per evaluation,
``Eval policy at step N`` and then ``Suite overall aggregated: {... 'pc_success': X, 'n_episodes': E,
'eval_s': S ...}``; it writes no file for them. This module reads that log (save lerobot-train's output,
e.g. ``lerobot-train ... 2>&1 | tee train.log``) and lerobot-eval's ``eval_info.json``.

SR5 (DP3 / PocketDP3 protocol): the mean of the 5 highest evaluation success rates of a run.
"""

from __future__ import annotations

import argparse
import ast
import json
import logging
import math
import re
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

logger = logging.getLogger(__name__)

_TIME = r"(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})"
_EVAL_AT = re.compile(_TIME + r".*Eval policy at step (\d+)")
_OVERALL = re.compile(_TIME + r".*Suite overall aggregated: (\{.*\})\s*$")
_START = re.compile(_TIME + r".*Start offline training")


@dataclass
class EvalPoint:
    """One evaluation: success rate in percent over `n_episodes`, at `step`, after `train_minutes` of
    training (wall time since training started, evaluation time excluded)."""

    step: int
    success: float
    n_episodes: int
    train_minutes: float | None = None


def _time(stamp: str) -> datetime:
    return datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S")


def _overall_dict(text: str) -> dict:
    """The logged dict is a python repr; keep only the scalar entries we need."""
    out = {}
    for key in ("pc_success", "n_episodes", "eval_s"):
        m = re.search(rf"'{key}': (nan|[-+0-9.eE]+)", text)
        if m:
            out[key] = float("nan") if m.group(1) == "nan" else ast.literal_eval(m.group(1))
    return out


def parse_train_log(path: str | Path) -> list[EvalPoint]:
    """Evaluation points, in order, from a saved lerobot-train log."""
    points: list[EvalPoint] = []
    start: datetime | None = None
    eval_seconds = 0.0
    pending: tuple[int, datetime] | None = None
    for line in Path(path).read_text(errors="replace").splitlines():
        if m := _START.search(line):
            start = _time(m.group(1))
        elif m := _EVAL_AT.search(line):
            pending = (int(m.group(2)), _time(m.group(1)))
        elif (m := _OVERALL.search(line)) and pending is not None:
            info = _overall_dict(m.group(2))
            step, at = pending
            minutes = None
            if start is not None:
                minutes = max((at - start).total_seconds() - eval_seconds, 0.0) / 60
            eval_seconds += float(info.get("eval_s", 0.0))
            points.append(EvalPoint(step, float(info.get("pc_success", math.nan)),
                                    int(info.get("n_episodes", 0)), minutes))
            pending = None
    return points


def read_eval_info(path: str | Path) -> EvalPoint:
    """Overall success of a lerobot-eval run (its eval_info.json); step is unknown (-1)."""
    overall = json.loads(Path(path).read_text())["overall"]
    return EvalPoint(-1, float(overall["pc_success"]), int(overall["n_episodes"]))


def sr5(points: list[EvalPoint], k: int = 5) -> float:
    """Mean of the k best success rates (all of them when there are fewer than k)."""
    rates = sorted((p.success for p in points if not math.isnan(p.success)), reverse=True)
    if not rates:
        raise ValueError("SR5 needs at least one evaluation; the log holds none (was --env_eval_freq set?)")
    return sum(rates[:k]) / len(rates[:k])


def plot_success(points: list[EvalPoint], out: str | Path, title: str = "") -> Path:
    """Success against steps (and against training minutes when known) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_minutes = all(p.train_minutes is not None for p in points)
    fig, axes = plt.subplots(1, 2 if with_minutes else 1, figsize=(9 if with_minutes else 5, 3.4),
                             squeeze=False)
    steps = [p.step for p in points]
    rates = [p.success for p in points]
    ax = axes[0][0]
    ax.plot(steps, rates, "o-", color="tab:blue")
    ax.set_xlabel("optimizer steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    if with_minutes:
        ax2 = axes[0][1]
        ax2.plot([p.train_minutes for p in points], rates, "o-", color="tab:orange")
        ax2.set_xlabel("training minutes (evaluation excluded)")
        ax2.set_ylim(-3, 103)
        ax2.grid(alpha=0.3)
    n = {p.n_episodes for p in points}
    fig.suptitle(f"{title}  ({'/'.join(map(str, sorted(n)))} episodes per evaluation)".strip())
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def report(log: Path, final_eval: Path | None = None) -> dict:
    points = parse_train_log(log)
    result = {"evaluations": [asdict(p) for p in points]}
    if points:
        result["sr5"] = sr5(points)
        result["last_training_eval"] = asdict(points[-1])
    if final_eval is not None:
        result["final"] = asdict(read_eval_info(final_eval))
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="lerobot-pocketdp3-report",
        description="SR5, final success and a success curve from a lerobot-train log (and lerobot-eval output).",
    )
    parser.add_argument("log", type=Path, help="saved output of lerobot-train (run with --env_eval_freq)")
    parser.add_argument("--final-eval", type=Path, help="eval_info.json written by lerobot-eval")
    parser.add_argument("--plot", type=Path, help="write success against steps / minutes to this PNG")
    parser.add_argument("--json", type=Path, help="write the report as JSON here")
    parser.add_argument("--title", default="", help="plot title")
    args = parser.parse_args(argv)
    if not args.log.is_file():
        parser.error(f"no such log file: {args.log}")
    result = report(args.log, args.final_eval)
    points = [EvalPoint(**p) for p in result["evaluations"]]
    for p in points:
        minutes = f"{p.train_minutes:6.1f} min" if p.train_minutes is not None else ""
        print(f"step {p.step:>6}  {minutes}  success {p.success:5.1f}% of {p.n_episodes}")
    if "sr5" in result:
        print(f"SR5 (mean of the {min(5, len(points))} best of {len(points)} evaluations): {result['sr5']:.1f}%")
    if "final" in result:
        f = result["final"]
        print(f"final (lerobot-eval): {f['success']:.1f}% of {f['n_episodes']} episodes")
    if args.plot and points:
        print(f"plot: {plot_success(points, args.plot, args.title)}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
