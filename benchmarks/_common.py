"""Helpers shared by the benchmark scripts: machine description, timing, tables, result files, configs.

Shapes are MetaWorld's throughout: point cloud (512, 3), state (9,), action (4,), image (3, 128, 128).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # benchmarks never reach the Hub

RESULTS_DIR = Path(__file__).resolve().parent / "results"

N_POINTS = 512
STATE_DIM = 9
ACTION_DIM = 4
IMAGE_SHAPE = (3, 128, 128)
DEPTH_SHAPE = (128, 128)

OBS_POINTCLOUD = "observation.pointcloud"
OBS_STATE = "observation.state"
OBS_IMAGE = "observation.image"
ACTION = "action"


# --------------------------------------------------------------------------------------------------
# Command line and machine
# --------------------------------------------------------------------------------------------------


def base_parser(description: str, quick: bool = True, threads: bool = True) -> argparse.ArgumentParser:
    """The options every benchmark shares. ``quick`` and ``threads``: whether the benchmark has a smoke-test mode and
    runs torch in its own process (drivers of lerobot-train and lerobot-eval subprocesses have neither, so they
    offer neither flag rather than accept one that does nothing)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="where the models run")
    if quick:
        parser.add_argument("--quick", action="store_true", help="few calls, for a smoke test (numbers are noisy)")
    if threads:
        parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (set explicitly)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="folder for the markdown and JSON results")
    parser.add_argument(
        "--tag",
        default="",
        help="suffix of the result file names (default: the device; a speed "
        "benchmark's names also carry the CPU class, e.g. cpu-avx2 or cpu-amx-bf16, before the tag)",
    )
    return parser


def setup(args: argparse.Namespace) -> torch.device:
    """Sets the torch thread count and checks the device. Returns the torch device."""
    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda was asked for but torch.cuda.is_available() is False")
    return torch.device(args.device)


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info(device: torch.device | str) -> dict[str, Any]:
    """What the numbers were measured on: CPU model, its class and torch's CPU capability, whether bf16 is native
    there, cores, threads, versions, GPU name if any."""
    import diffusers
    import lerobot

    from lerobot_pocketdp3.precision import bf16_is_native, cpu_class, cpu_has_native_bf16, cpu_model

    info: dict[str, Any] = {
        "date_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M"),
        "cpu": cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_class": cpu_class(),
        "cpu_native_bf16": cpu_has_native_bf16(),
        "device_native_bf16": bf16_is_native(device),
        "cpu_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "lerobot": lerobot.__version__,
        "diffusers": diffusers.__version__,
        "device": str(device),
        "git_commit": _git_commit(),
    }
    try:
        info["load_avg_1min_at_start"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    if str(device).startswith("cuda"):
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def machine_markdown(info: dict[str, Any]) -> str:
    cpu = f"{info['cpu']} ({info['cpu_cores']} cores"
    if "cpu_capability" in info:
        native = "native bf16" if info["cpu_native_bf16"] else "no native bf16"
        cpu += f", torch CPU capability {info['cpu_capability']}, {native}"
    parts = [
        cpu + ")",
        f"torch {info['torch']}",
        f"{info['torch_threads']} torch threads",
        f"lerobot {info['lerobot']}",
        f"device {info['device']}",
    ]
    if "gpu" in info:
        parts.append(f"GPU {info['gpu']}")
    if "load_avg_1min_at_start" in info:
        load = f"1-min load average {info['load_avg_1min_at_start']} at start"
        if "load_avg_1min_at_end" in info:
            load += f", {info['load_avg_1min_at_end']} at end"
        parts.append(load + " (the machine is shared)")
    return "Machine: " + ", ".join(parts) + f"; measured {info['date_utc']} UTC, commit {info['git_commit']}."


# --------------------------------------------------------------------------------------------------
# Timing, tables, result files
# --------------------------------------------------------------------------------------------------


def sync(device: torch.device | str) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def summarize(seconds: Sequence[float]) -> dict[str, float]:
    """Median, p90, mean (milliseconds) and count of a list of durations in seconds."""
    ms = sorted(1000.0 * s for s in seconds)
    n = len(ms)
    p90 = ms[min(n - 1, max(0, int(round(0.9 * (n - 1)))))]
    return {"median_ms": statistics.median(ms), "p90_ms": p90, "mean_ms": statistics.fmean(ms), "n": n}


def time_calls(fn: Callable[[], Any], n_calls: int, n_warmup: int, device: torch.device | str) -> list[float]:
    """Durations (seconds) of `n_calls` calls of `fn` after `n_warmup` untimed ones."""
    for _ in range(n_warmup):
        fn()
    sync(device)
    out = []
    for _ in range(n_calls):
        t0 = time.perf_counter()
        fn()
        sync(device)
        out.append(time.perf_counter() - t0)
    return out


def fmt(x: float | int | None, digits: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, int):
        return f"{x:,}"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if abs(x) >= 100:
        return f"{x:.1f}"
    return f"{x:.{digits}f}"


def md_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [[str(c) for c in r] for r in rows]
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in cells]
    return "\n".join(lines)


# Nominal arithmetic per core and cycle (FLOP; an FMA counts 2) of the vector units torch's kernels use: two 256-bit FMA
# ports for fp32 on AVX2, two 512-bit ports on AVX-512, and AMX's tile multiply for bf16 (1024 FLOP a cycle).
FLOP_PER_CYCLE = {("avx2", "fp32"): 32, ("avx512", "fp32"): 64, ("amx", "bf16"): 1024, ("avx512-bf16", "bf16"): 128}


def cpu_ghz() -> float | None:
    """The clock the kernel reports (``/proc/cpuinfo`` "cpu MHz" of the first core), in GHz."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                return float(line.split(":", 1)[1]) / 1000
    except (OSError, ValueError):
        pass
    return None


def cpu_peak_gflops(bf16: bool, threads: int) -> tuple[float | None, str]:
    """(nominal peak GFLOP/s of `threads` cores in the precision that runs, how it was computed)."""
    from lerobot_pocketdp3.precision import cpu_class

    klass = cpu_class()
    if bf16 and klass == "amx-bf16":
        key = ("amx", "bf16")
    elif bf16 and klass == "avx512-bf16":
        key = ("avx512-bf16", "bf16")
    elif klass.startswith("avx512") or klass.startswith("amx"):
        key = ("avx512", "fp32")
    else:
        key = ("avx2", "fp32")
    ghz = cpu_ghz()
    if ghz is None:
        return None, "clock unknown"
    cores = min(threads, os.cpu_count() or threads)
    per_cycle = FLOP_PER_CYCLE[key]
    return cores * per_cycle * ghz, f"{cores} cores x {per_cycle} FLOP/cycle ({key[0]} {key[1]}) x {ghz:.2f} GHz"


def default_tag(device: str) -> str:
    """The result files' suffix: "cpu-<class>" on a CPU (e.g. cpu-avx2, cpu-amx-bf16), else the device type."""
    from lerobot_pocketdp3.precision import cpu_class

    return f"cpu-{cpu_class()}" if str(device) == "cpu" else str(device)


def write_results(
    args: argparse.Namespace,
    name: str,
    title: str,
    body_md: str,
    data: dict[str, Any],
    machine: dict[str, Any],
    per_cpu_class: bool = False,
) -> tuple[Path, Path]:
    """Writes `<out>/<name>_<tag>.md` and `.json`; prints the markdown. Returns both paths.

    `per_cpu_class` (speed benchmarks): the names start with the device and the CPU class, e.g.
    ``speed_cpu-avx2.md`` or ``speed_cpu-amx-bf16_<tag>.md``, so that each CPU class keeps its latest run.
    """
    if per_cpu_class:
        tag = default_tag(args.device) + (f"_{args.tag}" if args.tag else "")
    else:
        tag = args.tag or args.device
    args.out.mkdir(parents=True, exist_ok=True)
    md_path, json_path = args.out / f"{name}_{tag}.md", args.out / f"{name}_{tag}.json"

    def value(v):
        return " ".join(str(x) for x in v) if isinstance(v, list | tuple) else str(v)

    cmd = (
        "python -m benchmarks."
        + name
        + "".join(
            f" --{k.replace('_', '-')}" + ("" if v is True else f" {value(v)}")
            for k, v in sorted(vars(args).items())
            if k not in ("out",) and v not in (False, None, "")
        )
    )
    try:
        machine = {**machine, "load_avg_1min_at_end": round(os.getloadavg()[0], 2)}
    except OSError:
        pass
    text = f"## {title}\n\n{machine_markdown(machine)}\n\nCommand: `{cmd}`\n\n{body_md}\n"
    md_path.write_text(text)
    json_path.write_text(
        json.dumps({"benchmark": name, "command": cmd, "machine": machine, **data}, indent=2, default=str) + "\n"
    )
    print(text)
    print(f"wrote {md_path} and {json_path}")
    return md_path, json_path


# --------------------------------------------------------------------------------------------------
# Configs and stats with MetaWorld shapes
# --------------------------------------------------------------------------------------------------


def pocketdp3_config(variant: str = "tiny", num_inference_steps: int = 2, device: str = "cpu", **kwargs):
    """PocketDP3Config for pointcloud (512, 3), state (9,), action (4,)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config

    return PocketDP3Config(
        input_features={
            OBS_POINTCLOUD: PolicyFeature(FeatureType.STATE, (N_POINTS, 3)),
            OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        variant=variant,
        num_inference_steps=num_inference_steps,
        device=device,
        **kwargs,
    )


def diffusion_config(scheduler: str = "DDPM", num_inference_steps: int | None = None, device: str = "cpu", **kwargs):
    """LeRobot DiffusionConfig for image (3, 128, 128) + state (9,) -> action (4,), its defaults otherwise
    (`kwargs` override fields, e.g. MetaWorld's horizon 16).

    `pretrained_backbone_weights=None`: the ResNet-18 starts from random weights and nothing is downloaded.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    return DiffusionConfig(
        input_features={
            OBS_IMAGE: PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
            OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        pretrained_backbone_weights=None,
        noise_scheduler_type=scheduler,
        num_inference_steps=num_inference_steps,
        device=device,
        **kwargs,
    )


def metaworld_like_stats() -> dict[str, dict[str, torch.Tensor]]:
    """Dataset stats of MetaWorld-like ranges (workspace box, end-effector positions, actions in [-1, 1])."""

    def mm(lo, hi):
        lo_t, hi_t = torch.tensor(lo, dtype=torch.float32), torch.tensor(hi, dtype=torch.float32)
        return {"min": lo_t, "max": hi_t, "mean": (lo_t + hi_t) / 2, "std": (hi_t - lo_t) / 4}

    state_lo = [-0.5, 0.3, 0.0] * 3
    state_hi = [0.5, 0.9, 0.4] * 3
    stats = {
        OBS_POINTCLOUD: mm([-0.55, 0.25, 0.005], [0.55, 0.95, 0.7]),
        OBS_STATE: mm(state_lo, state_hi),
        ACTION: mm([-1.0] * ACTION_DIM, [1.0] * ACTION_DIM),
    }
    img = {
        "min": torch.zeros(3, 1, 1),
        "max": torch.ones(3, 1, 1),
        "mean": torch.full((3, 1, 1), 0.5),
        "std": torch.full((3, 1, 1), 0.25),
    }
    stats[OBS_IMAGE] = img
    return stats


def count_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
