"""A real camera's depth frame to the first action of a new chunk: 640 x 480 depth -> 512 points -> PocketDP3-tiny,
2 DDIM steps.

Stage by stage, batch 1, medians over calls cycling through the frames of a MetaWorld expert episode rendered
at 480 x 640 (uint16 millimetres, as a RealSense delivers them), through the policy's own preprocessor (the
``pocketdp3_depth_to_pointcloud`` step, batching, normalisation), ``select_action`` right after ``reset`` (the
step that samples a new chunk, the slowest of a control loop) and the postprocessor. The depth step and the
policy run once per configuration asked for: each inference backend (``--backends``) and FPS search height
(``--fps-search-heights``: the default tree, and 0, no tree, the C++ operator) at each torch thread count
(``--policy-threads``; a control loop may set ``torch.set_num_threads`` itself). Against, in the same run and at
``--threads``, the straightforward numpy path: every pixel back-projected at full resolution, cropped, and
farthest point sampling over every cropped point (with ``fpsample``, as the package's own function does; and
once with a textbook numpy FPS loop, fewer calls). The network is the same in all.

``python -m benchmarks.depth_latency`` (needs the ``metaworld`` extra for the scene; ``--quick`` for a smoke test)
"""

from __future__ import annotations

import time

import numpy as np
import torch

from benchmarks._common import base_parser, fmt, machine_info, md_table, setup, summarize, write_results

TASK = "button-press-topdown-v3"
KEY = "observation.images.corner2_depth"
STAGES = ("units", "backproject", "crop", "thin", "fps")


def render_frames(n_frames: int, height: int, width: int):
    """(frames (F, H, W, 1) uint16 mm, states (F, 9), calibration, box) along an expert episode (demo scene 0)."""
    from lerobot_pocketdp3.envs.metaworld import MetaWorldPointCloudEnv
    from lerobot_pocketdp3.envs.scenes import DEMO_STREAM
    from lerobot_pocketdp3.record_metaworld_depth import _depth_mm_uint16, metaworld_depth_camera

    env = MetaWorldPointCloudEnv(
        TASK,
        use_depth=True,
        depth_height=height,
        depth_width=width,
        use_pixels=False,
        terminate_on_success=False,
        scene_stream=DEMO_STREAM,
    )
    try:
        obs, _ = env.reset(seed=0)
        expert = env.make_expert()
        frames, states = [], []
        for t in range(n_frames * 4):
            if t % 4 == 0:
                frames.append(_depth_mm_uint16(obs["depth"]))
                states.append(obs["agent_pos"])
            obs, *_ = env.step(np.clip(expert.get_action(env.expert_observation), -1, 1))
        return np.stack(frames), np.stack(states), metaworld_depth_camera(env), env.row.box
    finally:
        env.close()


def numpy_fps(points: np.ndarray, n: int) -> np.ndarray:
    """Textbook farthest point sampling in numpy: n passes over all points."""
    idx = np.zeros(n, dtype=np.int64)
    dist = np.full(len(points), np.inf, dtype=np.float32)
    for i in range(1, n):
        dist = np.minimum(dist, np.sum((points - points[idx[i - 1]]) ** 2, axis=1))
        idx[i] = int(np.argmax(dist))
    return points[idx]


class Chain:
    """depth (H, W, 1) uint16 + state -> the first action of a new chunk, through a point-cloud function and the tiny
    policy (``select_action`` after ``reset``), at ``threads`` torch threads."""

    def __init__(self, policy, pre, post, to_points=None, threads: int | None = None):
        self.policy, self.pre, self.post, self.to_points, self.threads = policy, pre, post, to_points, threads

    @torch.no_grad()
    def __call__(self, depth: np.ndarray, state: np.ndarray) -> dict[str, float]:
        from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD

        if self.threads is not None and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        stages: dict[str, float] = {}
        t0 = time.perf_counter()
        obs = {"observation.state": torch.from_numpy(state)}
        if self.to_points is None:  # the policy's preprocessor converts the depth itself
            obs[KEY] = depth
            out = self.pre(obs)
            step = next(s for s in self.pre.steps if hasattr(s, "last_timings_ms"))
            stages.update({k: v / 1e3 for k, v in step.last_timings_ms.items()})
        else:
            self.to_points(depth, stages)
            obs[OBS_POINTCLOUD] = torch.from_numpy(stages.pop("_points"))
            out = self.pre(obs)
        t2 = time.perf_counter()
        stages["preprocess (rest)"] = (t2 - t0) - sum(stages.values())
        self.policy.reset()  # a new episode: this call samples a chunk
        action = self.policy.select_action({k: out[k] for k in (OBS_POINTCLOUD, "observation.state")})
        t3 = time.perf_counter()
        stages["network"] = t3 - t2
        self.post(action).numpy()
        stages["postprocess"] = time.perf_counter() - t3
        return stages


def straightforward(calib, box, fps_fn):
    """The numpy path without reductions: all pixels, full resolution, FPS over every cropped point."""
    from lerobot_pocketdp3.pointcloud import camera_rays, crop_to_box, depth_in_metres, depth_to_world_points

    rays = camera_rays(calib.intrinsics)
    pose = calib.pose()

    def run(depth, stages):
        t0 = time.perf_counter()
        d = depth_in_metres(depth[..., 0], depth_scale=calib.depth_scale)
        t1 = time.perf_counter()
        pts = depth_to_world_points(d, calib.intrinsics, pose, rays)
        t2 = time.perf_counter()
        cropped = crop_to_box(pts, box)
        t3 = time.perf_counter()
        stages["_points"] = fps_fn(cropped)
        t4 = time.perf_counter()
        stages.update(units=t1 - t0, backproject=t2 - t1, crop=t3 - t2, thin=0.0, fps=t4 - t3)

    return run


def main() -> None:
    parser = base_parser(__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=300, help="timed calls per chain (default 300)")
    parser.add_argument("--numpy-fps-calls", type=int, default=10, help="timed calls of the numpy FPS chain")
    parser.add_argument(
        "--backends",
        nargs="+",
        choices=["eager", "compile"],
        default=["eager", "compile"],
        help="inference backends of the depth step's chain (default both)",
    )
    parser.add_argument(
        "--policy-threads",
        type=int,
        nargs="+",
        default=[1, 2],
        help="torch thread counts of the depth step's chain (default 1 2); the baselines run at --threads",
    )
    parser.add_argument("--rounds", type=int, default=10, help="rounds of every chain in turn (default 10)")
    parser.add_argument(
        "--fps-search-heights",
        nargs="+",
        default=["default", "0"],
        help="the depth step's FPS search heights (config depth_fps_search_height; 'default': its default tree; "
        "0: no tree, the C++ operator) (default: default 0)",
    )
    args = parser.parse_args()
    device = setup(args)
    calls = 20 if args.quick else args.calls
    frames, states, calib, box = render_frames(8 if args.quick else 40, 480, 640)

    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
    from lerobot_pocketdp3.pointcloud import farthest_point_sampling
    from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors

    stats = {
        "observation.state": {"min": torch.full((9,), -1.0), "max": torch.ones(9)},
        "action": {"min": -torch.ones(4), "max": torch.ones(4)},
    }
    inputs = {
        KEY: PolicyFeature(FeatureType.VISUAL, (1, 480, 640)),
        "observation.state": PolicyFeature(FeatureType.STATE, (9,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (4,))}

    def policy_for(backend: str, search_height: int | None = None):
        cfg = PocketDP3Config(
            variant="tiny",
            num_inference_steps=2,
            device=str(device),
            input_features=inputs,
            output_features=outputs,
            depth_key=KEY,
            depth_camera=calib.to_dict(),
            depth_box=(*box.low, *box.high),
            inference_backend=backend,
            depth_fps_search_height=search_height,
        )
        torch.manual_seed(0)  # the same weights for every backend
        return PocketDP3Policy(cfg).to(device).eval(), *make_pocketdp3_pre_post_processors(cfg, dataset_stats=stats)

    try:
        heights = [None if h == "default" else int(h) for h in args.fps_search_heights]
    except ValueError:
        parser.error(f"--fps-search-heights takes 'default' or integers, got {args.fps_search_heights}")
    settings = [(b, h) for b in args.backends for h in heights]
    policies = {key: policy_for(*key) for key in dict.fromkeys([("eager", None), *settings])}
    chains = {}
    for threads in args.policy_threads:  # one thread count after the other (an idle OpenMP team can linger)
        for backend, height in settings:
            name = f"ours: the depth step, {backend}, {threads} torch thread{'s' if threads > 1 else ''}"
            name += "" if height is None else f", FPS search height {height}"
            chains[name] = (Chain(*policies[backend, height], threads=threads), calls)
    # The baselines feed points into the same preprocessor (its depth step passes existing points through).
    eager = policies["eager", None]
    chains.update(
        {
            f"straightforward: every pixel, FPS (fpsample) over all cropped points, eager, {args.threads} threads": (
                Chain(*eager, straightforward(calib, box, lambda p: farthest_point_sampling(p, 512)), args.threads),
                calls,
            ),
            "straightforward with a numpy FPS loop": (
                Chain(*eager, straightforward(calib, box, lambda p: numpy_fps(p, 512)), args.threads),
                2 if args.quick else args.numpy_fps_calls,
            ),
        }
    )
    machine = machine_info(device)
    first_s = {}
    for name, (chain, _) in chains.items():
        t0 = time.perf_counter()
        chain(frames[0], states[0])  # the compiled backend compiles here
        first_s[name] = time.perf_counter() - t0
        for i in range(1, 3):  # warm-up
            chain(frames[i % len(frames)], states[i % len(states)])
    per_stage: dict[str, dict[str, list[float]]] = {name: {} for name in chains}
    totals: dict[str, list[float]] = {name: [] for name in chains}
    rounds = max(1, min(args.rounds, min(n for _, n in chains.values())))
    for r in range(rounds):  # the chains in turn, so that a slower minute of a shared machine meets every chain
        for name, (chain, n) in chains.items():
            for i in range(r * n // rounds, (r + 1) * n // rounds):
                st = chain(frames[i % len(frames)], states[i % len(states)])
                for k, v in st.items():
                    per_stage[name].setdefault(k, []).append(v)
                totals[name].append(sum(st.values()))
    results = {
        name: {
            "total": summarize(totals[name]),
            "stages": {k: summarize(v) for k, v in per_stage[name].items()},
            "first_call_s": first_s[name],
        }
        for name in chains
    }
    torch.set_num_threads(args.threads)
    ours = next(iter(results.values()))["total"]["median_ms"]
    order = (*STAGES, "preprocess (rest)", "network", "postprocess")
    headers = ["chain", *order, "total median", "total p90", "total / first row", "first call (s)"]
    rows = []
    for name, r in results.items():
        rows.append(
            [
                name,
                *[fmt(r["stages"][k]["median_ms"]) for k in order],
                f"**{fmt(r['total']['median_ms'])}**",
                fmt(r["total"]["p90_ms"]),
                f"{r['total']['median_ms'] / ours:.2f}x",
                fmt(r["first_call_s"]),
            ]
        )
    n_numpy = chains["straightforward with a numpy FPS loop"][1]
    body = (
        f"Medians in ms, batch 1, PocketDP3-tiny with 2 DDIM steps, `select_action` right after `reset` (a new "
        f"chunk); {len(frames)} frames of a {TASK} expert episode at 480 x 640 (uint16 mm), cycled; {calls} calls "
        f"per chain ({n_numpy} for the numpy FPS loop), in {rounds} rounds of every chain in turn. "
        '"network" is `select_action`; '
        '"first call" includes the compiled backend\'s compilation. Stage medians do not add up to the total '
        "median exactly.\n\n" + md_table(headers, rows)
    )
    write_results(
        args,
        "depth_latency",
        "640 x 480 depth -> 512 points -> first action of a new chunk",
        body,
        {"results": results, "frames": len(frames), "task": TASK},
        machine,
        per_cpu_class=True,
    )


if __name__ == "__main__":
    main()
