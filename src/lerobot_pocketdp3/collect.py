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

The dataset is written by :class:`lerobot_pocketdp3.dataset_writer.StagedDataset`: into a hidden sibling
directory, renamed to ``--root`` only once it is complete, so an error, Ctrl-C or SIGTERM leaves nothing at
``--root`` or beside it. An existing ``--root`` is refused unless ``--overwrite``, which replaces it only
after the new one is complete. :func:`collect_episodes` is the protocol above for any frame layout; the
depth recorder (:mod:`lerobot_pocketdp3.record_metaworld_depth`) runs it too.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_pocketdp3.dataset_writer import StagedDataset, add_writer_arguments, run_cli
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
    "Demos",
    "Episode",
    "FrameBuilder",
    "Suite",
    "collect",
    "collect_episodes",
    "main",
    "pointcloud_frame",
    "run_expert_episode",
]

logger = logging.getLogger(__name__)

COLLECTION_INFO_FILE = "meta/pocketdp3_collection.json"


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
    """Everything one collection run needs.

    Args:
        task: a MetaWorld v3 task (``assembly-v3``) or ``adroit-door`` / ``adroit-hammer`` / ``adroit-pen``.
        root: where the dataset is written (staged, moved there when complete).
        repo_id: the dataset's repo id.
        episodes: successful expert episodes to keep.
        seed_start: the first demo-stream seed; a rejected seed is skipped for the next one.
        max_retries: failed expert episodes tolerated in all before giving up.
        max_steps: episode length in env steps; None takes the suite's (DP3: MetaWorld 200, Adroit 100).
        min_success_steps: keep an episode only if it succeeded on at least this many steps; None takes the suite's
            (DP3: MetaWorld 5 env steps, Adroit 10 simulator steps).
        n_points: points per cloud.
        image_size: side of the square rendered camera image.
        include_image: record ``observation.image``; without it collection runs about twice as fast (depth only).
        overwrite: replace a dataset already at ``root`` (only once the new one is complete).
        image_writer_threads: LeRobot's image writer threads.
        progress: show a progress bar.
    """

    task: str
    root: Path
    repo_id: str
    episodes: int = 10
    seed_start: int = 0
    max_retries: int = 20
    max_steps: int | None = None
    min_success_steps: int | None = None
    n_points: int = 512
    image_size: int = 128
    include_image: bool = True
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


FrameBuilder = Callable[[dict[str, np.ndarray], np.ndarray, int], dict[str, Any]]
"""``(observation, action, step index) -> dataset frame`` (no task string)."""


def pointcloud_frame(obs: dict[str, np.ndarray], action: np.ndarray, t: int) -> dict[str, np.ndarray]:
    """The frame of a collection: point cloud, state, action and, when rendered, the image."""
    frame = {OBS_POINTCLOUD: obs["pointcloud"], OBS_STATE: obs["agent_pos"], ACTION: action}
    if "pixels" in obs:
        frame[OBS_IMAGE] = obs["pixels"]
    return frame


def run_expert_episode(
    env: MetaWorldPointCloudEnv | AdroitPointCloudEnv,
    expert: object,
    seed: int,
    max_steps: int,
    frame: FrameBuilder = pointcloud_frame,
) -> Episode:
    """Roll the expert out for ``max_steps`` steps from ``reset(seed=seed)``.

    The env must not terminate on success (DP3 keeps the whole episode). Frame ``t`` is ``frame(obs, action,
    t)`` of the observation before step ``t`` and the action taken there, clipped to the action space as the
    env applies it.
    """
    obs, _ = env.reset(seed=seed)
    frames: list[dict[str, Any]] = []
    success_steps = 0
    for t in range(max_steps):
        action = np.clip(expert.get_action(env.expert_observation), -1.0, 1.0).astype(np.float32)
        frames.append(frame(obs, action, t))
        obs, _, terminated, truncated, info = env.step(action)
        success_steps = int(info["success_steps"])
        if terminated or truncated:
            break
    return Episode(seed=seed, frames=frames, success_steps=success_steps)


@dataclass
class Demos:
    """The episodes :func:`collect_episodes` kept (seeds, success steps, frames) and the seeds it rejected."""

    seeds: list[int] = field(default_factory=list)
    success_steps: list[int] = field(default_factory=list)
    frames: int = 0
    rejected_seeds: list[int] = field(default_factory=list)
    simulated_frames: int = 0
    """Frames stepped in all, rejected episodes included."""


def collect_episodes(
    env: MetaWorldPointCloudEnv | AdroitPointCloudEnv,
    config: CollectConfig,
    save: Callable[[Episode], None],
    frame: FrameBuilder = pointcloud_frame,
) -> Demos:
    """DP3's protocol: ``save`` every expert episode that meets the keep rule until ``config.episodes`` are saved.

    Seeds run ``config.seed_start``, ``+ 1``, ...; each episode is :func:`run_expert_episode` of
    ``config.max_steps`` steps, kept when the task was solved on at least ``config.min_success_steps`` steps.

    Raises:
        CollectionError: more than ``config.max_retries`` episodes were rejected.
    """
    from tqdm import tqdm

    suite = Suite.of(config.task)
    demos = Demos()
    expert = env.make_expert()
    seed = config.seed_start
    with (
        warnings.catch_warnings(),
        tqdm(total=config.episodes, desc=f"{suite.task} demos", unit="ep", disable=not config.progress) as bar,
    ):
        # MetaWorld's experts warn on every rollout that their gains saturate the action clip.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
        while len(demos.seeds) < config.episodes:
            episode = run_expert_episode(env, expert, seed, config.max_steps, frame)
            demos.simulated_frames += len(episode.frames)
            if episode.success_steps >= config.min_success_steps and len(episode.frames) >= 2:
                save(episode)
                demos.seeds.append(seed)
                demos.success_steps.append(episode.success_steps)
                demos.frames += len(episode.frames)
                bar.update(1)
            else:
                demos.rejected_seeds.append(seed)
                logger.info(
                    "%s: seed %d rejected (succeeded on %d of %d steps, need %d)",
                    suite.task,
                    seed,
                    episode.success_steps,
                    len(episode.frames),
                    config.min_success_steps,
                )
                if len(demos.rejected_seeds) > config.max_retries:
                    raise CollectionError(
                        f"the expert for {suite.task} failed {len(demos.rejected_seeds)} episodes "
                        f"(seeds {demos.rejected_seeds}; needs success on >= {config.min_success_steps} of "
                        f"{config.max_steps * suite.success_steps_per_step} "
                        f"{'simulator ' if suite.success_steps_per_step > 1 else ''}steps) "
                        f"and kept only {len(demos.seeds)} of {config.episodes}; "
                        "raise --max-retries or --max-steps, or pick another task"
                    )
            bar.set_postfix(rejected=len(demos.rejected_seeds))
            seed += 1
    return demos


def collect(config: CollectConfig) -> CollectResult:
    """Collect ``config.episodes`` successful expert episodes into a LeRobotDataset at ``config.root``."""
    suite = Suite.of(config.task)
    with StagedDataset(config.root, overwrite=config.overwrite) as staged:
        env = suite.make_env(config)
        with contextlib.closing(env):
            start = time.perf_counter()
            dataset = staged.create(
                repo_id=config.repo_id,
                fps=suite.fps,
                features=suite.features(env, config),
                robot_type=suite.robot_type,
                use_videos=False,
                image_writer_threads=config.image_writer_threads,
            )

            def save(episode: Episode) -> None:
                for frame in episode.frames:
                    dataset.add_frame({**frame, "task": suite.task})
                dataset.save_episode()

            demos = collect_episodes(env, config, save)
            staging = staged.finalize()
            seconds = time.perf_counter() - start
            info = {
                "task": suite.task,
                "suite": suite.name,
                "repo_id": config.repo_id,
                "scene_stream": DEMO_STREAM,
                **({"success_rule": env.success_rule.name} if isinstance(env, AdroitPointCloudEnv) else {}),
                "episode_seeds": demos.seeds,
                "rejected_seeds": demos.rejected_seeds,
                "success_steps": demos.success_steps,
                "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
                "fps": suite.fps,
                "frames": demos.frames,
                "seconds": round(seconds, 2),
            }
        (staging / COLLECTION_INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")
        root = staged.commit()
    return CollectResult(
        root=root,
        task=suite.task,
        episodes=len(demos.seeds),
        frames=demos.frames,
        seeds=demos.seeds,
        failed_seeds=demos.rejected_seeds,
        seconds=seconds,
        simulated_frames=demos.simulated_frames,
        success_steps=demos.success_steps,
    )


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
        "--no-image",
        dest="include_image",
        action="store_false",
        help="do not record observation.image (point cloud and state only)",
    )
    add_writer_arguments(p)
    return p


def _write(args: argparse.Namespace) -> str:
    result = collect(CollectConfig(**vars(args)))  # the options are named as the fields
    return (
        f"{result.task}: {result.episodes} episodes, {result.frames} frames in {result.seconds:.1f} s "
        f"({result.frames_per_second:.1f} frames/s; {len(result.failed_seeds)} rejected: "
        f"{result.failed_seeds}) -> {result.root}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``lerobot-pocketdp3-collect``."""
    return run_cli(_parser(), argv, _write, errors=(ValueError, FileExistsError, CollectionError))


if __name__ == "__main__":
    sys.exit(main())
