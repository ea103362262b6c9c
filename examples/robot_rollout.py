#!/usr/bin/env python
"""Run a trained PocketDP3 checkpoint on a LeRobot robot from its raw depth camera, timing every stage.

The loop is LeRobot's own rollout path, step by step: ``robot.get_observation()`` -> ``build_dataset_frame`` ->
``prepare_observation_for_inference`` -> the checkpoint's preprocessor (its ``pocketdp3_depth_to_pointcloud``
step turns the raw uint16 depth into 512 points in the robot base frame) -> ``select_action`` -> postprocessor
-> ``make_robot_action`` -> ``robot.send_action``. Each step prints one timing line::

    step 8: obs 3.1 | depth->points 2.9 (units 0.3, backproject 0.6, crop 0.5, thin 0.0, fps 1.5) | \
preprocess 0.4 | policy 5.8 (new chunk) | postprocess 0.1 | send 0.9 | total 13.2 ms

On a robot (arguments after ``--`` are LeRobot's ``--robot.*``, as in lerobot-record)::

    python examples/robot_rollout.py --policy outputs/train/checkpoints/last/pretrained_model \\
        --task "press the button" --fps 30 --duration 60 -- \\
        --robot.type=so101_follower --robot.port=/dev/ttyACM0 --robot.id=follower \\
        --robot.cameras='{top: {type: intelrealsense_calibrated, serial_number_or_name: "123456789012", \\
                         width: 640, height: 480, fps: 30, use_depth: true, use_rgb: false}}'

Without hardware, ``--dry-run-root DIR --dry-run-repo-id ID [--episode 0]`` replays a recorded episode through
the same loop (observations from the dataset, actions compared with the recorded ones, nothing sent).
``lerobot-rollout --policy.path=... --robot...`` runs the same checkpoint with LeRobot's own engine (see the
README); this script adds the per-stage timing.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

logger = logging.getLogger("robot_rollout")


def load_policy(path: str, device: str, fps_search_height: int | None = None):
    """(policy, preprocessor, postprocessor) of a checkpoint; `fps_search_height` overrides its depth step's FPS
    search tree height (config `depth_fps_search_height`)."""
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_pocketdp3  # noqa: F401  registers the policy and its processor steps
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    policy = PocketDP3Policy.from_pretrained(path).to(device).eval()
    policy.config.device = device
    overrides: dict[str, dict] = {"device_processor": {"device": device}}
    if fps_search_height is not None:
        overrides["pocketdp3_depth_to_pointcloud"] = {"fps_search_height": fps_search_height}
    pre, post = make_pre_post_processors(policy.config, pretrained_path=path, preprocessor_overrides=overrides)
    return policy, pre, post


def choose_backend(requested: str, device: str) -> str:
    """The policy's inference backend for this loop: `requested`, or for "auto" the compiled backend where it can
    compile (CUDA, or a C++ compiler on the PATH for a CPU), else eager with one line saying why."""
    if requested != "auto":
        return requested
    import shutil

    if torch.device(device).type == "cuda" or any(shutil.which(cc) for cc in ("c++", "g++", "clang++")):
        logger.info("inference_backend=compile (the first action includes the compilation)")
        return "compile"
    logger.info("inference_backend=eager: no C++ compiler on the PATH to compile the policy with")
    return "eager"


def replay_source(root: str, repo_id: str, episode: int, depth_key: str) -> tuple[dict, dict, Iterator]:
    """A recorded episode as robot observations: (observation hw features, action features, frames)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root, episodes=[episode])
    feats = ds.meta.features
    state_names = feats["observation.state"]["names"]
    cam = depth_key.removeprefix("observation.images.")
    h, w, c = feats[depth_key]["shape"]
    obs_hw: dict[str, Any] = {n: float for n in state_names}
    obs_hw[cam] = (h, w, c)
    act_hw = {n: float for n in feats["action"]["names"]}

    def frames():
        for i in range(len(ds)):
            item = ds[i]
            obs = dict(zip(state_names, item["observation.state"].tolist(), strict=True))
            obs[cam] = item[depth_key].numpy().transpose(1, 2, 0)  # (1, H, W) float mm -> (H, W, 1), as a camera
            yield obs, item["action"].numpy()

    return obs_hw, act_hw, frames()


def run(
    policy,
    pre,
    post,
    obs_hw: dict,
    act_hw: dict,
    source: Iterator,
    send=None,
    task: str = "",
    robot_type: str = "",
    fps: float = 0.0,
    max_steps: int = 0,
) -> dict[str, Any]:
    """The control loop (see the module docstring). ``source`` yields (robot observation, recorded action or None)."""
    from lerobot.policies.utils import make_robot_action, prepare_observation_for_inference
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    obs_features = hw_to_dataset_features(obs_hw, "observation")
    act_features = hw_to_dataset_features(act_hw, "action")
    depth_step = next((s for s in pre.steps if hasattr(s, "last_timings_ms")), None)
    device = torch.device(policy.config.device)
    policy.reset()
    errors, totals = [], []
    step = 0
    t_obs0 = time.perf_counter()
    for obs, recorded in source:
        t0 = time.perf_counter()
        stages = {"obs": t0 - t_obs0}
        with torch.inference_mode():
            frame = build_dataset_frame(obs_features, obs, prefix="observation")
            observation = prepare_observation_for_inference(frame, device, task, robot_type)
            t1 = time.perf_counter()
            batch = pre(observation)
            t2 = time.perf_counter()
            depth_ms = dict(depth_step.last_timings_ms) if depth_step is not None else {}
            new_chunk = len(policy._queues["action"]) == 0
            action = policy.select_action(batch)
            t3 = time.perf_counter()
            action = post(action)
        robot_action = make_robot_action(action, act_features)
        t4 = time.perf_counter()
        if send is not None:
            send(robot_action)
        t5 = time.perf_counter()
        depth_total = sum(depth_ms.values()) / 1e3
        stages.update(
            {
                "depth->points": depth_total,
                "preprocess": (t2 - t1) - depth_total + (t1 - t0),
                "policy": t3 - t2,
                "postprocess": t4 - t3,
                "send": t5 - t4,
            }
        )
        total = sum(stages.values())
        totals.append(total)
        detail = ", ".join(f"{k} {v:.1f}" for k, v in depth_ms.items())
        print(
            f"step {step}: obs {1e3 * stages['obs']:.1f} | depth->points {1e3 * depth_total:.1f} ({detail}) | "
            f"preprocess {1e3 * stages['preprocess']:.1f} | policy {1e3 * stages['policy']:.1f}"
            f"{' (new chunk)' if new_chunk else ''} | postprocess {1e3 * stages['postprocess']:.1f} | "
            f"send {1e3 * stages['send']:.1f} | total {1e3 * total:.1f} ms",
            flush=True,
        )
        if recorded is not None:
            errors.append(float(np.abs(np.asarray([robot_action[k] for k in act_hw]) - recorded).mean()))
        step += 1
        if max_steps and step >= max_steps:
            break
        if fps > 0 and (sleep := 1.0 / fps - (time.perf_counter() - t_obs0)) > 0:
            time.sleep(sleep)
        t_obs0 = time.perf_counter()
    out: dict[str, Any] = {"steps": step, "median_total_ms": 1e3 * float(np.median(totals)) if totals else None}
    if errors:
        out["mean_abs_action_error"] = float(np.mean(errors))
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    robot_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy", required=True, help="checkpoint directory (or Hub id) of a PocketDP3 policy")
    p.add_argument("--device", default="cpu")
    p.add_argument("--task", default="", help="task string passed to the policy")
    p.add_argument("--fps", type=float, default=30.0, help="control rate on the robot (default 30)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds on the robot (default 30)")
    p.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: no limit)")
    p.add_argument("--dry-run-root", type=Path, help="replay this recorded dataset instead of a robot")
    p.add_argument("--dry-run-repo-id", help="its repo id")
    p.add_argument("--episode", type=int, default=0, help="episode to replay (default 0)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of this control loop (default: torch's; on a busy or shared machine 1 can be steadier)",
    )
    p.add_argument(
        "--fps-search-height",
        type=int,
        default=None,
        help="FPS search tree height of the depth step (0: no tree, PocketDP3's C++ operator, the fastest; 4: a "
        "lower tree; both the same points except at float32 ties; default: the checkpoint's)",
    )
    p.add_argument(
        "--backend",
        choices=["auto", "eager", "compile"],
        default="auto",
        help="inference backend: auto (default) compiles the policy where a C++ compiler (CPU) or CUDA "
        "is found, else eager; the first call then includes the compilation",
    )
    args = p.parse_args(own)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    policy, pre, post = load_policy(args.policy, args.device, args.fps_search_height)
    policy.config.inference_backend = choose_backend(args.backend, args.device)
    depth_key = policy.config.depth_key
    if depth_key is None:
        print("robot_rollout: this checkpoint has no depth step (policy.depth_key is None)", file=sys.stderr)
        return 2
    if args.dry_run_root is not None:
        obs_hw, act_hw, source = replay_source(str(args.dry_run_root), args.dry_run_repo_id, args.episode, depth_key)
        result = run(policy, pre, post, obs_hw, act_hw, source, task=args.task, max_steps=args.max_steps)
        print(f"dry run of episode {args.episode}: {result}")
        return 0
    if not robot_args:
        print(
            "robot_rollout: give the robot after `--` (--robot.type=... as in lerobot-record) or --dry-run-root",
            file=sys.stderr,
        )
        return 2
    import draccus
    from lerobot.robots import RobotConfig, make_robot_from_config
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    robot_cfg = draccus.parse(RobotConfig, args=[a.replace("--robot.", "--", 1) for a in robot_args])
    robot = make_robot_from_config(robot_cfg)
    obs_hw = dict(robot.observation_features)
    act_hw = {k: v for k, v in robot.action_features.items()}
    robot.connect()
    deadline = time.perf_counter() + args.duration

    def observations():
        while time.perf_counter() < deadline:
            yield robot.get_observation(), None

    try:
        result = run(
            policy,
            pre,
            post,
            obs_hw,
            act_hw,
            observations(),
            send=robot.send_action,
            task=args.task,
            robot_type=robot.name,
            fps=args.fps,
            max_steps=args.max_steps,
        )
    finally:
        robot.disconnect()
    print(f"rollout: {result}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
