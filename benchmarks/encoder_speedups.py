"""Candidate speedups of PocketDP3's training step that keep the function identical, measured side by side.

The point encoder's per-point MLP over (B * 2 * 512) points dominates a training step. Each candidate is
applied to a copy of the same policy in this process only (src/ is untouched), checked to give the same
loss and the same gradients on the same batch and noise, then timed interleaved with the baseline
(training step = forward + backward + AdamW step, batch 128, tiny, fp32 and bf16 autocast).

Candidates (the baseline is the current code: since issue 12 it backpropagates through the max-pool's winning
points only, see ``benchmarks/speed.py``, which compares it with the code before; before that, since commit
d441258, it pooled all points with ``torch.max``):
- ``amax``: the earlier pooling, ``x.amax(dim=-2)``, kept for the record. Same forward; its backward
  builds a (B*T, N, 256) equality mask to spread the gradient over ties, where ``torch.max`` scatters it
  to the arg-max point through the saved indices (they differ only on exact ties of positive activations).
- ``relu_inplace``: ReLU(inplace=True) in the per-point MLP (fewer (B*T, N, C) buffers).
- ``compile``: ``torch.compile`` of the point encoder (fuses LayerNorm + ReLU); only with ``--compile``.

    python -m benchmarks.encoder_speedups [--device cuda] [--quick] [--compile]
"""

from __future__ import annotations

import copy
import statistics
import sys
import time
import types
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


def _forward_amax(self, points):
    features = self.point_mlp(points)  # (B, N, C)
    return self.projection(features.amax(dim=-2))


def _relu_inplace(policy) -> None:
    for m in policy.model.obs_encoder.pointcloud.point_mlp:
        if isinstance(m, torch.nn.ReLU):
            m.inplace = True


def make_variants(policy, with_compile: bool) -> dict:
    variants = {"baseline": policy}
    p = copy.deepcopy(policy)
    enc = p.model.obs_encoder.pointcloud
    enc.forward = types.MethodType(_forward_amax, enc)
    variants["amax"] = p
    p = copy.deepcopy(policy)
    _relu_inplace(p)
    variants["relu_inplace"] = p
    if with_compile:
        p = copy.deepcopy(policy)
        p.model.obs_encoder.pointcloud.compile()
        variants["compile"] = p
    return variants


def loss_and_grads(policy, batch, dtype, device):
    g = torch.Generator(device=device).manual_seed(123)
    with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
        loss, _ = policy.forward(batch, generator=g)
    loss.backward()
    grads = [p.grad.detach().clone() for p in policy.model.parameters()]
    policy.model.zero_grad(set_to_none=True)
    return loss.detach(), grads


def train_step(policy, opt, batch, dtype, device) -> None:
    with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
        loss, _ = policy.forward(batch)
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)


def main() -> None:
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--compile", action="store_true", help="also try torch.compile of the point encoder")
    parser.add_argument("--batch-size", type=int, default=128)
    args = parser.parse_args()
    device = setup(args)
    machine = machine_info(device)
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    rounds = 2 if args.quick else 4
    per_round = 1 if args.quick else 2
    torch.manual_seed(0)
    base = PocketDP3Policy(pocketdp3_config("tiny", device=str(device))).to(device).train()
    batch = synthetic_batch(args.batch_size, device)
    rows, data = [], {"batch_size": args.batch_size, "results": {}}
    for precision, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
        variants = make_variants(base, args.compile)
        ref_loss, ref_grads = loss_and_grads(base, batch, dtype, device)
        same = {}
        for name, pol in variants.items():
            loss, grads = loss_and_grads(pol, batch, dtype, device)
            tol = {"atol": 1e-6, "rtol": 1e-5} if dtype is None else {"atol": 1e-3, "rtol": 1e-2}
            same[name] = bool(torch.equal(loss, ref_loss) or torch.allclose(loss, ref_loss, **tol)) and all(
                torch.allclose(a, b, **tol) for a, b in zip(grads, ref_grads, strict=True)
            )
        opts = {
            n: torch.optim.AdamW(p.model.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-8)
            for n, p in variants.items()
        }

        def step(name, variants=variants, opts=opts, dtype=dtype):
            train_step(variants[name], opts[name], batch, dtype, device)

        for name in variants:  # warm-up (and compilation)
            step(name)
            step(name)
        times = {n: [] for n in variants}
        for _ in range(rounds):
            for name in variants:
                for _ in range(per_round):
                    t0 = time.perf_counter()
                    step(name)
                    sync(device)
                    times[name].append(time.perf_counter() - t0)
        base_med = statistics.median(times["baseline"])
        for name in variants:
            med = statistics.median(times[name])
            data["results"][f"{precision}_{name}"] = {
                "median_step_ms": 1000 * med,
                "n": len(times[name]),
                "same_function": same[name],
                "samples_per_s": args.batch_size / med,
            }
            rows.append(
                [
                    name,
                    precision,
                    fmt(1000 * med),
                    fmt(args.batch_size / med, 1),
                    f"{base_med / med:.2f}x",
                    "yes" if same[name] else "NO",
                    len(times[name]),
                ]
            )
    table = md_table(
        [
            "Candidate",
            "Precision",
            "Step median (ms)",
            "Samples/s",
            "Speedup vs baseline",
            "Same loss and gradients",
            "Steps timed",
        ],
        rows,
    )
    body = (
        f"PocketDP3-tiny, batch {args.batch_size}, synthetic normalised MetaWorld-shaped batch; steps of "
        f"all candidates interleaved over {rounds} rounds in one process. 'Same' = loss and every gradient "
        "allclose to the baseline's for the same batch and noise (fp32: atol 1e-6, rtol 1e-5; bf16: atol "
        "1e-3, rtol 1e-2).\n\n" + table
    )
    write_results(
        args, "encoder_speedups", "Candidate speedups of the training step", body, data, machine, per_cpu_class=True
    )


if __name__ == "__main__":
    main()
