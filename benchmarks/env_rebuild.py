"""What an evaluation during training spends building its envs: new simulators every time against kept ones.

lerobot-train builds a new batch of envs for every evaluation (``make_env``, then ``close_envs`` after it). Each env
builds its simulator and its MuJoCo renderer on its first reset. A closed env now leaves its simulator to the next
env of the same settings in the process (``lerobot_pocketdp3.envs.base``); ``close_idle_simulations()`` before a
build gives the old behaviour, so both sides run the same code in the same process, alternating round by round.
Timed: LeRobot's ``make_env`` of ``--envs`` envs, the batch's seeded reset (where the simulators are built) and its
close, the way an evaluation starts and ends. The steps in between are the same either way and are not timed.

    python -m benchmarks.env_rebuild [--tasks push-v3,adroit-door] [--envs 20] [--rounds 3] [--quick]
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import base_parser, fmt, machine_info, md_table, write_results  # noqa: E402


def _rss_mib() -> float:
    """This process's resident memory (Linux /proc; NaN elsewhere)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except OSError:
        return float("nan")
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def build_reset_close(task: str, n_envs: int, kept: bool) -> float:
    """Seconds for one evaluation's env batch of ``task``: built, reset to its scenes and closed."""
    from lerobot.envs import make_env
    from lerobot.envs.configs import EnvConfig

    from lerobot_pocketdp3.envs import env_type_for
    from lerobot_pocketdp3.envs.base import close_idle_simulations

    cfg = EnvConfig.get_choice_class(env_type_for(task))(task=task, use_pixels=False)
    if not kept:
        close_idle_simulations()
    t0 = time.perf_counter()
    envs = make_env(cfg, n_envs=n_envs, use_async_envs=False)
    for vec in (v for group in envs.values() for v in group.values()):
        vec.reset(seed=list(range(1000, 1000 + n_envs)))
        vec.close()
    return time.perf_counter() - t0


def main() -> None:
    parser = base_parser(__doc__.splitlines()[0], threads=False)
    parser.add_argument("--tasks", default="push-v3,adroit-door", help="comma-separated tasks (both suites)")
    parser.add_argument("--envs", type=int, default=20, help="envs per batch (lerobot-train's --eval.batch_size)")
    parser.add_argument("--rounds", type=int, default=3, help="timed batches per side and task, alternating")
    args = parser.parse_args()
    if args.envs <= 0 or args.rounds <= 0:
        raise SystemExit(f"--envs and --rounds must be positive, got {args.envs=} {args.rounds=}")
    os.environ.setdefault("MUJOCO_GL", "egl")  # this process renders headless unless told otherwise
    n_envs, rounds = (2, 1) if args.quick else (args.envs, args.rounds)
    machine = machine_info("cpu")
    from lerobot_pocketdp3.envs.base import close_idle_simulations

    rows, data = [], {"tasks": {}, "envs": n_envs, "rounds": rounds}
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        build_reset_close(task, n_envs, kept=False)  # warm-up: imports, and a batch to keep for the first kept round
        times = {"new": [], "kept": []}
        for _ in range(rounds):
            for side in ("new", "kept"):
                times[side].append(build_reset_close(task, n_envs, kept=side == "kept"))
        rss = _rss_mib()
        close_idle_simulations()
        new, kept = statistics.median(times["new"]), statistics.median(times["kept"])
        data["tasks"][task] = {"seconds": times, "rss_mib_with_kept": rss, "rss_mib_after_freeing": _rss_mib()}
        rows.append([task, fmt(new, 2), fmt(kept, 2), f"{kept / new:.2f}x", fmt(new - kept, 2), f"{rss:.0f}"])
    table = md_table(
        [
            "Task",
            "New simulators (s)",
            "Kept simulators (s)",
            "vs new",
            "Saved per evaluation (s)",
            "Process RSS with them kept (MiB)",
        ],
        rows,
    )
    body = (
        f"One evaluation's env batch: LeRobot's make_env of {n_envs} envs (pixels off), its seeded reset (where each "
        f"env builds or takes its simulator) and its close; medians of {rounds} rounds per side, the sides "
        "alternating in one process. New: the behaviour before kept simulators (each env builds its own). "
        "Kept: the simulators the previous batch left.\n\n" + table
    )
    write_results(args, "env_rebuild", "Env batches built for each evaluation", body, data, machine, per_cpu_class=True)


if __name__ == "__main__":
    main()
