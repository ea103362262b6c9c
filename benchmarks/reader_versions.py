"""Milliseconds per training sample through the dataset readers of LeRobot 0.6 and 0.7, each stock and with PocketDP3's.

One run measures them all: the dataset is written once (``dataloading.write_dataset``: 10 episodes x 200 frames,
pointcloud (512, 3), state (9,), action (4,)), then this script runs itself under each given Python (one per LeRobot
install, each with this checkout's ``src`` on ``PYTHONPATH``) with ``--measure``, once with LeRobot's reader and once
with ``lerobot_pocketdp3.fast_loading``, ``--rounds`` times in turn (so that a load from other processes falls on
both alike). Each reads PocketDP3's training windows (2 observation steps, horizon 16) through a ``DataLoader``
with LeRobot's ``EpisodeAwareSampler`` as lerobot-train does, at ``num_workers`` 0, and times every batch in wall
time and in the process's CPU time (``time.process_time``, all its threads). The first batch (the fast reader
extracts its arrays there and, on a batched reader, checks it against LeRobot's; LeRobot opens its column views) is
timed apart from the steady batches; ms per sample is the median over the steady batches, then over the rounds.
The load average of the machine at the start and the end is written beside the numbers.

    python -m benchmarks.reader_versions --python <0.7 venv>/bin/python <0.6 venv>/bin/python [--quick]
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks._common import base_parser, fmt, machine_info, md_table, setup, write_results  # noqa: E402

REPO_ID = "local/pocketdp3_bench"
SRC = Path(__file__).resolve().parents[1] / "src"


def measure(root: Path, reader: str, batch_size: int, n_batches: int) -> dict:
    """In this process's LeRobot: wall and CPU seconds of the first and the steady batches with `reader` ('lerobot'
    or 'fast')."""
    from benchmarks._common import pocketdp3_config
    from benchmarks.dataloading import _lerobot_version, make_loader, open_dataset, use_reader
    from lerobot_pocketdp3.fast_loading import is_enabled

    config = pocketdp3_config()
    use_reader(reader)  # before the dataset is opened (its windows come from the config, which honours the choice)
    ds, _ = open_dataset(root, REPO_ID, config)
    assert is_enabled() is (reader == "fast")
    loader = iter(make_loader(ds, config, batch_size, 0, torch.device("cpu")))
    wall, cpu = [], []
    for _ in range(n_batches + 1):
        start, start_cpu = time.perf_counter(), time.process_time()
        batch = next(loader)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    assert batch["observation.pointcloud"].shape == (batch_size, 2, 512, 3)
    state = getattr(ds.reader, "_pocketdp3_marker", None)
    if reader == "fast" and getattr(state, "use_lerobots", False):
        raise SystemExit("the fast reader fell back to LeRobot's on this dataset (see its warning)")
    return {
        "lerobot": _lerobot_version(),
        "reader": reader,
        "batch_size": batch_size,
        "first_batch_ms_per_sample": wall[0] / batch_size * 1e3,
        "ms_per_sample": statistics.median(t / batch_size * 1e3 for t in wall[1:]),
        "cpu_ms_per_sample": statistics.median(t / batch_size * 1e3 for t in cpu[1:]),
        "steady_ms_per_sample": [t / batch_size * 1e3 for t in wall[1:]],
        "steady_cpu_ms_per_sample": [t / batch_size * 1e3 for t in cpu[1:]],
    }


def _run_measure(python: str, root: Path, reader: str, args) -> dict:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]),
        "HF_HUB_OFFLINE": "1",
    }
    cmd = [
        python,
        "-m",
        "benchmarks.reader_versions",
        "--measure",
        str(root),
        "--reader",
        reader,
        "--batch-size",
        str(args.batch_size),
        "--batches",
        str(args.batches),
        "--threads",
        str(args.threads),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=SRC.parent, timeout=1800)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--python", nargs="+", default=[], help="Pythons with LeRobot installed, one per version")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--batches", type=int, default=3, help="steady batches after the first, per reader")
    parser.add_argument("--rounds", type=int, default=2, help="times each Python and reader are measured, in turn")
    parser.add_argument("--measure", type=Path, default=None, help=argparse_hidden())
    parser.add_argument("--reader", default=None, choices=["lerobot", "fast"], help=argparse_hidden())
    args = parser.parse_args()
    if args.quick:
        args.batch_size, args.batches, args.rounds = 32, 2, 1
    setup(args)
    if args.measure is not None:
        print(json.dumps(measure(args.measure, args.reader or "lerobot", args.batch_size, args.batches)))
        return
    if not args.python:
        raise SystemExit("name at least one --python (one per LeRobot install to compare)")
    from benchmarks.dataloading import write_dataset
    from lerobot_pocketdp3.precision import describe_device

    load_start = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="pocketdp3_readers_"))
    try:
        root = tmp / "data"
        write_dataset(root, n_episodes=10, episode_len=200, with_image=False)
        runs: dict[tuple[str, str], list[dict]] = {}
        for _ in range(args.rounds):
            for python in args.python:
                for reader in ("lerobot", "fast"):
                    runs.setdefault((python, reader), []).append(_run_measure(python, root, reader, args))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load_end = os.getloadavg()
    results = [
        {
            **rounds[-1],
            "python": python,
            "ms_per_sample": statistics.median(r["ms_per_sample"] for r in rounds),
            "cpu_ms_per_sample": statistics.median(r["cpu_ms_per_sample"] for r in rounds),
            "first_batch_ms_per_sample": statistics.median(r["first_batch_ms_per_sample"] for r in rounds),
            "rounds": rounds,
        }
        for (python, reader), rounds in runs.items()
    ]
    stock = {r["python"]: r for r in results if r["reader"] == "lerobot"}
    rows = [
        [
            f"LeRobot {r['lerobot']}",
            "LeRobot's" if r["reader"] == "lerobot" else "PocketDP3's fast_loading",
            fmt(r["ms_per_sample"], 2),
            fmt(r["cpu_ms_per_sample"], 2),
            fmt(r["first_batch_ms_per_sample"], 2),
            f"{1e3 / r['ms_per_sample']:.0f}",
            f"{stock[r['python']]['ms_per_sample'] / r['ms_per_sample']:.1f}x",
        ]
        for r in results
    ]
    fastest = min(results, key=lambda r: r["ms_per_sample"])
    body = (
        f"CPU: {describe_device('cpu')}; batch {args.batch_size}, num_workers 0, {args.batches} steady batches "
        f"per reader after the first, {args.rounds} round(s) in turn. Load average (1, 5, 15 min) at the start "
        f"{', '.join(f'{x:.2f}' for x in load_start)}, at the end {', '.join(f'{x:.2f}' for x in load_end)} "
        f"on {os.cpu_count()} logical CPUs: above the CPU count, other processes shared the cores and the wall "
        "times are inflated (CPU time counts this process's only).\n\n"
        + md_table(
            [
                "LeRobot",
                "reader",
                "ms/sample (wall, steady)",
                "ms/sample (CPU, steady)",
                "ms/sample (first batch, wall)",
                "samples/s (wall)",
                "vs LeRobot's reader",
            ],
            rows,
        )
        + f"\n\nFastest: LeRobot {fastest['lerobot']} with "
        + ("LeRobot's reader" if fastest["reader"] == "lerobot" else "PocketDP3's fast_loading")
        + "."
    )
    write_results(
        args,
        "reader_versions",
        "Dataset readers of LeRobot 0.6 and 0.7, stock and PocketDP3's (ms per training sample)",
        body,
        {"cpu": describe_device("cpu"), "load_average": [load_start, load_end], "results": results},
        machine_info("cpu"),
    )


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    main()
