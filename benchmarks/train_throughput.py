"""Training throughput (samples/s) and peak memory: PocketDP3 against the reference network and LeRobot's
DiffusionPolicy.

One step = loss forward + backward + AdamW step (lr 1e-4, betas (0.95, 0.999), wd 1e-8) on a synthetic,
already normalised batch of MetaWorld shapes: pointcloud (B, 2, 512, 3), state (B, 2, 9), action (B, 16, 4).
PocketDP3's EMA update (lerobot-train calls ``policy.update()`` after each step) is timed separately,
since the reference step has none. LeRobot's DiffusionPolicy trains on the same batch plus a normalised image
(B, 2, 3, 128, 128), with its defaults and the MetaWorld horizon 16 / 8 actions that `success.py` trains
(ResNet-18 from random weights), bf16 only and fewer timed steps (its steps take seconds here); `--no-diffusion`
leaves it out. Batch 128 (the paper's) and 64 (the demo's); fp32 and bf16 autocast
(``torch.autocast(device, dtype=torch.bfloat16)``). Each configuration runs in a fresh subprocess so
its peak memory is its own: CPU, peak RSS (``ru_maxrss``) minus the RSS before the first step; CUDA,
``torch.cuda.max_memory_allocated`` minus the memory allocated before the first step.

    python -m benchmarks.train_throughput [--device cuda] [--quick]
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks._common import (  # noqa: E402
    ACTION,
    ACTION_DIM,
    IMAGE_SHAPE,
    N_POINTS,
    OBS_IMAGE,
    OBS_POINTCLOUD,
    OBS_STATE,
    STATE_DIM,
    base_parser,
    diffusion_config,
    fmt,
    machine_info,
    md_table,
    pocketdp3_config,
    setup,
    summarize,
    sync,
    write_results,
)

REPO = Path(__file__).resolve().parents[1]


def synthetic_batch(
    batch_size: int, device, horizon: int = 16, n_obs_steps: int = 2, seed: int = 0, image: bool = False
) -> dict:
    """Normalised LeRobot-style batch: pointcloud (B, To, 512, 3), state (B, To, 9), action (B, H, 4), and with
    `image` an RGB image (B, To, 3, 128, 128) for DiffusionPolicy."""
    g = torch.Generator().manual_seed(seed)
    batch = {
        OBS_POINTCLOUD: torch.rand(batch_size, n_obs_steps, N_POINTS, 3, generator=g) * 2 - 1,
        OBS_STATE: torch.rand(batch_size, n_obs_steps, STATE_DIM, generator=g) * 2 - 1,
        ACTION: torch.rand(batch_size, horizon, ACTION_DIM, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, horizon, dtype=torch.bool),
    }
    if image:
        batch[OBS_IMAGE] = torch.randn(batch_size, n_obs_steps, *IMAGE_SHAPE, generator=g)
    return {k: v.to(device) for k, v in batch.items()}


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def build(impl: str, variant: str, device):
    """(module whose parameters are trained, loss_fn(batch) -> scalar, policy or None)."""
    from benchmarks.reference_pocketdp3 import reference_from_policy
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    torch.manual_seed(0)
    if impl == "diffusion":
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        dp = DiffusionPolicy(diffusion_config(horizon=16, n_action_steps=8, device=str(device))).to(device).train()
        return dp, lambda b: dp.forward(b)[0], None
    policy = PocketDP3Policy(pocketdp3_config(variant, device=str(device))).to(device)
    if impl == "ours":
        policy.train()
        return policy.model, lambda b: policy.forward(b)[0], policy
    # The reference gets our freshly initialised weights (same init, same starting point).
    ref = reference_from_policy(policy).train()

    def loss_fn(b):
        return ref.compute_loss(
            {"obs": {"point_cloud": b[OBS_POINTCLOUD], "agent_pos": b[OBS_STATE]}, "action": b[ACTION]}
        )

    return ref, loss_fn, None


def worker(spec: dict) -> dict:
    """Times `spec['steps']` training steps after `spec['warmup']`; returns samples/s and memory."""
    torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    module, loss_fn, policy = build(spec["impl"], spec["variant"], device)
    if spec.get("compile"):
        module.compile()
    opt = torch.optim.AdamW(module.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-8)
    batch = synthetic_batch(spec["batch_size"], device, image=spec["impl"] == "diffusion")
    dtype = torch.bfloat16 if spec["precision"] == "bf16" else None

    def step():
        with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
            loss = loss_fn(batch)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        mem0 = torch.cuda.memory_allocated()
    rss0 = _rss_bytes()
    for _ in range(spec["warmup"]):
        step()
    sync(device)
    times = []
    for _ in range(spec["steps"]):
        t0 = time.perf_counter()
        step()
        sync(device)
        times.append(time.perf_counter() - t0)
    out = {
        **spec,
        "step": summarize(times),
        "step_times_s": times,
        "samples_per_s": spec["batch_size"] / statistics.median(times),
    }
    if device.type == "cuda":
        out["peak_mem_mb"] = (torch.cuda.max_memory_allocated() - mem0) / 2**20
    else:
        out["peak_mem_mb"] = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0) / 2**20
    if policy is not None and policy.ema is not None:
        ema = []
        for _ in range(max(5, spec["steps"])):
            t0 = time.perf_counter()
            policy.update()
            sync(device)
            ema.append(time.perf_counter() - t0)
        out["ema_update"] = summarize(ema)
    return out


def run_worker(spec: dict) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.train_throughput", "--worker", json.dumps(spec)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {spec} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(worker(json.loads(sys.argv[2]))))
        return
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[128, 64])
    parser.add_argument("--variants", nargs="+", default=None, help="default tiny base (quick: tiny)")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="timed steps per pass at batch 128 (default 6, quick 2); smaller batches get "
        "proportionally more, up to 4x",
    )
    parser.add_argument(
        "--passes",
        type=int,
        default=None,
        help="passes over all configurations, in alternating order (default 2, quick 1)",
    )
    parser.add_argument("--compile", action="store_true", help="also run ours with module.compile()")
    parser.add_argument("--no-diffusion", action="store_true", help="leave LeRobot's DiffusionPolicy out")
    args = parser.parse_args()
    device = setup(args)
    machine = machine_info(device)
    steps128 = args.steps or (2 if args.quick else 6)
    warmup = 1 if args.quick else 2
    passes = args.passes or (1 if args.quick else 2)
    variants = args.variants or (["tiny"] if args.quick else ["tiny", "base"])
    impls = ["ours", "reference"] + (["ours+compile"] if args.compile else [])

    specs = []
    for variant in variants:
        for bs in args.batch_sizes:
            for precision in ["fp32", "bf16"]:
                for impl in impls:
                    specs.append(
                        {
                            "impl": impl.split("+")[0],
                            "compile": impl.endswith("compile"),
                            "variant": variant,
                            "batch_size": bs,
                            "precision": precision,
                            "device": args.device,
                            "threads": args.threads,
                            "steps": steps128 * min(4, max(1, 128 // bs)),
                            "warmup": warmup,
                        }
                    )
    if not args.no_diffusion:  # one model whatever the variant; bf16 as lerobot-train runs it here (use_amp)
        for bs in args.batch_sizes:
            specs.append(
                {
                    "impl": "diffusion",
                    "compile": False,
                    "variant": "-",
                    "batch_size": bs,
                    "precision": "bf16",
                    "device": args.device,
                    "threads": args.threads,
                    "steps": max(2, steps128 // 2),
                    "warmup": 1,
                }
            )

    def key(sp):
        return (sp["impl"], sp["compile"], sp["variant"], sp["batch_size"], sp["precision"])

    runs: dict[tuple, list[dict]] = {key(sp): [] for sp in specs}
    for p in range(passes):
        for spec in specs if p % 2 == 0 else specs[::-1]:
            r = run_worker(spec)
            runs[key(spec)].append(r)
            print(
                f"pass {p + 1}: {spec['impl']}{'+compile' if spec['compile'] else ''} {spec['variant']} "
                f"bs{spec['batch_size']} {spec['precision']}: {r['samples_per_s']:.1f} samples/s, "
                f"{r['peak_mem_mb']:.0f} MiB",
                flush=True,
            )

    results = []
    for sp in specs:
        rs = runs[key(sp)]
        times = [t for r in rs for t in r["step_times_s"]]
        med = statistics.median(times)
        res = {
            **{k: sp[k] for k in ("impl", "compile", "variant", "batch_size", "precision")},
            "step": summarize(times),
            "samples_per_s": sp["batch_size"] / med,
            "samples_per_s_per_pass": [r["samples_per_s"] for r in rs],
            "peak_mem_mb": max(r["peak_mem_mb"] for r in rs),
        }
        ema = [r["ema_update"]["median_ms"] for r in rs if "ema_update" in r]
        if ema:
            res["ema_update_median_ms"] = statistics.median(ema)
        results.append(res)

    def find(impl, variant, bs, precision, compiled=False):
        for r in results:
            if (r["impl"], r["variant"], r["batch_size"], r["precision"], r["compile"]) == (
                impl,
                variant,
                bs,
                precision,
                compiled,
            ):
                return r
        return None

    def ratio(r, other):
        return f"{r['samples_per_s'] / other['samples_per_s']:.2f}x" if other else "-"

    names = {
        "ours": "PocketDP3 (ours)",
        "reference": "Reference",
        "diffusion": "LeRobot DiffusionPolicy (defaults, horizon 16)",
    }
    rows = []
    for r in results:
        ref = find("reference", r["variant"], r["batch_size"], r["precision"])
        fp32 = find(r["impl"], r["variant"], r["batch_size"], "fp32", r["compile"])
        dp = find("diffusion", "-", r["batch_size"], r["precision"])
        rows.append(
            [
                names[r["impl"]] + (" + compile" if r["compile"] else ""),
                r["variant"],
                r["batch_size"],
                r["precision"],
                fmt(r["step"]["median_ms"]),
                fmt(r["samples_per_s"], 1),
                " / ".join(f"{x:.0f}" for x in r["samples_per_s_per_pass"]),
                ratio(r, ref),
                ratio(r, fp32),
                ratio(r, dp),
                fmt(r["peak_mem_mb"], 0),
                fmt(r.get("ema_update_median_ms")),
            ]
        )
    table = md_table(
        [
            "Implementation",
            "Variant",
            "Batch",
            "Precision",
            "Step median (ms)",
            "Samples/s",
            "Samples/s per pass",
            "vs reference",
            "vs fp32",
            "vs DiffusionPolicy",
            "Peak memory (MiB)",
            "EMA update (ms)",
        ],
        rows,
    )
    mem_kind = "CUDA max_memory_allocated delta" if args.device == "cuda" else "peak RSS delta"
    body = (
        f"{passes} pass(es) over all configurations in alternating order; per pass and configuration a "
        f"fresh process, {warmup} warm-up step(s), then {steps128} timed steps at batch 128 (more at smaller "
        "batches). Samples/s = batch / median step time over all passes. Memory: "
        f"{mem_kind} (max over passes). Synthetic normalised batches of MetaWorld shapes (2 obs steps x "
        "512 points, horizon 16). PocketDP3's EMA update is timed apart and is not part of the step. "
        f"DiffusionPolicy: bf16 only, 1 warm-up step and {max(2, steps128 // 2)} timed steps per pass, "
        "with a (2, 3, 128, 128) image per sample.\n\n" + table
    )
    write_results(
        args,
        "train_throughput",
        "Training throughput and peak memory",
        body,
        {"results": results},
        machine,
        per_cpu_class=True,
    )


if __name__ == "__main__":
    main()
