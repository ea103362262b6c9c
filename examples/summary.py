"""Prints the demo's summary and draws its pictures: success, SR5, parameters, latency, where things are."""

import argparse
import json
import logging
import os
import statistics
import time
from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_pocketdp3.envs import env_type_for
from lerobot_pocketdp3.metrics import (
    EvalScenes,
    describe_scenes,
    parse_train_log,
    plot_success,
    read_eval_info,
    sr5,
    sr5_or_none,
    training_eval_scenes,
    uses_scene_streams,
)
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy, count_parameters
from lerobot_pocketdp3.precision import describe_device, training_precision
from lerobot_pocketdp3.viz import load_frame, render_frame


def chunk_latency_ms(policy: PocketDP3Policy, ckpt: Path, dataset: LeRobotDataset, calls: int = 50) -> float:
    """Median milliseconds for one action chunk at batch 1 (preprocess + 2-step sampling + postprocess)."""
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    frame = dataset[0]
    obs = {k: frame[k] for k in ("observation.pointcloud", "observation.state")}
    times = []
    for i in range(calls + 10):
        policy.reset()
        t = time.perf_counter()
        post(policy.select_action(pre(dict(obs))))
        if i >= 10:
            times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times)


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--seconds", default="", help="stage=seconds,... measured by the caller")
    p.add_argument(
        "--eval-seed",
        type=int,
        default=int(os.environ.get("SEED", 1000)),
        help="the --seed of the final lerobot-eval (examples/evaluate.sh: $SEED, default 1000)",
    )
    args = p.parse_args()
    out = args.out
    ckpt = out / "train" / "checkpoints" / "last" / "pretrained_model"
    data = out / "data" / args.task
    seconds = dict(kv.split("=") for kv in args.seconds.split(",") if kv)

    final = read_eval_info(out / "eval" / "eval_info.json")
    log = Path(f"{out / 'train'}.log")
    points = parse_train_log(log)
    train_scenes = training_eval_scenes(log, points[0].n_episodes) if points else None
    final_scenes = EvalScenes(
        train_scenes.env_type if train_scenes else env_type_for(args.task), args.eval_seed, final.n_episodes
    )
    collection = json.loads((data / "meta" / "pocketdp3_collection.json").read_text())
    demo_seeds = collection["episode_seeds"]
    streamed = "scene_stream" in collection
    first, last = min(demo_seeds), max(demo_seeds)
    if streamed:
        demo_scenes = f"{len(demo_seeds)} {collection['scene_stream']}-stream scenes, seeds {first}-{last}"
    else:
        demo_scenes = (
            f"{len(demo_seeds)} scenes collected before the scene streams (simulator seeds {first}-{last},"
            " which evaluation scenes can meet: collect again, OVERWRITE=1)"
        )
    policy = PocketDP3Policy.from_pretrained(ckpt)
    trained_in = training_precision(json.loads((ckpt / "train_config.json").read_text()))
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    dataset = LeRobotDataset(f"local/mw-{args.task}", root=data)
    latency = chunk_latency_ms(policy, ckpt, dataset)
    name = f"PocketDP3-{policy.config.variant}"
    curve_title = f"{name} on {args.task}, " + (
        f"seeds {train_scenes.seeds[0]}-{train_scenes.seeds[1]}" if train_scenes and train_scenes.seeds else "unseeded"
    )
    if train_scenes and uses_scene_streams(train_scenes.env_type):
        curve_title += " (evaluation scenes)"
    curve = plot_success(points, out / "success_curve.png", curve_title) if points else None
    points_xyz, image, title = load_frame(data, f"local/mw-{args.task}", 100)
    cloud = render_frame(points_xyz, image, out / "pointcloud.png", title)

    summary = {
        "task": args.task,
        "policy": name,
        "success_rate": final.success,
        "eval_episodes": final.n_episodes,
        "eval_scenes": describe_scenes(final_scenes),
        "sr5_during_training": sr5_or_none(points),
        "training_eval_scenes": describe_scenes(train_scenes) if train_scenes else None,
        "demo_scenes": demo_scenes,
        "training_curve": [(pt.step, pt.success, pt.train_minutes) for pt in points],
        "training_precision": trained_in,
        "training_recipe": os.environ.get("RECIPE", "paper"),
        "hardware": describe_device("cpu"),
        "parameters": count_parameters(policy),
        "ms_per_action_chunk": latency,
        "torch_threads": torch.get_num_threads(),
        "seconds": {k: int(v) for k, v in seconds.items()},
        "checkpoint": str(ckpt),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))

    print()
    print("=" * 72)
    suite = "Adroit" if env_type_for(args.task) == "adroit_pointcloud" else "MetaWorld"
    print(f"{name} on {suite} {args.task}  ({len(demo_seeds)} demos, CPU)")
    kept_apart = streamed and uses_scene_streams(final_scenes.env_type)
    print(f"  demos: {demo_scenes}" + ("; no evaluation below can start from one of them" if kept_apart else ""))
    print(
        f"  success rate (lerobot-eval): {final.success:.0f}% of {final.n_episodes} episodes "
        f"({describe_scenes(final_scenes)})"
    )
    if points:
        curve_txt = ", ".join(f"{pt.step}: {pt.success:.0f}%" for pt in points)
        best = min(5, len(points))
        print(
            f"  during training ({describe_scenes(train_scenes)}, each time): {curve_txt}; "
            f"mean of the {best} best of {len(points)} evaluations: {sr5(points, min_evaluations=1):.0f}%"
        )
    print(f"  trained in {trained_in} on {describe_device('cpu')}, recipe {summary['training_recipe']}")
    print(f"  parameters: {count_parameters(policy):,} ({count_parameters(policy) / 1e6:.2f}M)")
    print(
        f"  latency: {latency:.1f} ms per action chunk of {policy.config.n_action_steps} actions "
        f"(batch 1, {policy.config.num_inference_steps} DDIM steps, {torch.get_num_threads()} threads)"
    )
    if seconds:
        print("  wall time: " + ", ".join(f"{k} {int(v) / 60:.1f} min" for k, v in seconds.items()))
    print(f"  checkpoint: {ckpt}")
    print(f"  pictures: {cloud}" + (f", {curve}" if curve else ""))
    print("  evaluate again:")
    print(
        f"    lerobot-eval --policy.path={ckpt} --env.type={env_type_for(args.task)} --env.task={args.task} "
        "--eval.n_episodes=20 --eval.batch_size=20 --output_dir=outputs/eval_again"
    )
    print("  push to the Hub (needs `hf auth login`):")
    print(f"    hf upload <user>/pocketdp3-{args.task} {ckpt}")
    print("=" * 72)


if __name__ == "__main__":
    main()
