"""The GPU check: PocketDP3's CUDA paths in one run, one results file (``make gpu-check``, under 8 minutes on an H100).

1. **Exactness on the device**: the point encoder's winners-only backward (on CUDA the sync-free per-channel
   recomputation) against the dense path, fp32 and bf16 autocast; the compiled backend (Triton on CUDA, Inductor's
   C++ on a CPU) against eager on the same noise; a training step with no device-to-host sync after the first two
   batches, counted with ``torch.cuda.set_sync_debug_mode("warn")`` (CUDA only).
2. **Training throughput**, PocketDP3-tiny and -base and LeRobot's DiffusionPolicy (its defaults, ResNet-18 from
   random weights) in the same run, on synthetic MetaWorld-shaped batches, at batch 128 and 256, in the precision
   the hardware runs natively (bf16 autocast on a bf16 GPU).
3. **Batch-1 latency** at 2 DDIM steps (normalised observation -> action chunk, ``predict_action_chunk``), eager
   and compiled, beside the paper's 4.23 ms (tiny) and 4.80 ms (base) on an RTX 5880 Ada.

    python -m benchmarks.gpu_check                     # on a GPU machine: --device cuda is the default there
    python -m benchmarks.gpu_check --device cpu --dry-run --out /tmp/x   # a handful of steps (the test suite)

Exits non-zero when an exactness check fails, after writing the results file.
"""

from __future__ import annotations

import copy
import statistics
import sys
import time
import warnings
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks._common import (  # noqa: E402
    ACTION,
    base_parser,
    diffusion_config,
    fmt,
    machine_info,
    md_table,
    pocketdp3_config,
    setup,
    sync,
    time_calls,
    write_results,
)
from benchmarks.train_throughput import synthetic_batch  # noqa: E402

PAPER_LATENCY_MS = {"tiny": 4.23, "base": 4.80}  # paper, Tab. "Model size and inference latency", RTX 5880 Ada
# Gradient agreement of the winners-only backward with the dense path (relative norm of the difference per tensor):
# fp32 differs by summation order only; under bf16 autocast both are bf16 products over other row sets.
GRAD_TOLERANCE = {"fp32": 1e-4, "bf16": 5e-2}
COMPILE_TOLERANCE = 1e-4


def _policy(variant: str, device, **kwargs):
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    torch.manual_seed(0)
    policy = PocketDP3Policy(pocketdp3_config(variant, device=str(device), **kwargs)).to(device)
    with torch.no_grad():  # move every weight off its initialisation, so no gradient is trivially zero
        for p in policy.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy


def _loss_and_grads(policy, batch, amp: bool, device):
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
        loss, _ = policy.forward(batch, generator=torch.Generator(device).manual_seed(5))
    loss.backward()
    grads = {n: p.grad.detach().float().clone() for n, p in policy.model.named_parameters()}
    policy.model.zero_grad(set_to_none=True)
    return loss.item(), grads


def check_winners_backward(device, batch_size: int) -> list[dict]:
    """Winners-only backward against the dense path: loss and each gradient tensor, fp32 and bf16 autocast."""
    rows = []
    batch = synthetic_batch(batch_size, device)
    for precision in ("fp32", "bf16"):
        winners = _policy("tiny", device)
        dense = copy.deepcopy(winners)
        dense.model.obs_encoder.pointcloud.winners_backward = False
        loss_w, grads_w = _loss_and_grads(winners, batch, precision == "bf16", device)
        loss_d, grads_d = _loss_and_grads(dense, batch, precision == "bf16", device)
        worst = max(((grads_w[n] - g).norm() / g.norm().clamp_min(1e-12)).item() for n, g in grads_d.items())
        loss_gap = abs(loss_w - loss_d) / max(abs(loss_d), 1e-12)
        ok = worst <= GRAD_TOLERANCE[precision] and loss_gap <= 1e-5
        rows.append(
            {
                "check": f"winners-only backward vs dense, {precision}",
                "value": worst,
                "detail": f"worst tensor {worst:.2e} (tolerance {GRAD_TOLERANCE[precision]:.0e}), loss {loss_gap:.1e}",
                "ok": ok,
            }
        )
    return rows


def check_compiled_backend(device) -> dict:
    """The compiled backend's action chunk against eager's for the same noise (tiny, batch 1, 2 steps)."""
    eager = _policy("tiny", device).eval()
    compiled = copy.deepcopy(eager)
    compiled.config.inference_backend = "compile"
    obs = {k: v[:1] for k, v in synthetic_batch(1, device).items() if k != ACTION and k != "action_is_pad"}
    noise = torch.randn(1, eager.config.horizon, 4, generator=torch.Generator().manual_seed(1)).to(device)
    t0 = time.perf_counter()
    got = compiled.predict_action_chunk(obs, noise=noise)
    sync(device)
    compile_s = time.perf_counter() - t0
    want = eager.predict_action_chunk(obs, noise=noise)
    gap = (got - want).abs().max().item()
    return {
        "check": "compiled backend vs eager, fp32",
        "value": gap,
        "detail": f"max |difference| {gap:.1e} (tolerance {COMPILE_TOLERANCE:.0e}); first call {compile_s:.1f} s",
        "ok": gap <= COMPILE_TOLERANCE,
    }


def check_sync_free_training(device, batch_size: int, steps: int, amp: bool) -> dict:
    """Device-to-host syncs in training steps after the first two batches (whose NaN checks read back a value)."""
    if device.type != "cuda":
        return {
            "check": "training steps without a device-to-host sync",
            "value": None,
            "detail": "not applicable: CUDA only (set_sync_debug_mode)",
            "ok": True,
        }
    policy = _policy("tiny", device).train()
    opt = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    batch = synthetic_batch(batch_size, device)

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.model.parameters(), policy.config.optimizer_grad_clip_norm)
        opt.step()
        opt.zero_grad(set_to_none=True)
        policy.update()

    for _ in range(2):
        step()
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            for _ in range(steps):
                step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    syncs = [w for w in caught if "synchroniz" in str(w.message).lower()]
    where = str(syncs[0].message).splitlines()[0] if syncs else ""
    return {
        "check": "training steps without a device-to-host sync",
        "value": len(syncs),
        "detail": f"{len(syncs)} sync(s) in {steps} steps after the first two" + (f" ({where})" if where else ""),
        "ok": not syncs,
    }


def _median_s(fn, warmup: int, calls: int, device) -> float:
    return statistics.median(time_calls(fn, calls, warmup, device))


def training_throughput(device, batch_sizes, warmup: int, steps: int, amp: bool) -> list[dict]:
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    rows = []
    for bs in batch_sizes:
        for name in ("PocketDP3-tiny", "PocketDP3-base", "LeRobot DiffusionPolicy"):
            torch.manual_seed(0)
            if name.startswith("PocketDP3"):
                policy = _policy(name.split("-")[1], device).train()
                params = policy.get_optim_params()
                batch = synthetic_batch(bs, device)
            else:
                policy = DiffusionPolicy(diffusion_config(horizon=16, n_action_steps=8, device=str(device)))
                policy = policy.to(device).train()
                params = policy.parameters()
                batch = synthetic_batch(bs, device, image=True)
            opt = (
                torch.optim.AdamW(params, lr=1e-4)
                if not name.startswith("PocketDP3")
                else policy.config.get_optimizer_preset().build(params)
            )

            def step(policy=policy, opt=opt, batch=batch):
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                    loss = policy.forward(batch)[0]
                loss.backward()
                opt.step()
                opt.zero_grad(set_to_none=True)

            med = _median_s(step, warmup, steps, device)
            rows.append({"policy": name, "batch_size": bs, "step_ms": 1000 * med, "samples_per_s": bs / med})
            del policy, opt
    for row in rows:
        dp = next(r for r in rows if r["policy"] == "LeRobot DiffusionPolicy" and r["batch_size"] == row["batch_size"])
        row["vs_diffusion"] = row["samples_per_s"] / dp["samples_per_s"]
    return rows


def batch1_latency(device, calls: int, warmup: int, backends=("eager", "compile")) -> list[dict]:
    rows = []
    obs = {k: v[:1] for k, v in synthetic_batch(1, device).items() if k not in (ACTION, "action_is_pad")}
    for variant in ("tiny", "base"):
        for backend in backends:
            policy = _policy(variant, device, inference_backend=backend).eval()
            med = _median_s(lambda policy=policy: policy.predict_action_chunk(obs), warmup, calls, device)
            rows.append(
                {"variant": variant, "backend": backend, "ms": 1000 * med, "paper_ms": PAPER_LATENCY_MS[variant]}
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], quick=False)
    parser.set_defaults(device="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="a handful of steps at small batches: checks that every path runs, numbers meaningless",
    )
    args = parser.parse_args(argv)
    device = setup(args)
    machine = machine_info(device)
    from lerobot_pocketdp3.precision import bf16_is_native, describe_device, precision_name

    amp = bf16_is_native(device)
    dry = args.dry_run
    t_start = time.perf_counter()
    checks = check_winners_backward(device, 4 if dry else 64)
    checks.append(check_compiled_backend(device))
    checks.append(check_sync_free_training(device, 4 if dry else 128, 3 if dry else 20, amp))
    training = training_throughput(device, (2,) if dry else (128, 256), 0 if dry else 10, 1 if dry else 30, amp)
    # The dry run compiles once (the exactness check above); the compiled latency rows would only add compile time.
    latency = batch1_latency(device, 3 if dry else 200, 1 if dry else 30, ("eager",) if dry else ("eager", "compile"))
    elapsed = time.perf_counter() - t_start

    body = (
        f"Hardware: {describe_device(device)}; training in {precision_name(amp)}"
        + (
            "; **dry run** (a handful of steps at tiny batches: the numbers only show that every path runs)"
            if dry
            else ""
        )
        + f"; {elapsed:.0f} s in all.\n\n### Exactness on {device.type}\n\n"
    )
    body += md_table(
        ["check", "result", "passed"], [[c["check"], c["detail"], "yes" if c["ok"] else "**no**"] for c in checks]
    )
    body += f"\n\n### Training throughput ({precision_name(amp)}, synthetic MetaWorld-shaped batches)\n\n"
    body += md_table(
        ["policy", "batch", "ms per step", "samples/s", "vs DiffusionPolicy"],
        [
            [r["policy"], r["batch_size"], fmt(r["step_ms"]), fmt(r["samples_per_s"], 1), f"{r['vs_diffusion']:.1f}x"]
            for r in training
        ],
    )
    body += "\n\n### Batch-1 latency, 2 DDIM steps (normalised observation -> action chunk)\n\n"
    body += md_table(
        ["variant", "backend", "ms (median)", "paper (RTX 5880 Ada, ms)"],
        [[r["variant"], r["backend"], fmt(r["ms"]), fmt(r["paper_ms"])] for r in latency],
    )
    write_results(
        args,
        "gpu_check",
        "GPU check: exactness, training throughput, latency",
        body,
        {
            "dry_run": dry,
            "precision": precision_name(amp),
            "checks": checks,
            "training": training,
            "latency": latency,
            "seconds": elapsed,
        },
        machine,
        per_cpu_class=True,
    )
    failed = [c["check"] for c in checks if not c["ok"]]
    if failed:
        print(f"FAILED: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
