"""What the NaN/inf input checks cost in a training step: checked on every step against the default (the first
two batches of a run only).

One step = policy forward (input checks, loss) + backward + AdamW step + EMA update (`policy.update()`), as in
lerobot-train's `update_policy`, on a synthetic normalised batch of MetaWorld shapes (pointcloud (B, 2, 512, 3),
state (B, 2, 9), action (B, 16, 4)), in the precision the demo trains in here (bf16 autocast where native, else
fp32). The two settings alternate in blocks within one process, so machine-speed drift hits both alike; the ratio
is the number to read. On a CPU the check is only compute (a host "sync" is free); on a GPU each checked step also
waits for the device to catch up.

    python -m benchmarks.finite_checks [--device cuda] [--quick]
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks._common import (  # noqa: E402
    base_parser,
    fmt,
    machine_info,
    md_table,
    pocketdp3_config,
    setup,
    sync,
    write_results,
)
from benchmarks.train_throughput import synthetic_batch  # noqa: E402
from lerobot_pocketdp3.precision import bf16_is_native, precision_name  # noqa: E402


def main() -> None:
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--blocks", type=int, default=6, help="alternating blocks per setting")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per block")
    args = parser.parse_args()
    device = setup(args)
    amp = bf16_is_native(device)  # the precision lerobot-train gets for PocketDP3 here
    if args.quick:
        args.blocks, args.steps = 2, 3
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    policies, optims = {}, {}
    for every in (False, True):
        torch.manual_seed(0)
        policy = PocketDP3Policy(pocketdp3_config(device=str(device), check_finite_every_step=every)).to(device)
        policies[every] = policy.train()
        optims[every] = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-8)
    batch = synthetic_batch(args.batch_size, device)

    def step(every: bool) -> None:
        policy, opt = policies[every], optims[every]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            loss, _ = policy.forward(batch)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        policy.update()

    for every in (False, True):  # warm-up, past the two checked first batches of the default
        for _ in range(3):
            step(every)
    sync(device)
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.blocks):
        for every in (False, True):
            for _ in range(args.steps):
                sync(device)
                t = time.perf_counter()
                step(every)
                sync(device)
                times[every].append(time.perf_counter() - t)
    med = {k: 1000 * statistics.median(v) for k, v in times.items()}
    rows = [
        ["first 2 batches (default)", fmt(med[False]), "1.00"],
        ["every step (`check_finite_every_step=true`)", fmt(med[True]), fmt(med[True] / med[False], 3)],
    ]
    body = md_table(["NaN/inf checks", "ms per training step (median)", "ratio"], rows)
    body += (
        f"\n\nBatch {args.batch_size}, {precision_name(amp)}, {args.blocks} x {args.steps} steps per setting, "
        "alternating blocks."
    )
    write_results(
        args,
        "finite_checks",
        "Cost of the NaN/inf input checks in a training step",
        body,
        {
            "median_ms": {"default": med[False], "every_step": med[True]},
            "ratio": med[True] / med[False],
            "batch_size": args.batch_size,
            "steps": {k: len(v) for k, v in times.items()},
        },
        machine_info(device),
        per_cpu_class=True,
    )


if __name__ == "__main__":
    main()
