"""The working tree's training-step settings side by side, alternating step by step in one process.

On a machine whose speed drifts (a shared host: other tenants, frequency changes), rows of `benchmarks/speed.py`
that run one after the other can differ by more than the change being measured. Here every setting is a policy of
its own in this process, on the same seeded weights and the same synthetic batch, and the settings take turns a
few steps at a time over many rounds, so that drift hits each of them alike; each is reported against the default
of the same run. PocketDP3-tiny, the optimizer as lerobot-train builds it, in the precision PocketDP3 chooses for
the hardware (``--amp auto``). Settings (the CPU ones only on a CPU):

- ``default``: the config's defaults;
- ``winners recomputed``: the winners-only backward recomputing the winning points with autograd
  (``PointCloudEncoder.reuse_search_activations = False``) instead of backpropagating from the search's activations
  (in float32; under bf16 autocast the default recomputes them too, so there the two are the same code);
- ``compiled winner search``: ``--policy.pointnet_winner_search=compile`` (compiled in the warm-up steps);
- ``dense backward``: ``--policy.pointnet_winners_backward=false``;
- with ``--baseline-rev REV``, ``baseline (REV)``: the default of the package as it was at that git revision
  (``benchmarks/revision.py``), in a worker process of its own that takes its turn like the others (only one
  process steps at a time).

    python -m benchmarks.step_settings [--batch-sizes 64 128] [--rounds 10] [--steps-per-round 3] [--baseline-rev REV]
        [--quick]

``--quick`` (a smoke test) takes 2 rounds of 1 step whatever the counts given.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import base_parser, fmt, machine_info, md_table, setup, summarize, write_results  # noqa: E402
from benchmarks.revision import RevisionError, Worker  # noqa: E402

DEFAULT = "default"
SETTINGS: dict[str, dict] = {
    DEFAULT: {},
    "winners recomputed": {"recompute_winners": True},
    "eager winner search": {"winner_search": "eager"},
    "compiled winner search": {"winner_search": "compile"},
    "dense backward": {"dense": True},
}
CPU_ONLY = ("winners recomputed", "eager winner search", "compiled winner search")


def measure(
    batch_size: int,
    device: str,
    amp: bool,
    rounds: int,
    per_round: int,
    warmup: int,
    baseline: Worker | None = None,
    threads: int | None = None,
) -> dict[str, list]:
    """Seconds of each timed step, per setting: `warmup` steps each, then `rounds` rounds of `per_round` steps per
    setting in turn. `baseline`: a worker (set up with `threads`) whose revision's default takes its turn too, as
    ``baseline (<revision>)``."""
    from benchmarks.speed import TrainingImpl

    names = [n for n in SETTINGS if device == "cpu" or n not in CPU_ONLY]
    with tempfile.TemporaryDirectory(prefix="step-settings-") as tmp:
        weights = str(Path(tmp) / "tiny.pt")
        impls = {n: TrainingImpl(batch_size, device, amp, weights, **SETTINGS[n]) for n in names}
        if baseline is not None:
            baseline.call("benchmarks.speed:worker_setup", threads=threads, device=device)
            remote = baseline.new(
                "benchmarks.speed:TrainingImpl", batch_size=batch_size, device=device, amp=amp, weights=weights
            )
            if not remote.call("info")["same_weights"]:
                raise RuntimeError(f"the baseline {baseline.label} could not load the working tree's weights")
            impls[baseline_name(baseline)] = _RemoteSteps(remote)
        for impl in impls.values():
            impl.steps(warmup)
        times: dict[str, list] = {n: [] for n in impls}
        for _ in range(rounds):
            for name, impl in impls.items():
                times[name] += impl.steps(per_round)
    return times


class _RemoteSteps:
    """A worker's TrainingImpl, stepped as the in-process ones are."""

    def __init__(self, remote):
        self.remote = remote

    def steps(self, n: int) -> list[float]:
        return self.remote.call("steps", n=n)


def baseline_name(worker: Worker) -> str:
    """The baseline setting's name in the results: ``baseline (<short revision>)``."""
    return f"baseline ({worker.label})"


def main() -> None:
    from lerobot_pocketdp3.precision import precision_name, resolve_use_amp

    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--steps-per-round", type=int, default=3)
    parser.add_argument("--amp", default="auto", help="bf16 autocast: auto (where bf16 is native), true or false")
    parser.add_argument(
        "--baseline-rev", default=None, help="a git revision whose default takes its turn as one more setting"
    )
    args = parser.parse_args()
    for name in ("rounds", "steps_per_round"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if any(bs < 1 for bs in args.batch_sizes):
        parser.error(f"batch sizes must be >= 1, got {args.batch_sizes}")
    device = setup(args)
    amp = resolve_use_amp(args.amp, device)
    machine = machine_info(device)
    machine["precision"] = precision_name(amp)
    rounds, per_round, warmup = (2, 1, 1) if args.quick else (args.rounds, args.steps_per_round, 3)

    try:
        baseline = Worker(args.baseline_rev) if args.baseline_rev else None
    except RevisionError as e:
        parser.error(str(e))
    rows, data = [], {}
    try:
        for bs in args.batch_sizes:
            data_bs, rows_bs = _rows(
                bs, measure(bs, args.device, amp, rounds, per_round, warmup, baseline, args.threads)
            )
            data.update(data_bs)
            rows += rows_bs
    finally:
        if baseline is not None:
            baseline.close()
    body = (
        f"{rounds} rounds of {per_round} steps per setting in turn, after {warmup} warm-up steps each; "
        f"PocketDP3-tiny, {precision_name(amp)}, synthetic batches."
        + (
            f" Baseline: revision {baseline.revision['short']} ({baseline.revision['subject']}), its default in a "
            "worker process of its own."
            if baseline is not None
            else ""
        )
        + "\n\n"
        + md_table(
            ["Setting", "Batch", "Step median (ms)", "Step min (ms)", "Samples/s", "vs default", "Steps timed"], rows
        )
    )
    write_results(args, "step_settings", "Training-step settings, alternating", body, data, machine, per_cpu_class=True)


def _rows(bs: int, times: dict[str, list]) -> tuple[dict, list]:
    """One batch size's results: JSON entries and table rows, each setting against the default."""
    rows, data = [], {}
    base = statistics.median(times[DEFAULT])
    for name, ts in times.items():
        med = statistics.median(ts)
        data[f"bs{bs}_{name}"] = {
            "batch_size": bs,
            "setting": name,
            "step": summarize(ts),
            "samples_per_s": bs / med,
            "vs_default": base / med,
        }
        rows.append([name, bs, fmt(1000 * med), fmt(1000 * min(ts)), fmt(bs / med, 1), f"{base / med:.2f}x", len(ts)])
    return data, rows


if __name__ == "__main__":
    main()
