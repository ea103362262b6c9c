"""Inference latency at batch 1 for one action chunk: model only and end to end, with a stage breakdown.

End to end for PocketDP3 (and the reference): raw depth image (128, 128) -> world points -> crop -> FPS to
(512, 3) -> the real preprocessor (make_pocketdp3_pre_post_processors with stats: batch, device, MIN_MAX)
-> stack with the previous step's observation (2 obs steps) -> DDIM sampling -> unnormalise -> action chunk
(8, 4) on the CPU. Model only: the normalised (1, 2, 512, 3) + (1, 2, 9) batch -> predict_action_chunk.
LeRobot's DiffusionPolicy end to end: raw image (3, 128, 128) + state (9,) -> its preprocessor -> sampling ->
its postprocessor; its model-only time is the sampling stage of those calls.

Compared in one run, interleaved in rounds so that load drift on a shared machine hits every row alike:
PocketDP3 tiny / base at 1, 2, 10 DDIM steps, the reference at 2 steps, DiffusionPolicy with its defaults
(100 DDPM steps) and with 10 DDIM steps.

    python -m benchmarks.latency [--device cuda] [--quick]
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks._common import (  # noqa: E402
    OBS_IMAGE,
    OBS_POINTCLOUD,
    OBS_STATE,
    base_parser,
    diffusion_config,
    fmt,
    machine_info,
    md_table,
    metaworld_like_stats,
    pocketdp3_config,
    setup,
    summarize,
    sync,
    write_results,
)

# --------------------------------------------------------------------------------------------------
# A synthetic depth frame
# --------------------------------------------------------------------------------------------------


def synthetic_scene(**settings):
    """A PointCloudPipeline and a (128, 128) metric depth frame of a table with three boxes, seen from above;
    ``settings`` are further pipeline settings (``fps_search_height``).

    The camera is 1 m above the table looking straight down (fovy 45 deg); the crop box is the MetaWorld
    workspace box of NOTES.md, so the table top (z = 0) is cropped away and the boxes' points survive.
    """
    from lerobot_pocketdp3.pointcloud import CameraIntrinsics, CameraPose, CropBox

    try:
        from lerobot_pocketdp3.depth import PointCloudPipeline
    except ImportError:  # a baseline revision before the one converter (speed.py runs this at both revisions)
        from lerobot_pocketdp3.pointcloud import PointCloudPipeline

    h, w = 128, 128
    intr = CameraIntrinsics.from_fovy(45.0, w, h)
    cam_z = 1.0
    pose = CameraPose(position=(0.0, 0.6, cam_z), rotation=((1, 0, 0), (0, 1, 0), (0, 0, 1)))
    box = CropBox(low=(-0.55, 0.25, 0.005), high=(0.55, 0.95, 0.7))
    pipe = PointCloudPipeline(intr, pose, box, n_points=512, **settings)
    # World (x, y) of each pixel's ray on the table plane; boxes raise the surface.
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x = (u - intr.cx) / intr.fx * cam_z
    y = 0.6 - (v - intr.cy) / intr.fy * cam_z
    top = np.zeros((h, w))
    for x0, x1, y0, y1, z in [
        (-0.16, 0.06, 0.50, 0.80, 0.30),  # gripper
        (-0.05, 0.03, 0.80, 0.95, 0.50),  # forearm
        (0.10, 0.22, 0.40, 0.52, 0.08),  # an object
        (-0.30, -0.18, 0.80, 0.90, 0.05),
    ]:  # another one
        top = np.where((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1), np.maximum(top, z), top)
    rng = np.random.default_rng(0)
    depth = (cam_z - top + 0.001 * rng.standard_normal((h, w))).astype(np.float32)
    return pipe, depth


# --------------------------------------------------------------------------------------------------
# Runners: each call does one chunk and returns {stage: seconds}
# --------------------------------------------------------------------------------------------------


class Stopwatch:
    def __init__(self, device):
        self.device = device
        self.stages: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str, synchronize: bool = False) -> None:
        if synchronize:
            sync(self.device)
        now = time.perf_counter()
        self.stages[name] = now - self._t
        self._t = now


def pointcloud_stages(sw: Stopwatch, pipe, depth):
    """Depth (H, W) -> (N, 3) points through the pipeline's stages, each lapped on `sw`."""
    world = pipe.world_points(depth)
    sw.lap("back-project")
    cropped = pipe.crop(world)
    sw.lap("crop")
    cloud = pipe.sample(cropped)
    sw.lap("FPS")
    return cloud


class PocketRunner:
    """PocketDP3 (ours) at a given variant and step count."""

    def __init__(self, variant: str, steps: int, device, pipe, depth, stats):
        from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
        from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors

        torch.manual_seed(0)
        self.name = f"PocketDP3-{variant}, {steps} DDIM step{'s' if steps > 1 else ''}"
        self.key = f"pocketdp3_{variant}_{steps}"
        self.device = device
        self.policy = PocketDP3Policy(pocketdp3_config(variant, steps, device=str(device))).to(device).eval()
        self.pre, self.post = make_pocketdp3_pre_post_processors(self.policy.config, dataset_stats=stats)
        self.pipe, self.depth = pipe, depth
        self.state = np.linspace(-0.3, 0.6, 9).astype(np.float32)
        first = self.pre({OBS_POINTCLOUD: pipe(depth), OBS_STATE: torch.from_numpy(self.state)})
        self.prev = first  # the previous step's normalised observation
        self.model_batch = {k: torch.stack([first[k], first[k]], dim=1) for k in (OBS_POINTCLOUD, OBS_STATE)}

    @torch.no_grad()
    def model_only(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        self.policy.predict_action_chunk(self.model_batch)
        sw.lap("total", synchronize=True)
        return sw.stages

    @torch.no_grad()
    def model_split(self) -> dict[str, float]:
        """The same work as model_only, timed as observation encoding and DDIM denoising."""
        sw = Stopwatch(self.device)
        model = self.policy.inference_model
        cond = model.encode(self.model_batch)
        sw.lap("encode", synchronize=True)
        model.sample(cond, self.policy.noise_scheduler, self.policy.config.num_inference_steps)
        sw.lap("denoise", synchronize=True)
        return sw.stages

    @torch.no_grad()
    def end_to_end(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        cloud = pointcloud_stages(sw, self.pipe, self.depth)
        obs = self.pre({OBS_POINTCLOUD: cloud, OBS_STATE: torch.from_numpy(self.state)})
        batch = {k: torch.stack([self.prev[k], obs[k]], dim=1) for k in (OBS_POINTCLOUD, OBS_STATE)}
        self.prev = obs
        sw.lap("normalise", synchronize=True)
        chunk = self.policy.predict_action_chunk(batch)
        sw.lap("sampling", synchronize=True)
        self.post(chunk).numpy()
        sw.lap("unnormalise")
        return sw.stages


class ReferenceRunner:
    """The reference network (benchmarks/reference_pocketdp3.py) with the weights of a tiny policy."""

    def __init__(self, variant: str, steps: int, device, pipe, depth, stats):
        from benchmarks.reference_pocketdp3 import reference_from_policy
        from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

        torch.manual_seed(0)
        self.name = f"Reference-{variant}, {steps} DDIM steps"
        self.key = f"reference_{variant}_{steps}"
        self.device = device
        policy = PocketDP3Policy(pocketdp3_config(variant, steps, device=str(device))).to(device)
        self.ref = reference_from_policy(policy, dataset_stats=stats)
        self.pipe, self.depth = pipe, depth
        self.state = torch.linspace(-0.3, 0.6, 9)
        cloud = torch.from_numpy(pipe(depth))
        self.prev = {"point_cloud": cloud[None].to(device), "agent_pos": self.state[None].to(device)}
        raw = {k: torch.stack([v, v], dim=1) for k, v in self.prev.items()}
        self.model_batch = self.ref.normalizer.normalize(raw)

    @torch.no_grad()
    def model_only(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        self.ref.conditional_sample(self.ref.global_condition(self.model_batch))
        sw.lap("total", synchronize=True)
        return sw.stages

    @torch.no_grad()
    def model_split(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        cond = self.ref.global_condition(self.model_batch)
        sw.lap("encode", synchronize=True)
        self.ref.conditional_sample(cond)
        sw.lap("denoise", synchronize=True)
        return sw.stages

    @torch.no_grad()
    def end_to_end(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        cloud = pointcloud_stages(sw, self.pipe, self.depth)
        obs = {
            "point_cloud": torch.from_numpy(cloud)[None].to(self.device),
            "agent_pos": self.state[None].to(self.device),
        }
        raw = {k: torch.stack([self.prev[k], obs[k]], dim=1) for k in obs}
        self.prev = obs
        sw.lap("normalise", synchronize=True)  # only batching here: its normaliser runs inside predict_action
        out = self.ref.predict_action(raw)
        sw.lap("sampling", synchronize=True)
        out["action"].cpu().numpy()
        sw.lap("unnormalise")
        return sw.stages


class DiffusionRunner:
    """LeRobot's DiffusionPolicy, image (3, 128, 128) + state (9,), random ResNet-18 weights."""

    def __init__(self, scheduler: str, steps: int | None, device, stats):
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
        from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

        torch.manual_seed(0)
        cfg = diffusion_config(scheduler, steps, device=str(device))
        self.policy = DiffusionPolicy(cfg).to(device).eval()
        n = self.policy.diffusion.num_inference_steps
        self.name = f"DiffusionPolicy, {n} {scheduler} steps" + (" (defaults)" if steps is None else "")
        self.key = f"diffusion_{scheduler.lower()}_{n}"
        self.device = device
        self.pre, self.post = make_diffusion_pre_post_processors(cfg, dataset_stats=stats)
        g = torch.Generator().manual_seed(0)
        self.image = torch.rand(3, 128, 128, generator=g)
        self.state = torch.linspace(-0.3, 0.6, 9)
        self.prev = self.pre({OBS_IMAGE: self.image, OBS_STATE: self.state})

    def model_only(self):  # its sampling stage in end_to_end is the model-only time
        raise NotImplementedError

    model_split = model_only

    @torch.no_grad()
    def end_to_end(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        obs = self.pre({OBS_IMAGE: self.image, OBS_STATE: self.state})
        batch = {k: torch.stack([self.prev[k], obs[k]], dim=1) for k in (OBS_IMAGE, OBS_STATE)}
        self.prev = obs
        sw.lap("normalise", synchronize=True)
        chunk = self.policy.predict_action_chunk(batch)
        sw.lap("sampling", synchronize=True)
        self.post(chunk).numpy()
        sw.lap("unnormalise")
        return sw.stages


# --------------------------------------------------------------------------------------------------
# Measurement
# --------------------------------------------------------------------------------------------------


def measure(runners, methods, n_calls: int, n_warmup: int, rounds: int) -> list[dict[str, dict[str, list]]]:
    """Per method, {runner key: {stage: [seconds]}}; all runners and methods interleaved over `rounds` rounds."""
    out = [{r.key: defaultdict(list) for r in runners} for _ in methods]
    for r in runners:
        for method in methods:
            for _ in range(n_warmup):
                getattr(r, method)()
    per_round = max(1, n_calls // rounds)
    for _ in range(rounds):
        for r in runners:
            for i, method in enumerate(methods):
                for _ in range(per_round):
                    stages = getattr(r, method)()
                    for k, v in stages.items():
                        out[i][r.key][k].append(v)
                    if method == "end_to_end":
                        out[i][r.key]["total"].append(sum(stages.values()))
    return out


def main() -> None:
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=None, help="timed calls per fast model (default 200, quick 20)")
    parser.add_argument(
        "--dp-calls",
        type=int,
        default=None,
        help="rounds of DiffusionPolicy calls, each 1 call at 100 DDPM steps and 2 at 10 DDIM steps "
        "(default 3; quick 1, with 1 call each)",
    )
    parser.add_argument("--skip-dp", action="store_true", help="leave LeRobot's DiffusionPolicy out")
    args = parser.parse_args()
    device = setup(args)
    machine = machine_info(device)
    n_calls = args.calls or (20 if args.quick else 200)
    n_warmup = 3 if args.quick else 20
    rounds = 2 if args.quick else 5

    stats = metaworld_like_stats()
    pipe, depth = synthetic_scene()
    n_in_crop = len(pipe.crop(pipe.world_points(depth)))

    fast = [PocketRunner(v, s, device, pipe, depth, stats) for v in ("tiny", "base") for s in (1, 2, 10)]
    fast += [
        ReferenceRunner("tiny", 2, device, pipe, depth, stats),
        ReferenceRunner("base", 2, device, pipe, depth, stats),
    ]
    names = {r.key: r.name for r in fast}

    model, split, e2e = measure(fast, ("model_only", "model_split", "end_to_end"), n_calls, n_warmup, rounds)
    counts = {r.key: {"warmup": n_warmup, "calls": len(model[r.key]["total"])} for r in fast}

    tracer = next(r for r in fast if r.key == "pocketdp3_tiny_2")
    tracer_times: list[float] = []
    if not args.skip_dp:
        dp = [DiffusionRunner("DDIM", 10, device, stats), DiffusionRunner("DDPM", None, device, stats)]
        dp_rounds = args.dp_calls or (1 if args.quick else 3)
        per_round = {dp[0].key: 1 if args.quick else 2, dp[1].key: 1}
        warm = 0 if args.quick else 1
        for r in dp:
            for _ in range(warm):
                r.end_to_end()
        res = {r.key: defaultdict(list) for r in dp}
        for _ in range(dp_rounds):  # DP rows interleaved, with PocketDP3-tiny (2 steps) calls between them
            for r in dp:
                for _ in range(per_round[r.key]):
                    stages = r.end_to_end()
                    for k, v in stages.items():
                        res[r.key][k].append(v)
                    res[r.key]["total"].append(sum(stages.values()))
                tracer_times += [sum(tracer.end_to_end().values()) for _ in range(20)]
        for r in dp:
            e2e[r.key] = res[r.key]
            model[r.key] = {"total": res[r.key]["sampling"]}
            names[r.key] = r.name
            counts[r.key] = {"warmup": warm, "calls": len(res[r.key]["total"])}
        del dp

    summary = {
        k: {
            "model_only": summarize(model[k]["total"]),
            "end_to_end": summarize(e2e[k]["total"]),
            "stages": {s: summarize(v) for s, v in e2e[k].items() if s != "total"},
            "model_split": {s: summarize(v) for s, v in split[k].items()} if k in split else None,
            **counts[k],
        }
        for k in names
    }

    def med(k, what):
        return summary[k][what]["median_ms"]

    ref_key = {"tiny": "reference_tiny_2", "base": "reference_base_2"}
    dp_keys = [k for k in ("diffusion_ddpm_100", "diffusion_ddim_10") if k in summary]

    # Table 1: totals and ratios.
    headers = (
        ["Policy", "Model only median (ms)", "p90", "End to end median (ms)", "p90", "Reference-2 / this (e2e)"]
        + [f"{names[k].split(',')[1].strip()} DP / this (e2e)" for k in dp_keys]
        + ["Calls (warm-up)"]
    )
    rows = []
    for k in names:
        variant = "base" if "base" in k else "tiny"
        ref_ratio = med(ref_key[variant], "end_to_end") / med(k, "end_to_end") if not k.startswith("diff") else None
        row = [
            names[k],
            fmt(med(k, "model_only")),
            fmt(summary[k]["model_only"]["p90_ms"]),
            fmt(med(k, "end_to_end")),
            fmt(summary[k]["end_to_end"]["p90_ms"]),
            f"{ref_ratio:.2f}x" if ref_ratio else "-",
        ]
        row += [
            "-" if k.startswith("diff") else f"{med(d, 'end_to_end') / med(k, 'end_to_end'):,.0f}x" for d in dp_keys
        ]
        row.append(f"{summary[k]['calls']} ({summary[k]['warmup']})")
        rows.append(row)
    table1 = md_table(headers, rows)

    # Table 2: stage breakdown (medians) of the end-to-end calls.
    stage_names = ["back-project", "crop", "FPS", "normalise", "sampling", "unnormalise"]
    rows2 = []
    for k in names:
        st = summary[k]["stages"]
        sp = summary[k]["model_split"]
        rows2.append(
            [names[k]]
            + [fmt(st[s]["median_ms"], 3) if s in st else "-" for s in stage_names]
            + ([fmt(sp["encode"]["median_ms"], 3), fmt(sp["denoise"]["median_ms"], 3)] if sp else ["-", "-"])
        )
    table2 = md_table(
        ["Policy"] + [f"{s} (ms)" for s in stage_names] + ["model: encode (ms)", "model: denoise (ms)"], rows2
    )

    # Headline ratios (medians, same run).
    heads = {}
    for variant in ("tiny", "base"):
        k = f"pocketdp3_{variant}_2"
        heads[f"{variant}_2steps_model_vs_reference"] = med(ref_key[variant], "model_only") / med(k, "model_only")
        heads[f"{variant}_2steps_e2e_vs_reference"] = med(ref_key[variant], "end_to_end") / med(k, "end_to_end")
        for d in dp_keys:
            heads[f"{d}_over_{variant}_2steps_model"] = med(d, "model_only") / med(k, "model_only")
            heads[f"{d}_over_{variant}_2steps_e2e"] = med(d, "end_to_end") / med(k, "end_to_end")
    if tracer_times:
        tr = summarize(tracer_times)
        for d in dp_keys:
            heads[f"{d}_over_tiny_2steps_e2e_timed_between_dp_calls"] = med(d, "end_to_end") / tr["median_ms"]
    head_lines = "\n".join(f"- `{k}`: {v:,.2f}x" for k, v in heads.items())

    body = (
        f"Batch 1, one action chunk (PocketDP3: horizon 16, 8 actions; DiffusionPolicy: its defaults, horizon "
        f"64). Synthetic 128x128 depth frame; {n_in_crop} of {depth.size} points survive the crop before FPS "
        f"to 512. Medians and p90 of the timed calls after warm-up; fast rows (model only, split and end to end) "
        f"interleaved over {rounds} rounds. "
        "DiffusionPolicy rows: after a warm-up call each, rounds of 2 calls at 10 DDIM steps, 1 call at 100 "
        "DDPM steps and 20 PocketDP3-tiny calls; its model-only time is the sampling stage of those "
        "end-to-end calls. Random weights "
        "(latency does not depend on them); the reference runs the weights of our policy.\n\n"
        + table1
        + "\n\nStage breakdown, medians of the end-to-end calls (ms); the last two columns split the "
        "model-only call into observation encoding and DDIM denoising (separate calls). For the reference, "
        "'sampling' includes its own normaliser.\n\n" + table2 + "\n\nHeadline ratios (median over median, same "
        "run; >1 means PocketDP3 is faster):\n\n" + head_lines
    )
    if tracer_times:
        head_lines += (
            f"\n\nPocketDP3-tiny (2 steps) end to end, {len(tracer_times)} calls timed between the "
            f"DiffusionPolicy calls: median {fmt(tr['median_ms'])} ms, p90 {fmt(tr['p90_ms'])} ms (a check "
            "on load drift while the slow rows ran)."
        )
    data = {
        "tracer_tiny_2_e2e_between_dp": summarize(tracer_times) if tracer_times else None,
        "n_points_in_crop": n_in_crop,
        "rounds": rounds,
        "results": summary,
        "names": names,
        "headline_ratios": heads,
    }
    write_results(
        args, "latency", "Inference latency, batch 1, one action chunk", body, data, machine, per_cpu_class=True
    )


if __name__ == "__main__":
    main()
