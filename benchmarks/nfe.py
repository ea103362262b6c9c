"""NFE study (the paper's Tab. "Ablation on NFE"): one checkpoint per task at 1, 2, 5 and 10 DDIM steps, with each
DDIM step variant side by side.

For every task, every DDIM variant (``--ddim-variants``: ``textbook``, today's default, and ``legacy``, diffusers
0.11.1's step that the paper's code ran; ``PocketDP3Config.ddim_variant``) and every number of function evaluations
(denoising steps) K, the stock `lerobot-eval` runs the checkpoint with `--policy.num_inference_steps=K
--policy.ddim_variant=V` on the same evaluation scenes (evaluation-stream seeds from `--start-seed`, far from the
seeds lerobot-train evaluates on during training), so the rates of one task are paired: every cell meets the same
scenes. Each rate comes with its 95% Wilson score interval; the paper used 5,000 scenes per cell on a GPU, which this
script does with `--episodes 5000 --device cuda`.

    python -m benchmarks.nfe --env-type adroit_pointcloud \
        --run door=outputs/runs/door/checkpoints/last/pretrained_model --run hammer=... --run pen=... \
        --nfe 1,2,5,10 --ddim-variants textbook,legacy --episodes 200 --tag adroit

Resumable: a finished cell (its lerobot-eval output and ``cell.json`` under ``--work``) is reused whenever the same
checkpoint, env, task, NFE, variant, episodes, seed and device ask for it again, whatever the ``--tag`` and whichever
other tasks share the call, so an interrupted study goes on where it stopped and per-task studies merge into one.

Results: benchmarks/results/nfe_<tag>.md and .json.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from benchmarks._common import base_parser, machine_info, md_table, write_results

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
# Paper, Tab. "Ablation on NFE": success % of the final checkpoint (3000 epochs) over 5,000 scenes per cell.
PAPER_NFE: dict[int, dict[str, float]] = {
    1: {"door": 34.2, "hammer": 91.5, "pen": 33.4},
    2: {"door": 37.4, "hammer": 100.0, "pen": 37.2},
    5: {"door": 37.7, "hammer": 100.0, "pen": 35.5},
    10: {"door": 36.8, "hammer": 100.0, "pen": 37.3},
}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval (as fractions) of a binomial rate with `successes` out of `n` trials."""
    if n <= 0:
        raise ValueError(f"a rate needs at least one episode, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def successes_of(eval_info: dict) -> tuple[int, int]:
    """(successes, episodes) from lerobot-eval's eval_info.json."""
    overall = eval_info["overall"]
    n = int(overall["n_episodes"])
    return int(round(float(overall["pc_success"]) * n / 100.0)), n


DDIM_VARIANTS = ("textbook", "legacy")


def cell_dir(work: Path, asked: dict) -> Path:
    """The folder of one cell under `work`: readable path parts, then a digest of everything the cell was asked with,
    so the same question always finds the same folder and a different one never does."""
    digest = hashlib.sha256(json.dumps(asked, sort_keys=True).encode()).hexdigest()[:12]
    return work / asked["task"] / asked["ddim_variant"] / f"nfe{asked['nfe']}" / digest


def evaluate(
    ckpt: Path,
    env_type: str,
    task: str,
    nfe: int,
    episodes: int,
    batch_size: int,
    seed: int,
    device: str,
    work: Path,
    ddim_variant: str = "textbook",
) -> dict:
    """One stock lerobot-eval run; returns {successes, episodes, rate, ci_low, ci_high, seconds}.

    The run lives in :func:`cell_dir` under `work`; a cell finished before with the same arguments (its
    ``cell.json``) is returned without running again.
    """
    asked = {
        "checkpoint": str(Path(ckpt).resolve()),
        "env_type": env_type,
        "task": task,
        "nfe": nfe,
        "episodes": episodes,
        "seed": seed,
        "device": device,
        "ddim_variant": ddim_variant,
    }
    out = cell_dir(work, asked)
    done = out / "cell.json"
    if done.is_file():
        cell = json.loads(done.read_text())
        if cell.get("asked") == asked:
            return cell["result"]
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={ckpt}",
        f"--policy.device={device}",
        f"--policy.num_inference_steps={nfe}",
        f"--policy.ddim_variant={ddim_variant}",
        f"--env.type={env_type}",
        f"--env.task={task}",
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={batch_size}",
        "--eval.use_async_envs=false",
        f"--seed={seed}",
        f"--output_dir={out}",
    ]
    if env_type.endswith("_pointcloud"):
        cmd.append("--env.use_pixels=false")  # the point-cloud policy reads no image
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    log = out.with_suffix(".log")
    start = time.perf_counter()
    with log.open("w") as f:
        result = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"lerobot-eval failed ({result.returncode}) for {task} at NFE {nfe}: see {log}")
    k, n = successes_of(json.loads((out / "eval_info.json").read_text()))
    lo, hi = wilson_interval(k, n)
    result = {"successes": k, "episodes": n, "rate": k / n, "ci_low": lo, "ci_high": hi, "seconds": seconds}
    partial = done.with_suffix(".partial")
    partial.write_text(json.dumps({"asked": asked, "result": result}, indent=1))
    partial.replace(done)  # whole or absent, never half-written
    return result


def _paper(task: str, k: int) -> str:
    value = PAPER_NFE.get(k, {}).get(task.removeprefix("adroit-"))
    return "-" if value is None else f"{value:.1f}"


def table(results: dict[str, dict[str, dict[int, dict]]], nfes: list[int], variants: list[str]) -> str:
    """One row per NFE; per task and DDIM variant our 'rate% [lo, hi]' (percent, 95% Wilson), then the paper's rate;
    an average over the tasks per variant. ``results[task][variant][nfe]``."""
    tasks = list(results)
    rows = []
    for k in nfes:
        cells = []
        for task in tasks:
            for v in variants:
                r = results[task].get(v, {}).get(k)
                cells.append(
                    "not run"
                    if r is None
                    else f"{100 * r['rate']:.1f}% [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"
                )
            cells.append(_paper(task, k))
        for v in variants:
            rates = [results[t][v][k]["rate"] for t in tasks if k in results[t].get(v, {})]
            cells.append(f"{100 * sum(rates) / len(rates):.1f}%" if len(rates) == len(tasks) else "-")
        rows.append([str(k), *cells])
    headers = (
        ["NFE"]
        + [h for t in tasks for h in [*(f"{t}, {v}" for v in variants), f"{t} (paper)"]]
        + [f"avg, {v}" for v in variants]
    )
    return md_table(headers, rows)


def parse_runs(values: list[str]) -> dict[str, Path]:
    runs: dict[str, Path] = {}
    for v in values:
        task, sep, path = v.partition("=")
        if not sep or not task or not path:
            raise SystemExit(f"--run takes TASK=CHECKPOINT_DIR, got {v!r}")
        ckpt = Path(path)
        if not (ckpt / "config.json").is_file():
            raise SystemExit(f"--run {task}: {ckpt} is not a checkpoint directory (no config.json)")
        runs[task] = ckpt
    if not runs:
        raise SystemExit("give at least one --run TASK=CHECKPOINT_DIR")
    return runs


def main() -> None:
    p = base_parser(__doc__.split("\n\n")[0], quick=False, threads=False)
    p.add_argument("--env-type", default="adroit_pointcloud", help="LeRobot env type (default adroit_pointcloud)")
    p.add_argument(
        "--run",
        action="append",
        default=[],
        metavar="TASK=CHECKPOINT_DIR",
        help="a task and its trained checkpoint (repeat per task)",
    )
    p.add_argument("--nfe", default="1,2,5,10", help="comma-separated numbers of DDIM steps (default 1,2,5,10)")
    p.add_argument(
        "--ddim-variants",
        default="textbook,legacy",
        help="comma-separated DDIM step variants, side by side (default textbook,legacy)",
    )
    p.add_argument("--note", default="", help="a sentence for the results header (e.g. how the checkpoints were made)")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per cell (paper: 5000)")
    p.add_argument("--batch-size", type=int, default=50, help="envs stepped together by lerobot-eval")
    p.add_argument(
        "--start-seed",
        type=int,
        default=100_000,
        help="first evaluation-stream seed (default 100000: far from lerobot-train's evaluations)",
    )
    p.add_argument("--work", type=Path, default=ROOT / "outputs" / "nfe", help="lerobot-eval output folders")
    args = p.parse_args()
    runs = parse_runs(args.run)
    nfes = sorted({int(x) for x in args.nfe.split(",") if x.strip()})
    if not nfes or nfes[0] < 1:
        raise SystemExit(f"--nfe needs positive step counts, got {args.nfe!r}")
    if args.episodes < 1 or args.batch_size < 1:
        raise SystemExit(f"--episodes and --batch-size must be positive, got {args.episodes}, {args.batch_size}")
    variants = [v.strip() for v in args.ddim_variants.split(",") if v.strip()]
    if not variants or any(v not in DDIM_VARIANTS for v in variants):
        raise SystemExit(f"--ddim-variants takes some of {DDIM_VARIANTS}, got {args.ddim_variants!r}")
    machine = machine_info(args.device)
    results: dict[str, dict[str, dict[int, dict]]] = {task: {v: {} for v in variants} for task in runs}

    def write() -> None:  # after every cell, so an interrupted study leaves its table so far ("not run" cells)
        body = (
            (args.note + "\n\n" if args.note else "")
            + f"Success of one checkpoint per task at each number of DDIM steps, with each DDIM step variant "
            f"(textbook: eta = 0 DDIM as diffusers >= 0.15 computes it, this package's default; legacy: diffusers "
            f"0.11.1's step, which the paper's code pins), {args.episodes} evaluation-stream episodes per cell (seeds "
            f"{args.start_seed}-{args.start_seed + args.episodes - 1}, the same scenes for every cell), stock "
            f"lerobot-eval; 95% Wilson intervals in brackets.\n\n" + table(results, nfes, variants)
        )
        write_results(
            args,
            "nfe",
            "NFE study",
            body,
            {"results": results, "env_type": args.env_type, "ddim_variants": variants},
            machine,
        )

    for task, ckpt in runs.items():
        for k in nfes:
            for v in variants:
                r = evaluate(
                    ckpt,
                    args.env_type,
                    task,
                    k,
                    args.episodes,
                    min(args.batch_size, args.episodes),
                    args.start_seed,
                    args.device,
                    args.work,
                    v,
                )
                results[task][v][k] = {**r, "checkpoint": str(ckpt)}
                print(
                    f"{task} {v} NFE {k}: {r['successes']}/{r['episodes']} (lerobot-eval took {r['seconds']:.0f} s)",
                    flush=True,
                )
                write()


if __name__ == "__main__":
    main()
