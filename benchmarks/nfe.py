"""NFE study (the paper's Tab. "Ablation on NFE"): one checkpoint per task at 1, 2, 5 and 10 DDIM steps.

For every task and every number of function evaluations (denoising steps) K, the stock `lerobot-eval` runs the
checkpoint with `--policy.num_inference_steps=K` on the same evaluation scenes (evaluation-stream seeds from
`--start-seed`, far from the seeds lerobot-train evaluates on during training), so the rates of one task are paired:
every K meets the same scenes. Each rate comes with its 95% Wilson score interval; the paper used 5,000 scenes per
cell on a GPU, which this script does with `--episodes 5000 --device cuda`.

    python -m benchmarks.nfe --env-type adroit_pointcloud \
        --run door=outputs/runs/door/checkpoints/last/pretrained_model --run hammer=... --run pen=... \
        --nfe 1,2,5,10 --episodes 200 --tag adroit

Results: benchmarks/results/nfe_<tag>.md and .json.
"""

from __future__ import annotations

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


def evaluate(ckpt: Path, env_type: str, task: str, nfe: int, episodes: int, batch_size: int, seed: int,
             device: str, out: Path) -> dict:
    """One stock lerobot-eval run; returns {successes, episodes, rate, ci_low, ci_high, seconds}."""
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", f"--policy.device={device}",
           f"--policy.num_inference_steps={nfe}", f"--env.type={env_type}", f"--env.task={task}",
           f"--eval.n_episodes={episodes}", f"--eval.batch_size={batch_size}", "--eval.use_async_envs=false",
           f"--seed={seed}", f"--output_dir={out}"]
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
    return {"successes": k, "episodes": n, "rate": k / n, "ci_low": lo, "ci_high": hi, "seconds": seconds}


def _paper(task: str, k: int) -> str:
    value = PAPER_NFE.get(k, {}).get(task.removeprefix("adroit-"))
    return "-" if value is None else f"{value:.1f}"


def table(results: dict[str, dict[int, dict]], nfes: list[int]) -> str:
    """One row per NFE; per task our 'rate% [lo, hi]' (percent, 95% Wilson) and the paper's rate."""
    tasks = list(results)
    rows = []
    for k in nfes:
        cells = []
        for task in tasks:
            r = results[task].get(k)
            cells.append("not run" if r is None else
                         f"{100 * r['rate']:.1f}% [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]")
            cells.append(_paper(task, k))
        rates = [results[t][k]["rate"] for t in tasks if k in results[t]]
        avg = f"{100 * sum(rates) / len(rates):.1f}%" if len(rates) == len(tasks) else "-"
        rows.append([str(k), *cells, avg])
    headers = ["NFE"] + [h for t in tasks for h in (f"{t} (ours)", f"{t} (paper)")] + ["avg (ours)"]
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
    p = base_parser(__doc__.split("\n\n")[0])
    p.add_argument("--env-type", default="adroit_pointcloud", help="LeRobot env type (default adroit_pointcloud)")
    p.add_argument("--run", action="append", default=[], metavar="TASK=CHECKPOINT_DIR",
                   help="a task and its trained checkpoint (repeat per task)")
    p.add_argument("--nfe", default="1,2,5,10", help="comma-separated numbers of DDIM steps (default 1,2,5,10)")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per cell (paper: 5000)")
    p.add_argument("--batch-size", type=int, default=50, help="envs stepped together by lerobot-eval")
    p.add_argument("--start-seed", type=int, default=100_000,
                   help="first evaluation-stream seed (default 100000: far from lerobot-train's evaluations)")
    p.add_argument("--work", type=Path, default=ROOT / "outputs" / "nfe", help="lerobot-eval output folders")
    args = p.parse_args()
    runs = parse_runs(args.run)
    nfes = sorted({int(x) for x in args.nfe.split(",") if x.strip()})
    if not nfes or nfes[0] < 1:
        raise SystemExit(f"--nfe needs positive step counts, got {args.nfe!r}")
    if args.episodes < 1 or args.batch_size < 1:
        raise SystemExit(f"--episodes and --batch-size must be positive, got {args.episodes}, {args.batch_size}")
    machine = machine_info(args.device)
    results: dict[str, dict[int, dict]] = {task: {} for task in runs}
    for task, ckpt in runs.items():
        for k in nfes:
            out = args.work / (args.tag or args.device) / task / f"nfe{k}"
            r = evaluate(ckpt, args.env_type, task, k, args.episodes, min(args.batch_size, args.episodes),
                         args.start_seed, args.device, out)
            results[task][k] = {**r, "checkpoint": str(ckpt)}
            print(f"{task} NFE {k}: {r['successes']}/{r['episodes']} in {r['seconds']:.0f} s", flush=True)
    body = (
        f"Success of one checkpoint per task at each number of DDIM steps, {args.episodes} evaluation-stream "
        f"episodes per cell (seeds {args.start_seed}-{args.start_seed + args.episodes - 1}, the same scenes for every "
        f"NFE), stock lerobot-eval; 95% Wilson intervals in brackets.\n\n" + table(results, nfes)
    )
    write_results(args, "nfe", "NFE study", body, {"results": results, "env_type": args.env_type}, machine)


if __name__ == "__main__":
    main()
