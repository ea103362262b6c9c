"""Expert demonstrations of a MetaWorld v3 or Adroit task as a LeRobotDataset v3 with point clouds.

``lerobot-pocketdp3-collect --task assembly-v3 --episodes 10 --root DIR --repo-id local/mw-assembly``
``lerobot-pocketdp3-collect --task adroit-door --episodes 10 --root DIR --repo-id local/adroit-door``

One collector serves both suites (:class:`Suite` picks the env, its expert and its defaults from the task name).
DP3's protocol: the expert acts for ``--max-steps`` steps from a seeded reset and the episode is kept only if the
task was solved on at least ``--min-success-steps`` steps, otherwise the next seed is tried, up to
``--max-retries`` failed episodes in all. MetaWorld: the scripted expert (``metaworld.policies``), 200 steps,
success on >= 5 of them. Adroit: the DAPG expert shipped with the package (:mod:`lerobot_pocketdp3.experts`), 100
env steps for every task (DP3 collects at least 100 frames per episode, stepping pen on past its 50-step evaluation
limit), kept when the goal (the env's default success rule, DP3's) held on >= 10 simulator steps (DP3's
``n_goal_achieved_total >= 10``; each env step is 2 simulator steps). Seeds run ``--seed-start``,
``--seed-start + 1``, ... in the *demo* scene stream (:mod:`lerobot_pocketdp3.envs.scenes`), which no evaluation
env can reach, and the kept and the rejected seeds are written to ``meta/pocketdp3_collection.json`` inside the
dataset.

Dataset features (all frames of an episode; the recorded action is the expert's, clipped to the
action space as the env applies it):

* ``observation.pointcloud``: float32 (512, 3), world-frame xyz;
* ``observation.state``: float32, MetaWorld (9,) end-effector and finger-site positions, Adroit (24,) hand joints;
* ``observation.image``: image (128, 128, 3), RGB from the depth camera (left out with ``--no-image``,
  which halves the rendering work);
* ``action``: float32, MetaWorld (4,), Adroit (28,) door, (26,) hammer, (24,) pen;
* the task string is the task name (``assembly-v3``, ``adroit-door``).

fps is the control rate: MetaWorld 80 (5 x 2.5 ms of simulation per step), Adroit 50 (2 x 5 x 2 ms); DP3 itself
stores no rate.

The dataset is written into a hidden sibling directory (``.<name>.partial-*``) and renamed to
``--root`` only once it is complete, so an interrupted run leaves nothing that looks finished. An
existing ``--root`` is refused unless ``--overwrite``, which replaces it only after the new one is
complete.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lerobot_pocketdp3.envs import adroit_tasks
from lerobot_pocketdp3.envs.adroit import CONTROL_FPS as ADROIT_FPS
from lerobot_pocketdp3.envs.adroit import AdroitPointCloudEnv
from lerobot_pocketdp3.envs.metaworld import (
    CONTROL_FPS,
    OBS_POINTCLOUD,
    MetaWorldPointCloudEnv,
)
from lerobot_pocketdp3.envs.metaworld_tasks import get_task
from lerobot_pocketdp3.envs.scenes import DEMO_STREAM

__all__ = [
    "COLLECTION_INFO_FILE",
    "CollectConfig",
    "CollectResult",
    "CollectionError",
    "Episode",
    "Suite",
    "collect",
    "main",
    "run_expert_episode",
]

logger = logging.getLogger(__name__)

COLLECTION_INFO_FILE = "meta/pocketdp3_collection.json"
OBS_STATE_KEY = "observation.state"
OBS_IMAGE_KEY = "observation.image"


class CollectionError(RuntimeError):
    """The expert could not produce the requested number of successful episodes."""


@dataclass(frozen=True)
class Suite:
    """Which benchmark a task belongs to, and the collection defaults that come with it.

    Args:
        name: ``metaworld`` or ``adroit``.
        task: the task's canonical name as stored in the dataset (``assembly-v3``, ``adroit-door``).
        max_steps: default episode length in env steps.
        min_success_steps: default keep rule (steps on which the task was solved).
        fps: control rate of the env.
        robot_type: recorded in the dataset's metadata.
        success_steps_per_step: how many success tests one env step makes (Adroit: its action repeat, 2, since
            the keep rule counts simulator steps; MetaWorld: 1).
    """

    name: str
    task: str
    max_steps: int
    min_success_steps: int
    fps: int
    robot_type: str
    success_steps_per_step: int = 1

    @classmethod
    def of(cls, task: str) -> Suite:
        """The suite of ``task``: an Adroit name (``door``, ``adroit-door``) or a MetaWorld v3 task."""
        if adroit_tasks.is_adroit_task(task):
            row = adroit_tasks.get_task(task)  # unknown adroit-<x>: lists the Adroit tasks
            return cls(
                "adroit",
                f"adroit-{row.name}",
                row.demo_length,
                row.min_goal_steps,
                ADROIT_FPS,
                AdroitPointCloudEnv.robot_type,
                row.action_repeat,
            )
        try:
            name = get_task(task).name
        except ValueError as err:
            raise ValueError(f"{err}; Adroit tasks: {', '.join(f'adroit-{t}' for t in adroit_tasks.TASKS)}") from None
        return cls("metaworld", name, 200, 5, CONTROL_FPS, "sawyer")

    def make_env(self, config: CollectConfig) -> MetaWorldPointCloudEnv | AdroitPointCloudEnv:
        """The env of a collection run: demonstration scenes, whole episodes (no early termination)."""
        env_class = AdroitPointCloudEnv if self.name == "adroit" else MetaWorldPointCloudEnv
        return env_class.for_demonstrations(
            self.task,
            n_points=config.n_points,
            image_size=config.image_size,
            episode_length=config.max_steps,
            use_pixels=config.include_image,
        )

    def features(self, env: MetaWorldPointCloudEnv | AdroitPointCloudEnv, config: CollectConfig) -> dict[str, dict]:
        """The LeRobotDataset feature spec of the run: the env's."""
        return env.dataset_features(config.include_image)


@dataclass(frozen=True)
class CollectConfig:
    """Everything one collection run needs."""

    task: str
    root: Path
    repo_id: str
    episodes: int = 10
    seed_start: int = 0
    max_retries: int = 20
    """Failed expert episodes tolerated in all before giving up."""
    max_steps: int | None = None
    """Episode length in env steps; None takes the suite's (DP3: MetaWorld 200, Adroit 100)."""
    min_success_steps: int | None = None
    """Keep an episode only if it succeeded on at least this many steps; None takes the suite's (DP3: MetaWorld
    5 env steps, Adroit 10 simulator steps)."""
    n_points: int = 512
    image_size: int = 128
    include_image: bool = True
    """Record ``observation.image``; without it collection runs about twice as fast (depth only)."""
    overwrite: bool = False
    image_writer_threads: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        suite = Suite.of(self.task)  # unknown task: one clear error with close matches
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", suite.max_steps)
        if self.min_success_steps is None:
            object.__setattr__(self, "min_success_steps", suite.min_success_steps)
        if self.episodes < 1:
            raise ValueError(f"episodes must be at least 1, got {self.episodes}")
        if self.max_steps < 2:
            # A 1-frame episode has (N, 3)-shaped point-cloud stats, which breaks stats aggregation.
            raise ValueError(f"max_steps must be at least 2, got {self.max_steps}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        most = self.max_steps * suite.success_steps_per_step
        if not 0 <= self.min_success_steps <= most:
            raise ValueError(
                f"min_success_steps must be in [0, {most}] for {self.max_steps} steps, got {self.min_success_steps}"
            )
        if self.seed_start < 0:
            raise ValueError(f"seed_start must be >= 0, got {self.seed_start}")


@dataclass
class Episode:
    """One expert rollout: ``frames`` hold the dataset features (no task string yet)."""

    seed: int
    frames: list[dict[str, np.ndarray]]
    success_steps: int


@dataclass
class CollectResult:
    """What :func:`collect` wrote, and how fast."""

    root: Path
    task: str
    episodes: int
    frames: int
    seeds: list[int]
    failed_seeds: list[int]
    seconds: float
    simulated_frames: int = 0
    """Frames stepped in all, rejected episodes included."""
    success_steps: list[int] = field(default_factory=list)

    @property
    def frames_per_second(self) -> float:
        """Kept frames per second of wall time (simulation, rendering, point clouds and writing)."""
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


def run_expert_episode(
    env: MetaWorldPointCloudEnv | AdroitPointCloudEnv, expert: object, seed: int, max_steps: int
) -> Episode:
    """Roll the expert out for ``max_steps`` steps from ``reset(seed=seed)``.

    The env must not terminate on success (DP3 keeps the whole episode). Frame ``t`` holds the
    observation before step ``t`` and the action taken there.
    """
    obs, _ = env.reset(seed=seed)
    frames: list[dict[str, np.ndarray]] = []
    success_steps = 0
    for _ in range(max_steps):
        action = np.clip(expert.get_action(env.expert_observation), -1.0, 1.0).astype(np.float32)
        frame = {OBS_POINTCLOUD: obs["pointcloud"], OBS_STATE_KEY: obs["agent_pos"], "action": action}
        if "pixels" in obs:
            frame[OBS_IMAGE_KEY] = obs["pixels"]
        frames.append(frame)
        obs, _, terminated, truncated, info = env.step(action)
        success_steps = int(info["success_steps"])
        if terminated or truncated:
            break
    return Episode(seed=seed, frames=frames, success_steps=success_steps)


def _check_target(root: Path, overwrite: bool) -> None:
    if root.exists() and not overwrite:
        raise FileExistsError(
            f"{root} already exists; choose another --root or pass --overwrite to replace it "
            "(old and new episodes are never mixed)"
        )
    if root.exists() and not root.is_dir():
        raise FileExistsError(f"{root} exists and is not a directory")


def collect(config: CollectConfig) -> CollectResult:
    """Collect ``config.episodes`` successful expert episodes into a LeRobotDataset at ``config.root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    root = Path(config.root).expanduser().resolve()
    _check_target(root, config.overwrite)
    root.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    staging = work / root.name
    suite = Suite.of(config.task)
    task = suite.task
    env = suite.make_env(config)
    dataset = None
    kept: list[Episode] = []
    failed: list[int] = []
    simulated = 0
    start = time.perf_counter()
    try:
        dataset = LeRobotDataset.create(
            repo_id=config.repo_id,
            fps=suite.fps,
            features=suite.features(env, config),
            root=staging,
            robot_type=suite.robot_type,
            use_videos=False,
            image_writer_threads=config.image_writer_threads,
        )
        expert = env.make_expert()
        seed = config.seed_start
        with (
            warnings.catch_warnings(),
            tqdm(total=config.episodes, desc=f"{task} demos", unit="ep", disable=not config.progress) as bar,
        ):
            # MetaWorld's experts warn on every rollout that their gains saturate the action clip.
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            while len(kept) < config.episodes:
                episode = run_expert_episode(env, expert, seed, config.max_steps)
                simulated += len(episode.frames)
                if episode.success_steps >= config.min_success_steps and len(episode.frames) >= 2:
                    for frame in episode.frames:
                        dataset.add_frame({**frame, "task": task})
                    dataset.save_episode()
                    kept.append(episode)
                    bar.update(1)
                else:
                    failed.append(seed)
                    logger.info(
                        "%s: seed %d rejected (succeeded on %d of %d steps, need %d)",
                        task,
                        seed,
                        episode.success_steps,
                        len(episode.frames),
                        config.min_success_steps,
                    )
                    if len(failed) > config.max_retries:
                        raise CollectionError(
                            f"the expert for {task} failed {len(failed)} episodes "
                            f"(seeds {failed}; needs success on >= {config.min_success_steps} of "
                            f"{config.max_steps * suite.success_steps_per_step} "
                            f"{'simulator ' if suite.success_steps_per_step > 1 else ''}steps) "
                            f"and kept only {len(kept)} of {config.episodes}; "
                            "raise --max-retries or --max-steps, or pick another task"
                        )
                bar.set_postfix(rejected=len(failed))
                seed += 1
        dataset.finalize()
        seconds = time.perf_counter() - start
        result = CollectResult(
            root=root,
            task=task,
            episodes=len(kept),
            frames=sum(len(e.frames) for e in kept),
            seeds=[e.seed for e in kept],
            failed_seeds=failed,
            seconds=seconds,
            simulated_frames=simulated,
            success_steps=[e.success_steps for e in kept],
        )
        info = {
            "task": task,
            "suite": suite.name,
            "repo_id": config.repo_id,
            "scene_stream": DEMO_STREAM,
            **({"success_rule": env.success_rule.name} if isinstance(env, AdroitPointCloudEnv) else {}),
            "episode_seeds": result.seeds,
            "rejected_seeds": failed,
            "success_steps": result.success_steps,
            "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
            "fps": suite.fps,
            "frames": result.frames,
            "seconds": round(seconds, 2),
        }
        (staging / COLLECTION_INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")
        _move_into_place(staging, root)
        return result
    finally:
        env.close()
        if dataset is not None:
            # Flush the writer's buffers now: left to the garbage collector, they would write the
            # buffered episode metadata into the staging directory after it has been removed.
            with contextlib.suppress(Exception):
                dataset.finalize()
        shutil.rmtree(work, ignore_errors=True)


def _move_into_place(staging: Path, root: Path) -> None:
    """Rename the finished dataset to ``root``, replacing an old one only now (``--overwrite``).

    SIGINT and SIGTERM wait until both renames are done: between them neither the old nor the new dataset is
    at ``root``, and the cleanup of an interrupted run would delete the new one.
    """
    old = None
    blocked = _block_interrupts()
    try:
        if root.exists():
            old = root.with_name(f".{root.name}.old-{os.getpid()}")
            root.rename(old)
        staging.rename(root)
    finally:
        _unblock_interrupts(blocked)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


_INTERRUPTS = (signal.SIGINT, signal.SIGTERM)


def _block_interrupts() -> bool:
    if threading.current_thread() is not threading.main_thread():
        return False
    signal.pthread_sigmask(signal.SIG_BLOCK, _INTERRUPTS)
    return True


def _unblock_interrupts(blocked: bool) -> None:
    if blocked:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _INTERRUPTS)


def _interrupted(signum: int, frame: object) -> None:
    """SIGINT/SIGTERM handler of the CLI: unwind through collect()'s cleanup, which no second signal cuts short."""
    for sig in _INTERRUPTS:
        signal.signal(sig, signal.SIG_IGN)
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lerobot-pocketdp3-collect",
        description="Collect MetaWorld v3 or Adroit expert demos with point clouds as a LeRobotDataset.",
    )
    p.add_argument("--task", required=True, help="MetaWorld v3 task (e.g. assembly-v3) or Adroit task (adroit-door)")
    p.add_argument("--episodes", type=int, default=10, help="successful episodes to keep (default 10)")
    p.add_argument("--root", type=Path, required=True, help="dataset directory to create")
    p.add_argument("--repo-id", required=True, help="dataset repo id, e.g. local/mw-assembly")
    p.add_argument("--seed-start", type=int, default=0, help="first reset seed (default 0)")
    p.add_argument("--max-retries", type=int, default=20, help="failed expert episodes tolerated in all (default 20)")
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="episode length in steps (default: MetaWorld 200, Adroit the task's)",
    )
    p.add_argument(
        "--min-success-steps",
        type=int,
        default=None,
        help="keep an episode only if it succeeded on at least this many steps (default: MetaWorld 5, Adroit 10)",
    )
    p.add_argument("--n-points", type=int, default=512, help="points per cloud (default 512)")
    p.add_argument("--image-size", type=int, default=128, help="camera image side in pixels (default 128)")
    p.add_argument(
        "--no-image", action="store_true", help="do not record observation.image (point cloud and state only)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace --root if it exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``lerobot-pocketdp3-collect``."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import datasets

    datasets.disable_progress_bars()  # one "Map" bar per saved episode would bury ours
    for sig in _INTERRUPTS:  # SIGTERM too (kill, a job scheduler): without a handler it skips the cleanup
        signal.signal(sig, _interrupted)
    try:
        config = CollectConfig(
            task=args.task,
            root=args.root,
            repo_id=args.repo_id,
            episodes=args.episodes,
            seed_start=args.seed_start,
            max_retries=args.max_retries,
            max_steps=args.max_steps,
            min_success_steps=args.min_success_steps,
            n_points=args.n_points,
            image_size=args.image_size,
            include_image=not args.no_image,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
        result = collect(config)
    except (ValueError, FileExistsError, CollectionError) as err:
        print(f"lerobot-pocketdp3-collect: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        name = str(err) or "SIGINT"
        print(
            f"lerobot-pocketdp3-collect: interrupted by {name}; no partial dataset was left at {args.root}",
            file=sys.stderr,
        )
        return 128 + int(getattr(signal, name, signal.SIGINT))
    print(
        f"{result.task}: {result.episodes} episodes, {result.frames} frames in {result.seconds:.1f} s "
        f"({result.frames_per_second:.1f} frames/s; {len(result.failed_seeds)} rejected: "
        f"{result.failed_seeds}) -> {result.root}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
