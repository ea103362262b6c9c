"""Two ways to train from a depth camera, timed with the stock lerobot-train: on the fly vs converted points.

On the fly: ``lerobot-train --policy.depth_key=...`` on the depth dataset (LeRobot decodes every depth frame of
every training window from video, the depth step makes the points in the training preprocessor). Converted:
the same command on the dataset ``lerobot-pocketdp3-convert`` baked once. Same policy, batch, workers,
precision (PocketDP3's automatic choice); the time per optimizer step (LeRobot's own ``updt_s`` + ``data_s``,
averaged over the logged steps after the first log interval) is compared in the same run.

``python -m benchmarks.depth_training --depth-root D --depth-repo-id A --points-root P --points-repo-id B \\
    --box X0 Y0 Z0 X1 Y1 Z1``
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks._common import base_parser, fmt, machine_info, md_table, setup, write_results
from lerobot_pocketdp3.compat import precision_flags, tracker_flags
from lerobot_pocketdp3.precision import bf16_is_native, precision_name

KEY = "observation.images.corner2_depth"
LOG_RE = re.compile(r"step:(\S+) .*updt_s:([0-9.]+) data_s:([0-9.]+)")


def train_step_seconds(args, root: Path, repo_id: str, extra: list[str], out: Path) -> dict:
    bin_dir = Path(sys.executable).parent
    cmd = [
        str(bin_dir / "lerobot-train"),
        "--policy.type=pocketdp3",
        "--policy.device=" + args.device,
        "--policy.push_to_hub=false",
        *precision_flags(bf16_is_native(args.device), args.device),
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        f"--policy.depth_key={KEY}",
        f"--steps={args.steps}",
        f"--batch_size={args.batch_size}",
        f"--log_freq={args.log_freq}",
        f"--save_freq={10 * args.steps}",
        f"--num_workers={args.workers}",
        *tracker_flags(),
        f"--output_dir={out}",
        *extra,
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    if res.returncode != 0:
        raise SystemExit(f"lerobot-train failed:\n{res.stderr[-3000:]}")
    logs = [(m.group(1), float(m.group(2)), float(m.group(3))) for m in LOG_RE.finditer(res.stdout + res.stderr)]
    if len(logs) < 2:
        raise SystemExit(f"expected at least 2 log lines (raise --steps), got {len(logs)}")
    warm = logs[1:]  # the first interval holds the start-up
    updt = sum(u for _, u, _ in warm) / len(warm)
    data = sum(d for _, _, d in warm) / len(warm)
    return {"updt_s": updt, "data_s": data, "step_s": updt + data, "log_lines": len(logs)}


def main() -> None:
    p = base_parser(__doc__.split("\n")[0], quick=False)
    p.add_argument("--depth-root", type=Path, required=True)
    p.add_argument("--depth-repo-id", required=True)
    p.add_argument("--points-root", type=Path, required=True)
    p.add_argument("--points-repo-id", required=True)
    p.add_argument("--box", type=float, nargs=6, required=True)
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--log-freq", type=int, default=4)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=1)
    args = p.parse_args()
    device = setup(args)
    machine = machine_info(device)
    box = "[" + ",".join(str(v) for v in args.box) + "]"
    with tempfile.TemporaryDirectory() as tmp:
        fly = train_step_seconds(
            args, args.depth_root, args.depth_repo_id, [f"--policy.depth_box={box}"], Path(tmp) / "fly"
        )
        baked = train_step_seconds(args, args.points_root, args.points_repo_id, [], Path(tmp) / "baked")
    rows = [
        [
            "on the fly (depth video decoded, step in the preprocessor)",
            fmt(fly["data_s"], 3),
            fmt(fly["updt_s"], 3),
            f"**{fmt(fly['step_s'], 3)}**",
            fmt(args.batch_size / fly["step_s"], 1),
        ],
        [
            "converted once (points in the dataset)",
            fmt(baked["data_s"], 3),
            fmt(baked["updt_s"], 3),
            f"**{fmt(baked['step_s'], 3)}**",
            fmt(args.batch_size / baked["step_s"], 1),
        ],
    ]
    ratio = fly["step_s"] / baked["step_s"]
    precision = precision_name(bf16_is_native("cpu"))  # lerobot-train's automatic choice for PocketDP3
    body = (
        f"lerobot-train, PocketDP3-tiny, batch {args.batch_size}, {args.workers} worker(s), {precision}, "
        f"{args.steps} steps logged every {args.log_freq} (first interval dropped); depth 480 x 640.\n\n"
        + md_table(["training from", "data_s", "updt_s", "s per step", "samples/s"], rows)
        + f"\n\nConverted / on the fly: **{ratio:.1f}x** faster per optimizer step."
    )
    write_results(
        args,
        "depth_training",
        "Training from depth: on the fly vs converted",
        body,
        {"on_the_fly": fly, "converted": baked, "speedup": ratio},
        machine,
        per_cpu_class=True,
    )


if __name__ == "__main__":
    main()
