"""The speed-ups against the implementation before them, side by side in one process on the same weights.

"Today" is the frozen copy of the code before the speed-ups (``benchmarks/baseline``: the policy module, the
point-cloud module and the MetaWorld env's render / point-cloud methods); "new" is the package as it is.
Three parts, each interleaved over rounds so that load drift hits both alike:

1. **Training**: samples/s of one step (loss forward + backward + AdamW step, the optimizer built as lerobot-train
   builds it) in the precision PocketDP3 chooses for the hardware (``--amp auto``: bf16 autocast where bf16 is
   native, else fp32; ``--amp true|false`` overrides), at batch 64 and 128, PocketDP3-tiny on synthetic normalised
   MetaWorld-shaped batches; also the new code with the dense backward (``pointnet_winners_backward=False``) and
   with torch's looped AdamW (``optimizer_fused=False``), to show what each gives alone. The new code's FLOPs are
   counted (torch's FLOP counter over one step) and set against the CPU's nominal arithmetic peak in that precision.
2. **Latency**, batch 1, tiny and base at 2 DDIM steps: model only (normalised batch -> ``predict_action_chunk``)
   and end to end (128x128 depth -> points -> LeRobot preprocessor -> sampling -> postprocessor), with stages;
   plus the new code with ``fps_search_height=4`` (the FPS search on a height-4 KD-tree from today's start
   point: the same points here, where no two candidates tie; an option);
   and, as ``select_action`` runs a chunk step, the newest observation only encoded in the call, the previous
   one's feature kept from the call before (a policy with ``n_action_steps=1``, so that every call samples).
3. **Evaluation**: lerobot-eval's own ``eval_policy`` on a synchronous vector env of 20 MetaWorld assembly-v3
   envs (evaluation scenes, seeds 1000-1019), an untrained tiny policy so that every episode runs its 200 steps,
   in the same precision as training; wall time with its stages (render, points, policy, simulation).
   ``--skip-eval`` leaves it out (it needs MuJoCo rendering).

    python -m benchmarks.speed [--device cuda] [--quick] [--skip-eval]

On CUDA every path runs (the chunked no-grad pass and the fused crop are CPU-side choices: the first is
skipped on CUDA, the second is numpy on the host either way); the evaluation part renders on the CPU.
"""

from __future__ import annotations

import copy
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks._common import (  # noqa: E402
    OBS_POINTCLOUD,
    OBS_STATE,
    base_parser,
    cpu_peak_gflops,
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
from benchmarks.baseline import modeling_pocketdp3_today as today  # noqa: E402
from benchmarks.baseline import pointcloud_today  # noqa: E402
from benchmarks.latency import Stopwatch, synthetic_scene  # noqa: E402
from benchmarks.train_throughput import synthetic_batch  # noqa: E402
from lerobot_pocketdp3.precision import describe_device, precision_name, resolve_use_amp  # noqa: E402


def _pair(variant: str, device, **kwargs):
    """(today's policy, the new policy) with the same freshly initialised weights."""
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    torch.manual_seed(0)
    new = PocketDP3Policy(pocketdp3_config(variant, device=str(device), **kwargs)).to(device)
    old = today.PocketDP3Policy(pocketdp3_config(variant, device=str(device), **kwargs)).to(device)
    old.load_state_dict(new.state_dict())
    return old, new


# --------------------------------------------------------------------------------------------------
# 1. Training
# --------------------------------------------------------------------------------------------------


def training_flops_per_sample(policy, batch) -> float:
    """FLOPs of one training step (loss forward + backward) per sample, counted by torch's FLOP counter over the ops
    that ran (matrix products; the winners-only backward counts its own rows)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        loss, _ = policy.forward(batch)
        loss.backward()
    policy.model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / batch[OBS_STATE].shape[0]


def bench_training(
    device, batch_sizes, rounds: int, per_round: int, warmup: int, amp: bool, threads: int
) -> tuple[list, dict]:
    rows, data = [], {}
    precision = precision_name(amp)
    for bs in batch_sizes:
        old, new = _pair("tiny", device)
        dense = copy.deepcopy(new)
        dense.model.obs_encoder.pointcloud.winners_backward = False
        looped = copy.deepcopy(new)
        looped.config.optimizer_fused = False
        impls = {"today": old, "new": new, "new, dense backward": dense, "new, looped AdamW": looped}
        # as lerobot-train builds it: its AdamW preset on get_optim_params (the new policy's parameter group asks
        # for the fused kernel; today's gives the plain parameters, torch's looped AdamW on a CPU)
        opts = {k: p.config.get_optimizer_preset().build(p.get_optim_params()) for k, p in impls.items()}
        for p in impls.values():
            p.train()
        batch = synthetic_batch(bs, device)

        def step(name, impls=impls, opts=opts, batch=batch):
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                loss, _ = impls[name].forward(batch)
            loss.backward()
            opts[name].step()
            opts[name].zero_grad(set_to_none=True)

        for name in impls:
            for _ in range(warmup):
                step(name)
        times = {k: [] for k in impls}
        for _ in range(rounds):
            for name in impls:
                for _ in range(per_round):
                    sync(device)
                    t0 = time.perf_counter()
                    step(name)
                    sync(device)
                    times[name].append(time.perf_counter() - t0)
        base = statistics.median(times["today"])
        flops = training_flops_per_sample(new, batch)
        peak, how = cpu_peak_gflops(amp, threads) if device.type == "cpu" else (None, "")
        for name, ts in times.items():
            med = statistics.median(ts)
            gflops = flops * bs / med / 1e9 if name == "new" else None
            data[f"bs{bs}_{name}"] = {
                "batch_size": bs,
                "step": summarize(ts),
                "samples_per_s": bs / med,
                "vs_today": base / med,
                "precision": precision,
            }
            if gflops is not None:
                data[f"bs{bs}_{name}"] |= {
                    "flops_per_sample": flops,
                    "gflops": gflops,
                    "peak_gflops": peak,
                    "peak_fraction": gflops / peak if peak else None,
                    "peak_from": how,
                }
            peak_txt = f"{gflops:.0f} GFLOP/s, {gflops / peak:.0%} of {peak:.0f}" if gflops and peak else "-"
            rows.append(
                [name, bs, precision, fmt(1000 * med), fmt(bs / med, 1), f"{base / med:.2f}x", peak_txt, len(ts)]
            )
    return rows, data


# --------------------------------------------------------------------------------------------------
# 2. Latency
# --------------------------------------------------------------------------------------------------


class LatencyRunner:
    """One implementation's batch-1 calls: model only and end to end (depth -> actions), with stages."""

    def __init__(
        self,
        name: str,
        baseline: str,
        policy,
        fused: bool,
        pipe,
        depth,
        stats,
        device,
        amp: bool = False,
        via_select: bool = False,
    ):
        from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors

        self.name, self.baseline, self.policy, self.fused, self.pipe, self.depth, self.device = (
            name,
            baseline,
            policy.eval(),
            fused,
            pipe,
            depth,
            device,
        )
        self.amp = amp
        # via_select: every call goes through select_action with n_action_steps=1, so each is a chunk step whose
        # previous observation was encoded in the call before (what select_action keeps), not the stacked batch
        self.via_select = via_select
        self.pre, self.post = make_pocketdp3_pre_post_processors(policy.config, dataset_stats=stats)
        self.state = torch.from_numpy(np.linspace(-0.3, 0.6, 9).astype(np.float32))
        first = self.pre({OBS_POINTCLOUD: pipe(depth), OBS_STATE: self.state})
        self.prev = first
        self.model_batch = {k: torch.stack([first[k], first[k]], dim=1) for k in (OBS_POINTCLOUD, OBS_STATE)}

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp)

    def model_only(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        with self.autocast():
            if self.via_select:
                self.policy.select_action(self.prev)
            else:
                self.policy.predict_action_chunk(self.model_batch)
        sw.lap("total", synchronize=True)
        return sw.stages

    def _cropped(self):
        """Depth -> the (K, 3) points in the box: the new fused pass, or today's two stages from the frozen module."""
        if self.fused:
            return self.pipe.world_points_in_box(self.depth)
        p = self.pipe
        return pointcloud_today.crop_to_box(
            pointcloud_today.depth_to_world_points(self.depth, p.intrinsics, p.pose, p.rays), p.box
        )

    def _sampled(self, cropped):
        """(K, 3) -> (N, 3) by the new or today's farthest point sampling."""
        if self.fused:
            return self.pipe.sample(cropped)
        p = self.pipe
        return pointcloud_today.sample_fixed_size(
            cropped, p.n_points, min_points=p.min_points, box=p.box, h=p.fps_tree_height
        )

    def end_to_end(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        cropped = self._cropped()
        sw.lap("back-project + crop")
        cloud = self._sampled(cropped)
        sw.lap("FPS")
        obs = self.pre({OBS_POINTCLOUD: cloud, OBS_STATE: self.state})
        if not self.via_select:
            batch = {k: torch.stack([self.prev[k], obs[k]], dim=1) for k in (OBS_POINTCLOUD, OBS_STATE)}
            self.prev = obs
        sw.lap("normalise", synchronize=True)
        with self.autocast():
            chunk = self.policy.select_action(obs) if self.via_select else self.policy.predict_action_chunk(batch)
        sw.lap("sampling", synchronize=True)
        self.post(chunk).numpy()
        sw.lap("unnormalise")
        return sw.stages

    def episode_step(self) -> tuple[str, dict[str, float]]:
        """One control step through `select_action`, as lerobot-eval runs it: depth -> points -> preprocessor ->
        select_action -> postprocessor. Returns the step's kind ("chunk": a chunk is sampled; "history": the
        observation is one the next chunk uses, which the new code encodes now; "queued") and its stages."""
        from lerobot.utils.constants import ACTION

        queued = len(self.policy._queues[ACTION])
        kind = "chunk" if queued == 0 else "history" if queued < self.policy.config.n_obs_steps else "queued"
        sw = Stopwatch(self.device)
        cloud = self._sampled(self._cropped())
        sw.lap("points")
        obs = self.pre({OBS_POINTCLOUD: cloud, OBS_STATE: self.state})
        sw.lap("normalise", synchronize=True)
        with self.autocast():
            action = self.policy.select_action(obs)
        sw.lap("policy", synchronize=True)
        self.post(action).numpy()
        sw.lap("unnormalise")
        return kind, sw.stages


def _compiled(policy):
    """A copy of `policy` with `inference_backend="compile"` (compiled at its first, warm-up, call)."""
    twin = copy.deepcopy(policy)
    twin.config.inference_backend = "compile"
    return twin


def bench_latency(device, n_calls: int, n_warmup: int, rounds: int, amp: bool) -> tuple[list, list, dict]:
    from dataclasses import replace

    from benchmarks.latency import measure

    stats = metaworld_like_stats()
    pipe, depth = synthetic_scene()
    runners = []
    for variant in ("tiny", "base"):
        old, new = _pair(variant, device)
        base = f"today, {variant}"
        runners.append(LatencyRunner(base, base, old, False, pipe, depth, stats, device))
        runners.append(LatencyRunner(f"new, {variant}", base, new, True, pipe, depth, stats, device))
        runners.append(
            LatencyRunner(
                f"new, {variant}, compiled (--policy.inference_backend=compile)",
                base,
                _compiled(new),
                True,
                pipe,
                depth,
                stats,
                device,
            )
        )
        if variant == "tiny":
            fast_fps = replace(pipe, fps_search_height=4)  # the same start point, a height-4 search tree
            runners.append(
                LatencyRunner(
                    f"new, {variant}, FPS search height 4 (same start)",
                    base,
                    copy.deepcopy(new),
                    True,
                    fast_fps,
                    depth,
                    stats,
                    device,
                )
            )
            runners.append(
                LatencyRunner(
                    f"new, {variant}, compiled, FPS search height 4 (same start)",
                    base,
                    _compiled(new),
                    True,
                    fast_fps,
                    depth,
                    stats,
                    device,
                )
            )
            _, step1 = _pair(variant, device, n_action_steps=1)
            for name, policy in (
                (f"new, {variant}, previous observation encoded", step1),
                (f"new, {variant}, FPS search height 4, previous observation encoded", copy.deepcopy(step1)),
                (f"new, {variant}, compiled, FPS search height 4, previous observation encoded", _compiled(step1)),
            ):
                runners.append(
                    LatencyRunner(
                        name,
                        base,
                        policy,
                        True,
                        fast_fps if "height 4" in name else pipe,
                        depth,
                        stats,
                        device,
                        via_select=True,
                    )
                )
            if amp:  # bf16 is native here: lerobot-eval autocasts an automatic-precision checkpoint
                name = f"today, {variant}, bf16 autocast"
                runners.append(
                    LatencyRunner(name, name, copy.deepcopy(old), False, pipe, depth, stats, device, amp=True)
                )
                runners.append(
                    LatencyRunner(
                        f"new, {variant}, bf16 autocast",
                        name,
                        copy.deepcopy(new),
                        True,
                        pipe,
                        depth,
                        stats,
                        device,
                        amp=True,
                    )
                )
    for r in runners:
        r.key = r.name
    model, e2e = measure(runners, ("model_only", "end_to_end"), n_calls, n_warmup, rounds)
    med = {
        r.name: (statistics.median(model[r.name]["total"]), statistics.median(e2e[r.name]["total"])) for r in runners
    }
    rows, stage_rows, data = [], [], {}
    stage_names = ["back-project + crop", "FPS", "normalise", "sampling", "unnormalise"]
    for r in runners:
        base_m, base_e = med[r.baseline]
        m, e = med[r.name]
        rows.append(
            [
                r.name,
                fmt(1000 * m, 3),
                f"{m / base_m:.2f}x",
                fmt(1000 * e, 3),
                f"{e / base_e:.2f}x",
                len(model[r.name]["total"]),
            ]
        )
        stage_rows.append([r.name] + [fmt(1000 * statistics.median(e2e[r.name][s]), 3) for s in stage_names])
        data[r.name] = {
            "model_only": summarize(model[r.name]["total"]),
            "end_to_end": summarize(e2e[r.name]["total"]),
            "model_vs_today": m / base_m,
            "e2e_vs_today": e / base_e,
            "stages": {s: summarize(e2e[r.name][s]) for s in stage_names},
        }
    return rows, stage_rows, data


def bench_episode(device, n_chunks: int, rounds: int) -> tuple[list, dict]:
    """Control steps through `select_action` (batch 1, 2 DDIM steps, n_action_steps 8, n_obs_steps 2): the median
    end-to-end time of each kind of step. Today's chunk step encodes both observations; the new one encodes the
    newest only, the other having been encoded in the step before it ("history" step)."""
    from dataclasses import replace

    stats = metaworld_like_stats()
    pipe, depth = synthetic_scene()
    fast = replace(pipe, fps_search_height=4)
    runners = []
    for variant in ("tiny", "base"):
        old, new = _pair(variant, device)
        base = f"today, {variant}"
        runners += [
            LatencyRunner(base, base, old, False, pipe, depth, stats, device),
            LatencyRunner(f"new, {variant}", base, new, True, pipe, depth, stats, device),
            LatencyRunner(f"new, {variant}, compiled", base, _compiled(new), True, pipe, depth, stats, device),
            LatencyRunner(
                f"new, {variant}, compiled, FPS search height 4", base, _compiled(new), True, fast, depth, stats, device
            ),
        ]
    cycle = runners[0].policy.config.n_action_steps
    times = {r.name: defaultdict(list) for r in runners}
    for r in runners:  # warm-up: compiles, caches
        r.policy.reset()
        for _ in range(3 * cycle):
            r.episode_step()
    per_round = max(1, n_chunks // rounds)
    for _ in range(rounds):
        for r in runners:
            for _ in range(per_round * cycle):
                kind, stages = r.episode_step()
                times[r.name][kind].append(sum(stages.values()))
                times[r.name][f"{kind} policy"].append(stages["policy"])
    rows, data = [], {}
    for r in runners:
        t = times[r.name]
        med = {k: statistics.median(v) for k, v in t.items()}
        base = statistics.median(times[r.baseline]["chunk"])
        whole = [v for k, v in t.items() if " " not in k]  # the three kinds, not their "policy" parts
        mean_step = sum(map(sum, whole)) / sum(map(len, whole))
        rows.append(
            [
                r.name,
                fmt(1000 * med["chunk"], 3),
                f"{med['chunk'] / base:.2f}x",
                fmt(1000 * med["history"], 3),
                fmt(1000 * med["queued"], 3),
                fmt(1000 * mean_step, 3),
                len(t["chunk"]),
            ]
        )
        data[r.name] = {k: summarize(v) for k, v in t.items()} | {
            "mean_step_s": mean_step,
            "chunk_vs_today": med["chunk"] / base,
        }
    return rows, data


# --------------------------------------------------------------------------------------------------
# 3. Evaluation
# --------------------------------------------------------------------------------------------------


class StageClock:
    """Wraps methods so that their wall time adds up under a stage name."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, owner, attr: str, stage: str):
        fn = getattr(owner, attr)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[stage] += time.perf_counter() - t0

        setattr(owner, attr, timed)
        return fn


def run_eval(policy, n_episodes: int, task: str, device, use_today_env: bool, amp: bool = True) -> dict:
    import contextlib

    from lerobot.envs import make_env
    from lerobot.scripts.lerobot_eval import eval_policy

    from benchmarks.baseline.metaworld_today import patched_today
    from lerobot_pocketdp3.envs import metaworld
    from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors

    cfg = metaworld.MetaWorldPointCloudEnvConfig(task=task, use_pixels=False)
    pre, post = make_pocketdp3_pre_post_processors(policy.config, dataset_stats=metaworld_like_stats())
    env_pre, env_post = cfg.get_env_processors()
    clock = StageClock()
    ctx = patched_today() if use_today_env else contextlib.nullcontext()
    with ctx:
        sim = metaworld._Simulation
        saved = {a: clock.wrap(sim, a, s) for a, s in (("render", "render"), ("pointcloud", "points"))}
        saved_step = clock.wrap(metaworld.MetaWorldPointCloudEnv, "step", "env step (all)")
        saved_reset = clock.wrap(metaworld.MetaWorldPointCloudEnv, "reset", "env reset (all)")
        clock.wrap(policy, "select_action", "policy")
        try:
            vec = make_env(cfg, n_episodes, use_async_envs=False)[task][0]
            t0 = time.perf_counter()
            with torch.no_grad(), torch.autocast(device_type=device.type, enabled=amp):
                info = eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=n_episodes, start_seed=1000)
            wall = time.perf_counter() - t0
            vec.close()
        finally:
            for a, fn in saved.items():
                setattr(sim, a, fn)
            metaworld.MetaWorldPointCloudEnv.step = saved_step
            metaworld.MetaWorldPointCloudEnv.reset = saved_reset
            del policy.select_action
    s = dict(clock.seconds)
    env_total = s.pop("env step (all)") + s.pop("env reset (all)")
    s["simulation (env step and reset less render and points)"] = env_total - s["render"] - s["points"]
    s["other (lerobot-eval loop, processors)"] = wall - sum(s.values())
    return {"wall_s": wall, "stages_s": s, "pc_success": info["aggregated"]["pc_success"]}


def bench_eval(device, n_episodes: int, task: str, amp: bool) -> tuple[list, dict]:
    old, new = _pair("tiny", device)
    results = {
        "today": run_eval(old, n_episodes, task, device, True, amp=amp),
        "new": run_eval(new, n_episodes, task, device, False, amp=amp),
    }
    stages = list(results["today"]["stages_s"])
    rows = []
    for name, r in results.items():
        rows.append(
            [name, fmt(r["wall_s"], 1), f"{r['wall_s'] / results['today']['wall_s']:.2f}x"]
            + [fmt(r["stages_s"][k], 1) for k in stages]
        )
    return [["Implementation", "Wall (s)", "vs today"] + [f"{k} (s)" for k in stages]] + rows, results


def main() -> None:
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--skip-eval", action="store_true", help="leave out the MetaWorld evaluation part")
    parser.add_argument("--skip-train", action="store_true", help="leave out the training part")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--task", default="assembly-v3")
    parser.add_argument(
        "--amp",
        default="auto",
        help="bf16 autocast for training and evaluation: auto (where the "
        "hardware runs bf16 natively, as PocketDP3 chooses), true or false",
    )
    args = parser.parse_args()
    device = setup(args)
    machine = machine_info(device)
    quick = args.quick
    amp = resolve_use_amp(args.amp, device)
    machine["precision"] = precision_name(amp)

    body, data = f"Hardware: {describe_device(device)}; training and evaluation in {precision_name(amp)}.\n\n", {}
    if not args.skip_train:
        t_rows, data["training"] = bench_training(
            device,
            (64, 128),
            rounds=2 if quick else 4,
            per_round=1 if quick else 3,
            warmup=1 if quick else 2,
            amp=amp,
            threads=args.threads,
        )
        body += (
            f"### Training ({precision_name(amp)}, PocketDP3-tiny, synthetic batches)\n\n"
            + md_table(
                [
                    "Implementation",
                    "Batch",
                    "Precision",
                    "Step median (ms)",
                    "Samples/s",
                    "vs today",
                    "Arithmetic (FLOPs counted / nominal peak)",
                    "Steps timed",
                ],
                t_rows,
            )
            + "\n\n"
        )
    l_rows, s_rows, data["latency"] = bench_latency(
        device, n_calls=20 if quick else 200, n_warmup=3 if quick else 20, rounds=2 if quick else 5, amp=amp
    )
    body += (
        "### Latency, batch 1, 2 DDIM steps (medians)\n\n"
        + md_table(["Implementation", "Model only (ms)", "vs today", "End to end (ms)", "vs today", "Calls"], l_rows)
        + "\n\nEnd-to-end stages (medians, ms):\n\n"
        + md_table(["Implementation", "back-project + crop", "FPS", "normalise", "sampling", "unnormalise"], s_rows)
    )
    ep_rows, data["episode"] = bench_episode(device, n_chunks=10 if quick else 100, rounds=2 if quick else 5)
    body += (
        "\n\n### Control steps through select_action, depth image to action, batch 1 (medians, ms)\n\n"
        "Every 8th step samples a chunk; the step before it is the one whose observation the chunk also uses "
        "(2 observation steps), which the new code encodes as it arrives.\n\n"
        + md_table(
            [
                "Implementation",
                "Chunk step",
                "vs today",
                "Step before a chunk",
                "Other steps",
                "Mean step",
                "Chunk steps timed",
            ],
            ep_rows,
        )
    )
    if not args.skip_eval:
        e_table, e_data = bench_eval(device, 4 if quick else args.eval_episodes, args.task, amp)
        body += (
            f"\n\n### Evaluation: lerobot-eval's eval_policy, {4 if quick else args.eval_episodes} episodes of "
            f"{args.task} in one synchronous vector env, evaluation scenes from seed 1000, untrained tiny "
            f"policy (every episode runs 200 steps), {precision_name(amp)}\n\n" + md_table(e_table[0], e_table[1:])
        )
        data["eval"] = e_data
    write_results(
        args, "speed", "Speed against the implementation before the speed-ups", body, data, machine, per_cpu_class=True
    )


if __name__ == "__main__":
    main()
