"""The speed-ups against a git revision of the code, side by side in one run on the same weights.

The baseline is the package as it was at ``--baseline-rev`` (default :data:`DEFAULT_BASELINE_REV`, the code before
the speed-ups; ``--baseline-rev HEAD~1`` checks a change against the revision before it): its ``src/`` runs in one
worker subprocess (``benchmarks/revision.py``), the working tree's ``src/`` in another, both with this module as the
measuring code. Calls alternate between the workers over rounds, so that load drift hits both alike, and every
ratio ("vs baseline") is against the baseline row of the same run. Rows and result files name the revision. Three
parts:

1. **Training**: samples/s of one step (loss forward + backward + AdamW step, the optimizer built as lerobot-train
   builds it) in the precision PocketDP3 chooses for the hardware (``--amp auto``: bf16 autocast where bf16 is
   native, else fp32; ``--amp true|false`` overrides), at batch 64 and 128, PocketDP3-tiny on synthetic normalised
   MetaWorld-shaped batches; also the new code with the dense backward (``pointnet_winners_backward=False``) and
   with torch's looped AdamW (``optimizer_fused=False``), and on a CPU with the eager and the compiled winner
   search (``pointnet_winner_search="eager"`` / ``"compile"``, options; in float32 the default there is the fused
   C++ search), with the winners' features recomputed with autograd instead of backpropagated from the search's own
   activations (``reuse_search_activations=False``, the code before that), and with malloc left as it is
   (``cpu_keep_freed_memory=False``, in a worker of its own), to show what each gives alone. The new code's FLOPs
   are counted (torch's FLOP counter over one step) and set against the CPU's nominal arithmetic peak in that
   precision.
2. **Latency**, batch 1, tiny and base at 2 DDIM steps: model only (normalised batch -> ``predict_action_chunk``)
   and end to end (128x128 depth -> points -> LeRobot preprocessor -> sampling -> postprocessor), with stages, each
   revision through its own depth -> points path; plus the new code with ``fps_search_height=4`` (the FPS search on
   a height-4 KD-tree from the same start point: the same points here, where no two candidates tie; an option) and
   ``fps_search_height=0`` (no tree: the C++ operator checks every point at every step, from the same start); and,
   as ``select_action`` runs a chunk step, the newest observation only encoded in the call, the previous one's
   feature kept from the call before (a policy with ``n_action_steps=1``, so that every call samples). On a CPU the
   compiled rows run the Diffusion Mixer as PocketDP3's C++ operators; one row keeps it Inductor code, to show what
   they give. Control steps through ``select_action``: the median of each kind of step.
3. **Evaluation**: lerobot-eval's own ``eval_policy`` on a synchronous vector env of 20 MetaWorld envs (evaluation
   scenes, seeds 1000-1019), an untrained tiny policy so that every episode runs its 200 steps, in the same
   precision as training, each revision with its own env and policy code; wall time with its stages (render,
   points, policy, simulation; a stage the revision's env has no method for is left out). ``--skip-eval`` leaves it
   out (it needs MuJoCo rendering); ``--skip-latency`` leaves out part 2.

    python -m benchmarks.speed [--baseline-rev REV] [--device cuda] [--quick] [--skip-train] [--skip-latency]
        [--skip-eval]

Both sides start from the baseline's freshly initialised weights (the new side loads its state dict; if the two
state dicts do not match, each keeps its own seeded initialisation and the results say so). A baseline other than
the default writes its results under the tag ``vs-<short sha>`` unless ``--tag`` is given, so that a check does not
replace the published run. On CUDA every path runs (the chunked no-grad pass and the fused crop are CPU-side
choices: the first is skipped on CUDA, the second is numpy on the host either way); the evaluation renders on the CPU.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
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
from benchmarks.latency import Stopwatch, synthetic_scene  # noqa: E402
from benchmarks.revision import CACHE_DIR, REPO_ROOT, RevisionError, Worker  # noqa: E402
from benchmarks.train_throughput import synthetic_batch  # noqa: E402

# The code before the speed-ups: the parent of the commit that brought them.
DEFAULT_BASELINE_REV = "8f0f516"

STAGES = ["back-project + crop", "FPS", "normalise", "sampling", "unnormalise"]


# --------------------------------------------------------------------------------------------------
# The measuring code, run inside each worker (imports only what every measured revision has)
# --------------------------------------------------------------------------------------------------


def worker_setup(threads: int, device: str) -> None:
    """Once per worker: torch's thread count, and the device checked."""
    torch.set_num_threads(threads)
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda was asked for but torch.cuda.is_available() is False")


def build_policy(variant: str, device: str, weights: str, **config):
    """PocketDP3Policy of this worker's code from a seeded initialisation. `weights` is a file: the first builder
    writes its state dict there, later builders load it. Returns (policy, whether it holds those weights)."""
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    torch.manual_seed(0)
    policy = PocketDP3Policy(pocketdp3_config(variant, device=device, **config)).to(device)
    path = Path(weights)
    if not path.exists():
        torch.save(policy.state_dict(), path.with_suffix(".partial"))
        path.with_suffix(".partial").replace(path)
        return policy, True
    try:
        policy.load_state_dict(torch.load(path, map_location=device))
    except RuntimeError:  # keys or shapes differ between the revisions: keep the seeded initialisation
        return policy, False
    return policy, True


def training_flops_per_sample(policy, batch) -> float:
    """FLOPs of one training step (loss forward + backward) per sample, counted by torch's FLOP counter over the ops
    that ran (matrix products; the winners-only backward counts its own rows). The counter cannot see inside the
    fused winner search's C++ operator, so the step is counted with the eager search, which runs the same matrix
    products op by op (the same shapes' arithmetic: the MLP over every point, then the winners' backward)."""
    from torch.utils.flop_counter import FlopCounterMode

    encoder = policy.model.obs_encoder.pointcloud
    search, encoder.winner_search = encoder.winner_search, "eager"
    counter = FlopCounterMode(display=False)
    try:
        with counter:
            loss, _ = policy.forward(batch)
            loss.backward()
    finally:
        encoder.winner_search = search
    policy.model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / batch[OBS_STATE].shape[0]


class TrainingImpl:
    """One implementation's training step on a synthetic batch: the optimizer as lerobot-train builds it (its AdamW
    preset on ``get_optim_params``). `dense` / `looped`: the new code with the dense backward / looped AdamW.
    `keep_freed_memory=False`: the new code with malloc left as it is (``cpu_keep_freed_memory=False``; a process-wide
    setting, so such an implementation needs a worker of its own). `winner_search`: the new code with that
    ``pointnet_winner_search`` ("compile" is compiled in the warm-up steps, "fused" built in the first one if the
    cache lacks it). `recompute_winners`: the new code with the winners' features recomputed with autograd
    (``PointCloudEncoder.reuse_search_activations = False``)."""

    def __init__(
        self,
        batch_size: int,
        device: str,
        amp: bool,
        weights: str,
        dense: bool = False,
        looped: bool = False,
        keep_freed_memory: bool = True,
        winner_search: str | None = None,
        recompute_winners: bool = False,
    ):
        self.device = torch.device(device)
        config = {} if keep_freed_memory else {"cpu_keep_freed_memory": False}
        if winner_search is not None:
            config["pointnet_winner_search"] = winner_search
        self.policy, self.same_weights = build_policy("tiny", device, weights, **config)
        if dense:
            self.policy.model.obs_encoder.pointcloud.winners_backward = False
        if looped:
            self.policy.config.optimizer_fused = False
        if recompute_winners:
            self.policy.model.obs_encoder.pointcloud.reuse_search_activations = False
        self.opt = self.policy.config.get_optimizer_preset().build(self.policy.get_optim_params())
        self.policy.train()
        self.batch = synthetic_batch(batch_size, self.device)
        self.amp = amp

    def info(self) -> dict:
        return {"same_weights": self.same_weights}

    def steps(self, n: int) -> list[float]:
        """Seconds of each of `n` steps."""
        times = []
        for _ in range(n):
            sync(self.device)
            t0 = time.perf_counter()
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
                loss, _ = self.policy.forward(self.batch)
            loss.backward()
            self.opt.step()
            self.opt.zero_grad(set_to_none=True)
            sync(self.device)
            times.append(time.perf_counter() - t0)
        return times

    def flops_per_sample(self) -> float:
        return training_flops_per_sample(self.policy, self.batch)


class LatencyImpl:
    """One implementation's batch-1 calls: model only, end to end (depth -> actions) with stages, control steps.

    Args:
        variant: "tiny" or "base", 2 DDIM steps.
        weights: the shared weights file (see :func:`build_policy`).
        compiled: ``inference_backend="compile"`` (compiled at its first, warm-up, call).
        fps_search_height: the point pipeline's FPS search height (None: the revision's default).
        via_select: every call goes through ``select_action`` with ``n_action_steps=1``, so each is a chunk step
            whose previous observation was encoded in the call before.
        amp: bf16 autocast around the policy calls.
        native_mixer: False: the compiled backend's Diffusion Mixer stays Inductor code where it would run as
            PocketDP3's C++ operators (to measure what they give; not a setting of the policy).
    """

    def __init__(
        self,
        variant: str,
        device: str,
        weights: str,
        compiled: bool = False,
        fps_search_height: int | None = None,
        via_select: bool = False,
        amp: bool = False,
        native_mixer: bool = True,
    ):

        from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors

        self.device = torch.device(device)
        config = {"n_action_steps": 1} if via_select else {}
        self.policy, self.same_weights = build_policy(variant, device, weights, **config)
        if compiled:
            self.policy.config.inference_backend = "compile"
        if not native_mixer:
            self.policy._sampler.native_mixer = lambda model, x: False
        self.policy.eval()
        settings = {} if fps_search_height is None else {"fps_search_height": fps_search_height}
        self.pipe, self.depth = synthetic_scene(**settings)
        self.amp, self.via_select = amp, via_select
        self.pre, self.post = make_pocketdp3_pre_post_processors(
            self.policy.config, dataset_stats=metaworld_like_stats()
        )
        self.state = torch.from_numpy(np.linspace(-0.3, 0.6, 9).astype(np.float32))
        first = self.pre({OBS_POINTCLOUD: self.pipe(self.depth), OBS_STATE: self.state})
        self.prev = first
        self.model_batch = {k: torch.stack([first[k], first[k]], dim=1) for k in (OBS_POINTCLOUD, OBS_STATE)}

    def info(self) -> dict:
        return {"same_weights": self.same_weights}

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp)

    def _cropped(self):
        """Depth -> the (K, 3) points in the box, by the revision's own path: the fused pass where it has one."""
        if hasattr(self.pipe, "world_points_in_box"):
            return self.pipe.world_points_in_box(self.depth)
        return self.pipe.crop(self.pipe.world_points(self.depth))

    def _model_only(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        with self._autocast():
            if self.via_select:
                self.policy.select_action(self.prev)
            else:
                self.policy.predict_action_chunk(self.model_batch)
        sw.lap("total", synchronize=True)
        return sw.stages

    def _end_to_end(self) -> dict[str, float]:
        sw = Stopwatch(self.device)
        cropped = self._cropped()
        sw.lap("back-project + crop")
        cloud = self.pipe.sample(cropped)
        sw.lap("FPS")
        obs = self.pre({OBS_POINTCLOUD: cloud, OBS_STATE: self.state})
        if not self.via_select:
            batch = {k: torch.stack([self.prev[k], obs[k]], dim=1) for k in (OBS_POINTCLOUD, OBS_STATE)}
            self.prev = obs
        sw.lap("normalise", synchronize=True)
        with self._autocast():
            chunk = self.policy.select_action(obs) if self.via_select else self.policy.predict_action_chunk(batch)
        sw.lap("sampling", synchronize=True)
        self.post(chunk).numpy()
        sw.lap("unnormalise")
        return sw.stages | {"total": sum(sw.stages.values())}

    def model_only(self, n: int) -> list[dict[str, float]]:
        return [self._model_only() for _ in range(n)]

    def end_to_end(self, n: int) -> list[dict[str, float]]:
        return [self._end_to_end() for _ in range(n)]

    def reset(self) -> int:
        """Empties the policy's queues; returns n_action_steps (the steps between chunks)."""
        self.policy.reset()
        return self.policy.config.n_action_steps

    def episode_steps(self, n: int) -> list[tuple[str, float, float]]:
        """`n` control steps through `select_action`, as lerobot-eval runs them: depth -> points -> preprocessor ->
        select_action -> postprocessor. Each: (kind, seconds, of which the policy's) with kind "chunk" (a chunk is
        sampled), "history" (the observation is one the next chunk uses, which the new code encodes now) or
        "queued"."""
        from lerobot.utils.constants import ACTION

        out = []
        for _ in range(n):
            queued = len(self.policy._queues[ACTION])
            kind = "chunk" if queued == 0 else "history" if queued < self.policy.config.n_obs_steps else "queued"
            sw = Stopwatch(self.device)
            cloud = self.pipe.sample(self._cropped())
            sw.lap("points")
            obs = self.pre({OBS_POINTCLOUD: cloud, OBS_STATE: self.state})
            sw.lap("normalise", synchronize=True)
            with self._autocast():
                action = self.policy.select_action(obs)
            sw.lap("policy", synchronize=True)
            self.post(action).numpy()
            sw.lap("unnormalise")
            out.append((kind, sum(sw.stages.values()), sw.stages["policy"]))
        return out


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


def run_eval(n_episodes: int, task: str, device: str, amp: bool, weights: str, video_envs: int | None = None) -> dict:
    """lerobot-eval's eval_policy with this worker's MetaWorld env and policy: wall time, stages, success.
    ``video_envs``: the env's ``--env.video_envs`` (None: the revision's default). Every call builds its own
    simulators (none kept from an earlier call)."""
    from lerobot.envs import make_env
    from lerobot.scripts.lerobot_eval import eval_policy

    from lerobot_pocketdp3.envs import metaworld
    from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors

    try:
        from lerobot_pocketdp3.envs import base
    except ImportError:  # a revision before the envs' shared module (the default baseline) has none
        base = None
    getattr(base, "close_idle_simulations", lambda: None)()  # nor has a revision before kept simulators
    policy, same_weights = build_policy("tiny", device, weights)
    dev = torch.device(device)
    extra = {} if video_envs is None else {"video_envs": video_envs}
    cfg = metaworld.MetaWorldPointCloudEnvConfig(task=task, use_pixels=False, **extra)
    pre, post = make_pocketdp3_pre_post_processors(policy.config, dataset_stats=metaworld_like_stats())
    env_pre, env_post = cfg.get_env_processors()
    clock = StageClock()
    wrapped = [(metaworld.MetaWorldPointCloudEnv, "step", "env step (all)")]
    wrapped.append((metaworld.MetaWorldPointCloudEnv, "reset", "env reset (all)"))
    sim = getattr(metaworld, "_Simulation", None)  # the render and point-cloud stages, where the env has them
    wrapped += [(sim, a, s) for a, s in (("render", "render"), ("pointcloud", "points")) if hasattr(sim, a)]
    saved = [(owner, attr, clock.wrap(owner, attr, stage)) for owner, attr, stage in wrapped]
    clock.wrap(policy, "select_action", "policy")
    try:
        vec = make_env(cfg, n_episodes, use_async_envs=False)[task][0]
        t0 = time.perf_counter()
        with torch.no_grad(), torch.autocast(device_type=dev.type, enabled=amp):
            info = eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=n_episodes, start_seed=1000)
        wall = time.perf_counter() - t0
        vec.close()
    finally:
        for owner, attr, fn in saved:
            setattr(owner, attr, fn)
    s = dict(clock.seconds)
    env_total = s.pop("env step (all)") + s.pop("env reset (all)")
    s["simulation (env step and reset less render and points)"] = env_total - s.get("render", 0) - s.get("points", 0)
    s["other (lerobot-eval loop, processors)"] = wall - sum(s.values())
    pc_success = float(info["aggregated"]["pc_success"])
    return {"wall_s": wall, "stages_s": s, "pc_success": pc_success, "same_weights": same_weights}


# --------------------------------------------------------------------------------------------------
# The orchestration, in the parent process
# --------------------------------------------------------------------------------------------------


class Sides:
    """The two workers (baseline revision, working tree) and the weights files they share."""

    def __init__(
        self, baseline_rev: str, threads: int, device: str, weights_dir: Path, repo: Path = REPO_ROOT, cache=CACHE_DIR
    ):
        self.device, self.weights_dir, self.threads = device, weights_dir, threads
        self._plain: Worker | None = None
        self.base = Worker(baseline_rev, repo=repo, cache=cache)
        try:
            self.new = Worker(None)
        except BaseException:
            self.base.close()
            raise
        try:
            for w in (self.base, self.new):
                w.call("benchmarks.speed:worker_setup", threads=threads, device=device)
        except BaseException:
            self.close()
            raise
        self.base_name = f"baseline ({self.base.label})"
        self.weights_shared = True

    def plain(self) -> Worker:
        """A second worker of the working tree, for implementations whose process-wide settings differ."""
        if self._plain is None:
            self._plain = Worker(None)
            self._plain.call("benchmarks.speed:worker_setup", threads=self.threads, device=self.device)
        return self._plain

    def close(self) -> None:
        self.base.close()
        self.new.close()
        if self._plain is not None:
            self._plain.close()

    def weights(self, variant: str) -> str:
        return str(self.weights_dir / f"{variant}.pt")

    def make(self, worker: Worker, target: str, **kwargs):
        remote = worker.new(f"benchmarks.speed:{target}", device=self.device, **kwargs)
        self.weights_shared &= remote.call("info")["same_weights"]
        return remote


def bench_training(sides: Sides, batch_sizes, rounds: int, per_round: int, warmup: int, amp: bool, threads: int):
    from lerobot_pocketdp3.precision import precision_name

    rows, data = [], {}
    precision = precision_name(amp)
    for bs in batch_sizes:
        kw = {"batch_size": bs, "amp": amp, "weights": sides.weights("tiny")}
        impls = {sides.base_name: sides.make(sides.base, "TrainingImpl", **kw)}
        impls["new"] = sides.make(sides.new, "TrainingImpl", **kw)
        impls["new, dense backward"] = sides.make(sides.new, "TrainingImpl", dense=True, **kw)
        impls["new, looped AdamW"] = sides.make(sides.new, "TrainingImpl", looped=True, **kw)
        if sides.device == "cpu":
            impls["new, eager winner search"] = sides.make(sides.new, "TrainingImpl", winner_search="eager", **kw)
            impls["new, compiled winner search"] = sides.make(sides.new, "TrainingImpl", winner_search="compile", **kw)
            impls["new, winners recomputed"] = sides.make(sides.new, "TrainingImpl", recompute_winners=True, **kw)
            impls["new, malloc left as it is"] = sides.make(
                sides.plain(), "TrainingImpl", keep_freed_memory=False, **kw
            )
        for remote in impls.values():
            remote.call("steps", n=warmup)
        times = {k: [] for k in impls}
        for _ in range(rounds):
            for name, remote in impls.items():
                times[name] += remote.call("steps", n=per_round)
        base = statistics.median(times[sides.base_name])
        flops = impls["new"].call("flops_per_sample")
        peak, how = cpu_peak_gflops(amp, threads) if sides.device == "cpu" else (None, "")
        for name, ts in times.items():
            med = statistics.median(ts)
            gflops = flops * bs / med / 1e9 if name in ("new", "new, compiled winner search") else None
            data[f"bs{bs}_{name}"] = {
                "batch_size": bs,
                "step": summarize(ts),
                "samples_per_s": bs / med,
                "vs_baseline": base / med,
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


def _latency_rows(sides: Sides, amp: bool) -> list[tuple[str, str, object]]:
    """(name, its baseline row's name, remote LatencyImpl) of every latency row."""
    rows = []
    for variant in ("tiny", "base"):
        kw = {"variant": variant, "weights": sides.weights(variant)}
        base = f"{sides.base_name}, {variant}"
        rows.append((base, base, sides.make(sides.base, "LatencyImpl", **kw)))
        new = [
            (f"new, {variant}", {}),
            (f"new, {variant}, compiled (--policy.inference_backend=compile)", {"compiled": True}),
        ]
        if variant == "tiny":
            new += [
                (f"new, {variant}, FPS search height 4 (same start)", {"fps_search_height": 4}),
                (
                    f"new, {variant}, compiled, FPS search height 4 (same start)",
                    {"compiled": True, "fps_search_height": 4},
                ),
                (f"new, {variant}, previous observation encoded", {"via_select": True}),
                (
                    f"new, {variant}, FPS search height 4, previous observation encoded",
                    {"via_select": True, "fps_search_height": 4},
                ),
                (
                    f"new, {variant}, compiled, FPS search height 4, previous observation encoded",
                    {"via_select": True, "fps_search_height": 4, "compiled": True},
                ),
                (
                    f"new, {variant}, compiled, FPS with no tree (height 0), previous observation encoded",
                    {"via_select": True, "fps_search_height": 0, "compiled": True},
                ),
                (
                    f"new, {variant}, compiled, FPS with no tree (height 0), previous observation encoded, "
                    "Diffusion Mixer as Inductor code",
                    {"via_select": True, "fps_search_height": 0, "compiled": True, "native_mixer": False},
                ),
            ]
        rows += [(name, base, sides.make(sides.new, "LatencyImpl", **kw, **extra)) for name, extra in new]
        if variant == "tiny" and amp:  # bf16 is native here: lerobot-eval autocasts an automatic-precision checkpoint
            amp_base = f"{base}, bf16 autocast"
            rows.append((amp_base, amp_base, sides.make(sides.base, "LatencyImpl", amp=True, **kw)))
            rows.append(
                (f"new, {variant}, bf16 autocast", amp_base, sides.make(sides.new, "LatencyImpl", amp=True, **kw))
            )
    return rows


def bench_latency(sides: Sides, n_calls: int, n_warmup: int, rounds: int, amp: bool):
    runners = _latency_rows(sides, amp)
    model = {name: [] for name, _, _ in runners}
    e2e = {name: defaultdict(list) for name, _, _ in runners}
    for _, _, remote in runners:
        remote.call("model_only", n=n_warmup)
        remote.call("end_to_end", n=n_warmup)
    per_round = max(1, n_calls // rounds)
    for _ in range(rounds):
        for name, _, remote in runners:
            model[name] += [c["total"] for c in remote.call("model_only", n=per_round)]
            for call in remote.call("end_to_end", n=per_round):
                for k, v in call.items():
                    e2e[name][k].append(v)
    med = {name: (statistics.median(model[name]), statistics.median(e2e[name]["total"])) for name, _, _ in runners}
    rows, stage_rows, data = [], [], {}
    for name, base, _ in runners:
        base_m, base_e = med[base]
        m, e = med[name]
        rows.append(
            [name, fmt(1000 * m, 3), f"{m / base_m:.2f}x", fmt(1000 * e, 3), f"{e / base_e:.2f}x", len(model[name])]
        )
        stage_rows.append([name] + [fmt(1000 * statistics.median(e2e[name][s]), 3) for s in STAGES])
        data[name] = {
            "model_only": summarize(model[name]),
            "end_to_end": summarize(e2e[name]["total"]),
            "model_vs_baseline": m / base_m,
            "e2e_vs_baseline": e / base_e,
            "stages": {s: summarize(e2e[name][s]) for s in STAGES},
        }
    return rows, stage_rows, data


def bench_episode(sides: Sides, n_chunks: int, rounds: int):
    """Control steps through `select_action` (batch 1, 2 DDIM steps, n_action_steps 8, n_obs_steps 2): the median
    end-to-end time of each kind of step. The baseline's chunk step encodes both observations; the new one encodes
    the newest only, the other having been encoded in the step before it ("history" step)."""
    runners = []
    for variant in ("tiny", "base"):
        kw = {"variant": variant, "weights": sides.weights(variant)}
        base = f"{sides.base_name}, {variant}"
        runners += [
            (base, base, sides.make(sides.base, "LatencyImpl", **kw)),
            (f"new, {variant}", base, sides.make(sides.new, "LatencyImpl", **kw)),
            (f"new, {variant}, compiled", base, sides.make(sides.new, "LatencyImpl", compiled=True, **kw)),
            (
                f"new, {variant}, compiled, FPS search height 4",
                base,
                sides.make(sides.new, "LatencyImpl", compiled=True, fps_search_height=4, **kw),
            ),
            (
                f"new, {variant}, compiled, FPS with no tree (height 0)",
                base,
                sides.make(sides.new, "LatencyImpl", compiled=True, fps_search_height=0, **kw),
            ),
        ]
    cycle = 1
    for _, _, remote in runners:  # warm-up: compiles, caches
        cycle = remote.call("reset")
        remote.call("episode_steps", n=3 * cycle)
    times = {name: defaultdict(list) for name, _, _ in runners}
    per_round = max(1, n_chunks // rounds)
    for _ in range(rounds):
        for name, _, remote in runners:
            for kind, total, policy_s in remote.call("episode_steps", n=per_round * cycle):
                times[name][kind].append(total)
                times[name][f"{kind} policy"].append(policy_s)
    rows, data = [], {}
    for name, base_name, _ in runners:
        t = times[name]
        med = {k: statistics.median(v) for k, v in t.items()}
        base = statistics.median(times[base_name]["chunk"])
        whole = [v for k, v in t.items() if " " not in k]  # the three kinds, not their "policy" parts
        mean_step = sum(map(sum, whole)) / sum(map(len, whole))
        rows.append(
            [
                name,
                fmt(1000 * med["chunk"], 3),
                f"{med['chunk'] / base:.2f}x",
                fmt(1000 * med["history"], 3),
                fmt(1000 * med["queued"], 3),
                fmt(1000 * mean_step, 3),
                len(t["chunk"]),
            ]
        )
        data[name] = {k: summarize(v) for k, v in t.items()} | {
            "mean_step_s": mean_step,
            "chunk_vs_baseline": med["chunk"] / base,
        }
    return rows, data


def bench_eval(sides: Sides, n_episodes: int, task: str, amp: bool):
    from lerobot_pocketdp3 import compat
    from lerobot_pocketdp3.envs import TRAIN_VIDEO_ENVS

    kw = {"n_episodes": n_episodes, "task": task, "device": sides.device, "amp": amp, "weights": sides.weights("tiny")}
    results, base_failed = {}, None
    try:
        results[sides.base_name] = sides.base.call("benchmarks.speed:run_eval", **kw)
    except RevisionError as e:  # e.g. an env config older than the installed LeRobot's make_env
        base_failed = str(e).strip().splitlines()[-1]
        print(f"benchmarks.speed: the baseline's evaluation could not run, left out: {base_failed}", file=sys.stderr)
    results["new"] = sides.new.call("benchmarks.speed:run_eval", **kw)
    if compat.ENVS_FROM_SIM_SETTINGS:  # LeRobot 0.7 records its videos from the RGB observation
        results[f"new, --env.video_envs={TRAIN_VIDEO_ENVS} (what lerobot-train's evaluations record)"] = sides.new.call(
            "benchmarks.speed:run_eval", **kw, video_envs=TRAIN_VIDEO_ENVS
        )
    sides.weights_shared &= all(r["same_weights"] for r in results.values())
    stages = list(dict.fromkeys(k for r in results.values() for k in r["stages_s"]))
    base_wall = results[sides.base_name]["wall_s"] if base_failed is None else None
    rows = []
    if base_failed is not None:
        rows.append([f"{sides.base_name}: could not run ({base_failed})", "-", "-"] + ["-"] * len(stages))
        results[sides.base_name] = {"error": base_failed}
    for name, r in results.items():
        if "error" in r:
            continue
        rows.append(
            [name, fmt(r["wall_s"], 1), f"{r['wall_s'] / base_wall:.2f}x" if base_wall else "-"]
            + [fmt(r["stages_s"][k], 1) if k in r["stages_s"] else "-" for k in stages]
        )
    return [["Implementation", "Wall (s)", "vs baseline"] + [f"{k} (s)" for k in stages]] + rows, results


def main() -> None:
    from lerobot_pocketdp3.precision import precision_name, resolve_use_amp

    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument(
        "--baseline-rev",
        default=DEFAULT_BASELINE_REV,
        help=f"git revision whose src/ is the baseline (default {DEFAULT_BASELINE_REV}, the code before the "
        "speed-ups; e.g. HEAD~1 for the revision before the last commit)",
    )
    parser.add_argument("--skip-eval", action="store_true", help="leave out the MetaWorld evaluation part")
    parser.add_argument("--skip-train", action="store_true", help="leave out the training part")
    parser.add_argument("--skip-latency", action="store_true", help="leave out the latency and control-step parts")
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

    with tempfile.TemporaryDirectory(prefix="speed-weights-") as weights_dir:
        try:
            sides = Sides(args.baseline_rev, args.threads, args.device, Path(weights_dir))
            try:
                if args.baseline_rev != DEFAULT_BASELINE_REV and not args.tag:
                    args.tag = f"vs-{sides.base.revision['short']}"
                body, data = _run(sides, args, device, amp, quick)
            finally:
                sides.close()
        except RevisionError as err:
            raise SystemExit(f"benchmarks.speed: {err}") from None
    write_results(
        args,
        "speed",
        f"Speed against the baseline revision {sides.base.label}",
        body,
        data,
        machine,
        per_cpu_class=True,
    )


def _run(sides: Sides, args, device, amp: bool, quick: bool) -> tuple[str, dict]:
    """Every part asked for: the markdown body and the JSON data."""
    from lerobot_pocketdp3.precision import describe_device, precision_name

    base, new = sides.base.revision, sides.new.revision
    data = {"baseline": base, "current": new}
    body = (
        f"Baseline: revision {base['short']} ({base['subject']}), asked as `--baseline-rev {base['asked']}`; "
        f"new: {new['subject']} at {new['short']}. Each ratio is against the baseline row of this run.\n\n"
        f"Hardware: {describe_device(device)}; training and evaluation in {precision_name(amp)}.\n\n"
    )
    if not args.skip_train:
        t_rows, data["training"] = bench_training(
            sides,
            (64, 128),
            rounds=2 if quick else 4,
            per_round=1 if quick else 3,
            warmup=1 if quick else 2,
            amp=amp,
            threads=args.threads,
        )
        headers = ["Implementation", "Batch", "Precision", "Step median (ms)", "Samples/s", "vs baseline"]
        headers += ["Arithmetic (FLOPs counted / nominal peak)", "Steps timed"]
        body += (
            f"### Training ({precision_name(amp)}, PocketDP3-tiny, synthetic batches)\n\n"
            + md_table(headers, t_rows)
            + "\n\n"
        )
    if not args.skip_latency:
        body += _latency_parts(sides, data, quick, amp)
    if not args.skip_eval:
        n_episodes = 4 if quick else args.eval_episodes
        e_table, data["eval"] = bench_eval(sides, n_episodes, args.task, amp)
        body += (
            f"\n\n### Evaluation: lerobot-eval's eval_policy, {n_episodes} episodes of {args.task} in one "
            "synchronous vector env, evaluation scenes from seed 1000, untrained tiny policy (every episode runs "
            f"200 steps), {precision_name(amp)}, each revision with its own env and policy code, each row "
            "building its own simulators\n\n" + md_table(e_table[0], e_table[1:])
        )
    data["same_weights"] = sides.weights_shared
    if not sides.weights_shared:
        body += (
            "\n\nThe two revisions' state dicts differ, so each side ran its own seeded initialisation, not the "
            "same weights.\n"
        )
    return body, data


def _latency_parts(sides: Sides, data: dict, quick: bool, amp: bool) -> str:
    """The latency and control-step parts: their markdown, their data into ``data``."""
    l_rows, s_rows, data["latency"] = bench_latency(
        sides, n_calls=20 if quick else 200, n_warmup=3 if quick else 20, rounds=2 if quick else 5, amp=amp
    )
    body = (
        "### Latency, batch 1, 2 DDIM steps (medians)\n\n"
        + md_table(
            ["Implementation", "Model only (ms)", "vs baseline", "End to end (ms)", "vs baseline", "Calls"], l_rows
        )
        + "\n\nEnd-to-end stages (medians, ms):\n\n"
        + md_table(["Implementation", *STAGES], s_rows)
    )
    ep_rows, data["episode"] = bench_episode(sides, n_chunks=10 if quick else 100, rounds=2 if quick else 5)
    return body + (
        "\n\n### Control steps through select_action, depth image to action, batch 1 (medians, ms)\n\n"
        "Every 8th step samples a chunk; the step before it is the one whose observation the chunk also uses "
        "(2 observation steps), which the new code encodes as it arrives.\n\n"
        + md_table(
            [
                "Implementation",
                "Chunk step",
                "vs baseline",
                "Step before a chunk",
                "Other steps",
                "Mean step",
                "Chunk steps timed",
            ],
            ep_rows,
        )
    )


if __name__ == "__main__":
    main()
