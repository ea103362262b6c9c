"""What the point-cloud envs of every suite share: argument checks, spaces, the lazy simulator, pickling, rendering,
and how LeRobot builds them.

Each suite's env (:mod:`.metaworld`, :mod:`.adroit`) subclasses :class:`PointCloudSimEnv` and adds its simulator
(``_make_sim``), its ``reset`` and its ``step``. A simulator object offers ``render(rgb, depth) -> (rgb, depth)``
and ``close()``; it is built on the first reset, so an env can be pickled into a vector env's worker process
before any simulator exists, and is rebuilt there.

Each suite's ``EnvConfig`` subclasses :class:`PointCloudEnvConfig`, which builds the envs the way the installed
LeRobot asks (:mod:`lerobot_pocketdp3.compat`): through ``sim_settings()`` (LeRobot 0.7: a Gymnasium env id that
importing this package registers, built by LeRobot's own vector env) or ``create_envs()`` (LeRobot 0.6: gymnasium
vector envs of :class:`PointCloudEnvFactory`, one per task).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.envs.configs import EnvConfig

from lerobot_pocketdp3 import compat
from lerobot_pocketdp3.envs.scenes import SceneStream, next_evaluation_round, scene_seed
from lerobot_pocketdp3.envs.vector import make_vector_envs

logger = logging.getLogger(__name__)

GYM_NAMESPACE = "lerobot_pocketdp3"
"""The namespace of the Gymnasium ids this package registers: LeRobot imports a module of that name to find them."""


class PointCloudSimEnv(gym.Env):
    """Base of the suites' envs: observation ``pointcloud`` (N, 3) float32 and ``agent_pos`` (S,) float32, optional
    ``pixels`` (H, W, 3) uint8, actions in [-1, 1]^A."""

    metadata = {"render_modes": ["rgb_array"]}

    def _setup(
        self,
        *,
        n_points: int,
        image_size: int,
        episode_length: int,
        use_pixels: bool,
        fast_render: bool,
        render_mode: str | None,
        scene_stream: SceneStream,
        state_dim: int,
        action_dim: int,
        scene_round: int = 0,
    ) -> None:
        """Checks the common arguments and sets the attributes, spaces and episode state every suite's env has."""
        scene_seed(0, scene_stream, scene_round)  # validates the stream name and the round
        for name, value in (("n_points", n_points), ("image_size", image_size)):
            if value <= 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.n_points = n_points
        self.image_size = image_size
        self.episode_length = episode_length
        self._max_episode_steps = episode_length  # read by lerobot-eval
        self.use_pixels = use_pixels
        self.fast_render = fast_render
        self.render_mode = render_mode
        self.scene_stream = scene_stream
        self.scene_round = int(scene_round)
        self.action_dim = action_dim
        obs = {
            "pointcloud": spaces.Box(-np.inf, np.inf, shape=(n_points, 3), dtype=np.float32),
            "agent_pos": spaces.Box(-np.inf, np.inf, shape=(state_dim,), dtype=np.float32),
        }
        if use_pixels:
            obs["pixels"] = spaces.Box(0, 255, shape=(image_size, image_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(action_dim,), dtype=np.float32)
        self._sim: Any = None
        self._raw_obs: np.ndarray | None = None
        self._last_rgb: np.ndarray | None = None
        self._steps = 0
        self._success_steps = 0
        self._needs_reset = True

    def _make_sim(self) -> Any:
        """The suite's simulator (built on first use, in the process that steps the env)."""
        raise NotImplementedError

    # -- pickling: the simulator is rebuilt lazily in the new process ------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_sim=None, _raw_obs=None, _last_rgb=None, _needs_reset=True)
        return state

    def _ensure_sim(self) -> Any:
        if self._sim is None:
            self._sim = self._make_sim()
        return self._sim

    def _checked_action(self, action: np.ndarray, hint: str = "") -> np.ndarray:
        """(A,) float64 in [-1, 1]: refuses stepping before reset, a wrong shape and NaN/inf, each in one line."""
        if self._needs_reset or self._sim is None:
            raise RuntimeError(f"{self.task_description}: call reset() before step() (and after an episode ends)")
        act = np.asarray(action, dtype=np.float64).reshape(-1)
        if act.shape != (self.action_dim,):
            raise ValueError(
                f"{self.task_description}: action must have shape ({self.action_dim},), got {np.shape(action)}{hint}"
            )
        if not np.all(np.isfinite(act)):
            raise ValueError(f"action must be finite, got {act.tolist()}")
        return np.clip(act, -1.0, 1.0)

    def render(self) -> np.ndarray:
        """The current RGB frame, (H, W, 3) uint8 (rendered on demand when ``use_pixels`` is off)."""
        if self._last_rgb is not None:
            return self._last_rgb
        rgb, _ = self._ensure_sim().render(rgb=True, depth=False)
        return rgb

    @property
    def expert_observation(self) -> np.ndarray:
        """The simulator's own observation vector, as the suite's expert reads it."""
        if self._raw_obs is None:
            raise RuntimeError(f"{self.task_description}: call reset() first")
        return self._raw_obs

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None


def register_gym_env(env_id: str, entry_point: str) -> None:
    """Registers ``env_id`` (``lerobot_pocketdp3/<Name>-v0``) with Gymnasium, once; ``gym.make(env_id, task=...)``
    builds the suite's env."""
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=entry_point, disable_env_checker=True)


@dataclass(frozen=True)
class PointCloudEnvFactory:
    """Picklable env factory for gymnasium vector envs: one suite env of ``task``, frozen after its episode ends
    where LeRobot has the wrapper for it (:func:`lerobot_pocketdp3.compat.freeze_after_episode_end`), so a finished
    sub-env stops simulating and rendering while lerobot-eval waits for the others in its batch."""

    env_class: ClassVar[type[PointCloudSimEnv]]
    task: str
    kwargs: tuple[tuple[str, Any], ...] = ()
    freeze_after_episode_end: bool = True

    def __call__(self) -> gym.Env:
        env: gym.Env = self.env_class(self.task, **dict(self.kwargs))
        return compat.freeze_after_episode_end(env) if self.freeze_after_episode_end else env


@compat.env_creation
@dataclass
class PointCloudEnvConfig(EnvConfig):
    """The ``EnvConfig`` body the suites share; a suite sets the class attributes and ``tasks``, ``gym_kwargs``.

    ``make_env`` builds one vector env of ``n_envs`` copies per task: from :meth:`sim_settings` on LeRobot 0.7
    (one task per config there), from :meth:`vector_envs` on LeRobot 0.6.
    """

    env_id: ClassVar[str]  # the registered Gymnasium id
    factory: ClassVar[type[PointCloudEnvFactory]]
    control_mode: ClassVar[str]  # what an action commands, in LeRobot 0.7's terms: "delta" or "position"
    robot_type: ClassVar[str]

    @property
    def tasks(self) -> list[str]:
        """The canonical names of the tasks in ``task`` (one, or a comma-separated list)."""
        raise NotImplementedError

    def require_simulator(self) -> None:
        """Raises ImportError naming the extra to install when the suite's simulator is missing (cheap check)."""

    def task_description(self, task: str) -> str:
        """The task's description, as the env reports it."""
        return task

    @property
    def package_name(self) -> str:
        return GYM_NAMESPACE

    @property
    def gym_id(self) -> str:
        return self.env_id

    def vector_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{task name: {0: VectorEnv of n_envs copies}}; async envs start their workers by forkserver."""
        self.require_simulator()
        kwargs = tuple(sorted({**self.gym_kwargs, "scene_round": next_evaluation_round(self)}.items()))
        return make_vector_envs(lambda task: self.factory(task, kwargs), self.tasks, n_envs, use_async_envs)

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot 0.7's description of the env: its Gymnasium integration builds ``gym.make(env_id, task=...,
        **gym_kwargs)``. The env also returns ``pixels``, even with ``use_pixels`` off: LeRobot 0.7 renders its
        evaluation videos from the RGB observation and has no other way to get a frame."""
        self.require_simulator()
        tasks = self.tasks
        if len(tasks) != 1:
            raise ValueError(
                f"LeRobot {compat.lerobot_version()} builds one task per env config: pass one task in "
                f"--env.task and run once per task, got {self.task!r}"
            )
        kwargs = self.gym_kwargs
        if "use_pixels" in kwargs and not kwargs["use_pixels"]:
            logger.info(
                "%s: pixels on, LeRobot %s renders its videos from the env's RGB observation",
                self.type,
                compat.lerobot_version(),
            )
            kwargs = {**kwargs, "use_pixels": True}
        return {
            "type": "gym",
            "task": tasks[0],
            "fps": self.fps,
            "control_mode": self.control_mode,
            "semantics": f"{self.type}-{self.control_mode}-v1",
            "robot_type": self.robot_type,
            "kwargs": {
                "gym_id": self.gym_id,
                # fresh evaluation scenes at every build (lerobot-train builds once per evaluation)
                "gym_kwargs": {"task": tasks[0], **kwargs, "scene_round": next_evaluation_round(self)},
                "disable_env_checker": self.disable_env_checker,
                "instruction": self.task_description(tasks[0]),
            },
        }
