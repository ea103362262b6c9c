"""What the point-cloud envs of every suite share: the simulator's MuJoCo camera (rendering, its errors, depth ->
points), argument checks, spaces, scene streams, the lazy simulator, pickling, dataset features, and how LeRobot
builds them.

A suite (:mod:`.metaworld`, :mod:`.adroit`) supplies only what is its own: its task table lookups, its simulator
(a :class:`MujocoSimulation` with a :class:`MujocoCamera`), its expert and its success test. Its env subclasses
:class:`PointCloudSimEnv` and adds ``_make_sim``, ``_reset_sim`` (the simulator's reset from the scene stream's
seed) and ``step``. The simulator is built on the first reset, so an env can be pickled into a vector env's worker
process before any simulator exists, and is rebuilt there. A closed env's simulator is kept for the next env of the
same settings in the same process (LeRobot builds a new batch of envs for every evaluation; building a simulator and
its renderer costs more than many steps): a reset sets every state an episode reads, so a kept simulator runs the
same episodes as a new one.

Each suite's ``EnvConfig`` subclasses :class:`PointCloudEnvConfig`, which builds the envs the way the installed
LeRobot asks (:mod:`lerobot_pocketdp3.compat`): through ``sim_settings()`` (LeRobot 0.7: a Gymnasium env id that
importing this package registers, built by LeRobot's own vector env) or ``create_envs()`` (LeRobot 0.6: gymnasium
vector envs of :class:`PointCloudEnvFactory`, one per task).

Headless machines render through EGL: set ``MUJOCO_GL=egl`` before the process starts (the Makefile and the tests
do; Mesa's llvmpipe on a machine without a GPU). Where no GL backend works, the first ``reset()`` raises
:class:`RenderingUnavailableError` saying what to set.
"""

from __future__ import annotations

import atexit
import importlib.util
import itertools
import logging
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_pocketdp3 import compat
from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD
from lerobot_pocketdp3.depth import DepthToPointCloud, PointCloudSettings
from lerobot_pocketdp3.envs.scenes import (
    DEMO_STREAM,
    EVAL_STREAM,
    SceneStream,
    next_evaluation_round,
    scene_seed,
    simulator_seed,
)
from lerobot_pocketdp3.envs.vector import make_vector_envs
from lerobot_pocketdp3.pointcloud import CameraIntrinsics, CameraPose, CropBox

__all__ = [
    "GYM_NAMESPACE",
    "MujocoCamera",
    "MujocoSimulation",
    "PointCloudEnvConfig",
    "PointCloudEnvFactory",
    "PointCloudSimEnv",
    "RenderingUnavailableError",
    "close_idle_simulations",
    "import_mujoco",
    "register_suite_env",
    "rendering_error",
    "require_modules",
]

logger = logging.getLogger(__name__)

GYM_NAMESPACE = "lerobot_pocketdp3"
"""The namespace of the Gymnasium ids this package registers: LeRobot imports a module of that name to find them."""

_FAST_RENDER_OFF_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION")

VIDEO_ENVS = 10
"""How many envs of one build render the frames of LeRobot's evaluation videos when pixels are off, unless the config's
``video_envs`` says otherwise: LeRobot records the first envs of a batch, lerobot-eval 10 of them."""

TRAIN_VIDEO_ENVS = 4
"""How many episodes of each evaluation lerobot-train records: the ``video_envs`` that renders no frame it drops."""

_video_builds = itertools.count()
_envs_per_video_build: Counter[int] = Counter()


def _claim_video_frames(video_build: int, video_envs: int) -> bool:
    """Whether the next env of ``video_build`` built in this process is one of its first ``video_envs``."""
    _envs_per_video_build[video_build] += 1
    return _envs_per_video_build[video_build] <= video_envs


MAX_IDLE_SIMULATIONS = 64
"""How many closed envs' simulators one process keeps for later envs (beyond it, a closed env's is freed)."""

_idle_simulations: dict[tuple[Any, ...], list[MujocoSimulation]] = {}
_idle_pid: int | None = None  # the process the kept simulators belong to (a forked child builds its own)


def _take_idle_simulation(key: tuple[Any, ...]) -> MujocoSimulation | None:
    """A kept simulator built with the settings ``key`` in this process, if any."""
    if _idle_pid != os.getpid():
        return None
    kept = _idle_simulations.get(key)
    return kept.pop() if kept else None


def _keep_idle_simulation(key: tuple[Any, ...], sim: MujocoSimulation) -> None:
    """Keeps a closed env's simulator for the next env of the same settings, or frees it when the process keeps
    :data:`MAX_IDLE_SIMULATIONS` already."""
    global _idle_pid
    if _idle_pid != os.getpid():
        _idle_simulations.clear()  # a forked child's copies: never used, never freed here
        if _idle_pid is None:
            atexit.register(close_idle_simulations)
        _idle_pid = os.getpid()
    if sum(map(len, _idle_simulations.values())) >= MAX_IDLE_SIMULATIONS:
        sim.close()
        return
    _idle_simulations.setdefault(key, []).append(sim)


def close_idle_simulations() -> None:
    """Frees the simulators (and their GL contexts) that closed envs left for later envs in this process."""
    if _idle_pid == os.getpid():
        for kept in _idle_simulations.values():
            while kept:
                kept.pop().close()
    _idle_simulations.clear()


class RenderingUnavailableError(RuntimeError):
    """MuJoCo cannot render offscreen on this machine."""


def rendering_error(err: BaseException) -> RenderingUnavailableError:
    """The one error of a MuJoCo that cannot render: what failed, the ``MUJOCO_GL`` in effect, and what to set."""
    gl = os.environ.get("MUJOCO_GL")
    setting = f"MUJOCO_GL={gl!r}" if gl else "MUJOCO_GL unset (MuJoCo then uses GLFW, which needs a display)"
    return RenderingUnavailableError(
        f"MuJoCo cannot render offscreen with {setting} ({type(err).__name__}: {err}). "
        "Headless machines need EGL: set MUJOCO_GL=egl before the process starts and install Mesa's EGL driver "
        "(Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri), or use MUJOCO_GL=glfw on a machine with a display."
    )


def require_modules(env_name: str, modules: Sequence[str], hint: str) -> None:
    """Raise ImportError naming ``hint`` (the extra to install) when one of ``modules`` is missing (cheap check:
    nothing is imported). The plugin itself needs no simulator (a real robot has none); only the envs do."""
    for module in modules:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):  # a module set to None in sys.modules, or a broken install
            found = False
        if not found:
            raise ImportError(f"the {env_name} env needs {module!r}, which is not installed: {hint}")


def import_mujoco() -> Any:
    """``mujoco``, imported; a GL problem at import time (EGL/OSMesa) is a :class:`RenderingUnavailableError`."""
    try:
        import mujoco
    except ImportError:
        raise
    except Exception as err:
        raise rendering_error(err) from err
    return mujoco


class MujocoCamera:
    """One camera of a MuJoCo model: its renderer (RGB and metric depth of ``image_size`` x ``image_size``), its
    intrinsics and the depth -> points converter of its crop box (:class:`lerobot_pocketdp3.depth.DepthToPointCloud`,
    the camera's pose read from the data every frame).

    Args:
        mujoco: the imported ``mujoco`` module.
        model: the model to render (the camera is ``cam_id`` of it).
        cam_id: the camera's index.
        image_size: image side in pixels.
        box: the task's crop box (world frame).
        n_points: points per cloud.
        fast_render: no multisampling, shadows or reflections (depth is unchanged).
        label: how errors name the task and camera.
    """

    def __init__(
        self,
        mujoco: Any,
        model: Any,
        cam_id: int,
        *,
        image_size: int,
        box: CropBox,
        n_points: int,
        fast_render: bool,
        label: str,
    ) -> None:
        self._mujoco = mujoco
        self.cam_id = cam_id
        self.fast_render = fast_render
        self.label = label
        if fast_render:
            model.vis.quality.offsamples = 0  # no multisampling (costly on a software renderer)
        self.fovy = float(model.cam_fovy[cam_id])
        self.intrinsics = CameraIntrinsics.from_fovy(self.fovy, width=image_size, height=image_size)
        self.points = DepthToPointCloud(
            PointCloudSettings(box=box, intrinsics=self.intrinsics, n_points=n_points), name=label
        )
        self.renderer = self.make_renderer(model, image_size, image_size)

    @staticmethod
    def make_renderer(model: Any, height: int, width: int) -> Any:
        """A ``mujoco.Renderer``; a machine that cannot render gets :class:`RenderingUnavailableError`."""
        import mujoco

        try:
            return mujoco.Renderer(model, height=height, width=width)
        except Exception as err:
            raise rendering_error(err) from err

    def pose(self, data: Any) -> CameraPose:
        """The camera's world pose in ``data`` (after kinematics)."""
        return CameraPose.from_arrays(data.cam_xpos[self.cam_id], data.cam_xmat[self.cam_id])

    def render(self, data: Any, rgb: bool, depth: bool = True) -> tuple[np.ndarray | None, np.ndarray | None]:
        """RGB (H, W, 3) uint8 and metric depth (H, W) float32 of ``data``, as asked (new arrays)."""
        r = self.renderer
        r.update_scene(data, camera=self.cam_id)
        if self.fast_render:
            for flag in _FAST_RENDER_OFF_FLAGS:
                r.scene.flags[getattr(self._mujoco.mjtRndFlag, flag)] = False
        image = r.render() if rgb else None  # render() returns a new array each call
        depth_image = None
        if depth:
            r.enable_depth_rendering()
            try:
                depth_image = r.render()
            finally:
                r.disable_depth_rendering()
        return image, depth_image

    def pointcloud(self, depth: np.ndarray, data: Any) -> np.ndarray:
        """(H, W) metric depth rendered from ``data`` -> (n_points, 3) float32 world points."""
        try:
            return self.points.from_metres(depth, self.pose(data))
        except ValueError as err:
            raise ValueError(f"{self.label}: {err}") from err

    def close(self) -> None:
        self.renderer.close()


class MujocoSimulation:
    """A suite's simulator: its env, the :class:`MujocoCamera` ``camera`` it renders, and ``render_data`` (the
    MuJoCo data the camera sees; ``_before_render`` brings it up to date)."""

    camera: MujocoCamera

    @property
    def render_data(self) -> Any:
        return self.env.data

    def _before_render(self) -> None:
        """Brings ``render_data`` up to date with the simulator (nothing when the camera renders the simulator)."""

    def render(self, rgb: bool, depth: bool = True) -> tuple[np.ndarray | None, np.ndarray | None]:
        """RGB (H, W, 3) uint8 and metric depth (H, W) float32 of the current state, as asked."""
        self._before_render()
        return self.camera.render(self.render_data, rgb, depth)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.camera.intrinsics

    def camera_pose(self) -> CameraPose:
        return self.camera.pose(self.render_data)

    def pointcloud(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth of the last :meth:`render` -> (n_points, 3) float32."""
        return self.camera.pointcloud(depth, self.render_data)

    def agent_pos(self) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        self.camera.close()
        self.env.close()


class PointCloudSimEnv(gym.Env):
    """Base of the suites' envs: observation ``pointcloud`` (N, 3) float32 and ``agent_pos`` (S,) float32, optional
    ``pixels`` (H, W, 3) uint8, actions in [-1, 1]^A.

    Every reset, seeded or not, draws the simulator's seed from the env's scene stream and round
    (:func:`lerobot_pocketdp3.envs.scenes.simulator_seed`). A suite sets ``state_names`` (and passes the action's
    names: the dataset features) and ``demo_kwargs`` (the arguments of a demonstration env besides the demo stream).
    """

    metadata = {"render_modes": ["rgb_array"]}
    state_names: ClassVar[tuple[str, ...]]  # the names of ``agent_pos``'s values (the dataset's state names)
    demo_kwargs: ClassVar[dict[str, Any]] = {}

    def __init__(
        self,
        *,
        episode_length: int,
        use_pixels: bool,
        action_names: Sequence[str],
        n_points: int = 512,
        image_size: int = 128,
        fast_render: bool = True,
        render_mode: str | None = "rgb_array",
        scene_stream: SceneStream = EVAL_STREAM,
        scene_round: int = 0,
        video_build: int | None = None,
        video_envs: int = VIDEO_ENVS,
    ) -> None:
        """Checks the arguments every suite's env takes and sets its attributes, spaces and episode state.

        Args:
            episode_length: env steps per episode (truncated after).
            use_pixels: also return ``pixels``, the camera's RGB image.
            action_names: the names of the action's values.
            n_points: points per cloud.
            image_size: the camera's image side in pixels (depth and RGB).
            fast_render: no multisampling, shadows or reflections (depth is unchanged).
            render_mode: "rgb_array" or None.
            scene_stream: "eval" (what LeRobot-built envs use) or "demo" (demonstration collection).
            scene_round: the evaluation round (:mod:`lerobot_pocketdp3.envs.scenes`).
            video_build: with ``use_pixels`` off, ``pixels`` anyway, for a LeRobot that records its videos from
                the RGB observation (0.7): the first ``video_envs`` envs built in this process with the same
                ``video_build`` render them, the others return black frames (the same shape and dtype), so that
                a batch renders RGB only where LeRobot records it. Nothing else changes: the point cloud comes
                from its own depth pass either way.
            video_envs: how many envs of a ``video_build`` render RGB (0: none).
        """
        scene_seed(0, scene_stream, scene_round)  # validates the stream name and the round
        for name, value in (("n_points", n_points), ("image_size", image_size)):
            if value <= 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        if video_envs < 0:
            raise ValueError(f"video_envs must be 0 or more, got {video_envs}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.n_points = n_points
        self.image_size = image_size
        self.episode_length = episode_length
        self._max_episode_steps = episode_length  # read by lerobot-eval
        self.use_pixels = use_pixels
        # which pixels this env returns: rendered, black or none
        self._renders_rgb = use_pixels or (video_build is not None and _claim_video_frames(video_build, video_envs))
        self._black_rgb: np.ndarray | None = None
        if video_build is not None and not self._renders_rgb:
            self._black_rgb = np.zeros((image_size, image_size, 3), dtype=np.uint8)
            self._black_rgb.flags.writeable = False
        self.fast_render = fast_render
        self.render_mode = render_mode
        self.scene_stream = scene_stream
        self.scene_round = int(scene_round)
        self.action_names = tuple(action_names)
        self.action_dim = len(self.action_names)
        obs = {
            "pointcloud": spaces.Box(-np.inf, np.inf, shape=(n_points, 3), dtype=np.float32),
            "agent_pos": spaces.Box(-np.inf, np.inf, shape=(len(self.state_names),), dtype=np.float32),
        }
        if use_pixels or video_build is not None:
            obs["pixels"] = spaces.Box(0, 255, shape=(image_size, image_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.action_dim,), dtype=np.float32)
        self._sim: Any = None
        self._raw_obs: np.ndarray | None = None
        self._last_rgb: np.ndarray | None = None
        self._steps = 0
        self._success_steps = 0
        self._needs_reset = True

    @classmethod
    def for_demonstrations(cls, task: str, **kwargs: Any) -> PointCloudSimEnv:
        """The env of a demonstration collection: the demo scene stream, whole episodes; ``kwargs`` are the env's
        own arguments (``n_points``, ``episode_length``, ``use_pixels``, a suite's)."""
        return cls(task, scene_stream=DEMO_STREAM, **{**cls.demo_kwargs, **kwargs})

    # -- what a suite supplies -----------------------------------------------------------------------
    def _make_sim(self) -> MujocoSimulation:
        """The suite's simulator (built on first use, in the process that steps the env)."""
        raise NotImplementedError

    def _sim_settings(self) -> tuple[Any, ...]:
        """Everything :meth:`_make_sim` builds from (hashable): envs with the same settings share kept simulators."""
        raise NotImplementedError

    def _reset_sim(self, sim: Any, sim_seed: int) -> np.ndarray:
        """Resets the simulator to the scene of ``sim_seed``; returns its own observation vector (the expert's)."""
        raise NotImplementedError

    def _reset_episode(self) -> None:
        """Per-episode state of the suite, cleared at every reset."""

    # -- pickling: the simulator is rebuilt lazily in the new process ------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_sim=None, _raw_obs=None, _last_rgb=None, _needs_reset=True)
        return state

    def _ensure_sim(self) -> Any:
        if self._sim is None:
            self._sim = _take_idle_simulation(self._sim_key()) or self._make_sim()
        return self._sim

    def _sim_key(self) -> tuple[Any, ...]:
        return (type(self), *self._sim_settings())

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A new episode; ``seed`` picks the scene within the env's scene stream and round, and an unseeded reset
        draws its scene number from the env's generator (never the simulator's own next draw)."""
        super().reset(seed=seed)
        sim = self._ensure_sim()
        self._raw_obs = self._reset_sim(sim, simulator_seed(seed, self.scene_stream, self.np_random, self.scene_round))
        self._steps = 0
        self._success_steps = 0
        self._needs_reset = False
        self._reset_episode()
        return self._observe(), {"is_success": False, "success_steps": 0}

    def _observe(self) -> dict[str, np.ndarray]:
        sim = self._ensure_sim()
        rgb, depth = sim.render(rgb=self._renders_rgb)
        return self._with_pixels({"pointcloud": sim.pointcloud(depth), "agent_pos": sim.agent_pos()}, rgb)

    def _with_pixels(self, obs: dict[str, np.ndarray], rgb: np.ndarray | None) -> dict[str, np.ndarray]:
        """``obs`` with its ``pixels``: ``rgb`` where this env renders them, black where it only fills the key
        (``video_build``), none without pixels. A black frame is not kept for :meth:`render`."""
        self._last_rgb = rgb
        if rgb is None:
            rgb = self._black_rgb
        if rgb is not None:
            obs["pixels"] = rgb
        return obs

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

    def dataset_features(self, include_image: bool = True) -> dict[str, dict]:
        """The LeRobotDataset feature spec of this env's demonstrations (the observation's keys as LeRobot names
        them: point cloud, state, RGB image unless ``include_image`` is off, action)."""
        features = {
            OBS_POINTCLOUD: {"dtype": "float32", "shape": (self.n_points, 3), "names": ["points", "xyz"]},
            OBS_STATE: {"dtype": "float32", "shape": (len(self.state_names),), "names": list(self.state_names)},
            OBS_IMAGE: {
                "dtype": "image",
                "shape": (self.image_size, self.image_size, 3),
                "names": ["height", "width", "channels"],
            },
            ACTION: {"dtype": "float32", "shape": (self.action_dim,), "names": list(self.action_names)},
        }
        if not include_image:
            del features[OBS_IMAGE]
        return features

    def close(self) -> None:
        """Ends the env; its simulator is kept for the next env of the same settings in this process
        (:func:`close_idle_simulations` frees those)."""
        if self._sim is not None:
            sim, self._sim = self._sim, None
            _keep_idle_simulation(self._sim_key(), sim)


@dataclass(frozen=True)
class PointCloudEnvFactory:
    """Picklable env factory for gymnasium vector envs: one ``env_class`` env of ``task``, frozen after its episode
    ends where LeRobot has the wrapper for it (:func:`lerobot_pocketdp3.compat.freeze_after_episode_end`), so a
    finished sub-env stops simulating and rendering while lerobot-eval waits for the others in its batch. A suite's
    factory class comes from :func:`register_suite_env`."""

    env_class: ClassVar[type[PointCloudSimEnv]]
    task: str
    kwargs: tuple[tuple[str, Any], ...] = ()
    freeze_after_episode_end: bool = True

    def __call__(self) -> gym.Env:
        env: gym.Env = self.env_class(self.task, **dict(self.kwargs))
        return compat.freeze_after_episode_end(env) if self.freeze_after_episode_end else env


_SUITE_ENVS: dict[type[PointCloudSimEnv], tuple[str, type[PointCloudEnvFactory]]] = {}


def register_suite_env(env_class: type[PointCloudSimEnv]) -> tuple[str, type[PointCloudEnvFactory]]:
    """Registers ``lerobot_pocketdp3/<Name>-v0`` for ``env_class`` (``<Name>Env``) with Gymnasium, once
    (``gym.make(env_id, task=...)`` builds the suite's env), and returns that id and the suite's factory class,
    ``<Name>EnvFactory``, which the suite's module binds under that name (so it pickles)."""
    if env_class not in _SUITE_ENVS:
        env_id = f"{GYM_NAMESPACE}/{env_class.__name__.removesuffix('Env')}-v0"
        if env_id not in gym.registry:
            entry_point = f"{env_class.__module__}:{env_class.__name__}"
            gym.register(id=env_id, entry_point=entry_point, disable_env_checker=True)
        factory = type(
            f"{env_class.__name__}Factory",
            (PointCloudEnvFactory,),
            {
                "env_class": env_class,
                "__module__": env_class.__module__,
                "__doc__": f"Picklable factory of one :class:`{env_class.__name__}` (:class:`PointCloudEnvFactory`).",
            },
        )
        _SUITE_ENVS[env_class] = (env_id, factory)
    return _SUITE_ENVS[env_class]


def _default_features_map() -> dict[str, str]:
    return {ACTION: ACTION, "pointcloud": OBS_POINTCLOUD, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}


@compat.env_creation
@dataclass
class PointCloudEnvConfig(EnvConfig):
    """The ``EnvConfig`` body the suites share; a suite sets the class attributes, the defaults of the fields and
    :meth:`canonical_task` / :meth:`action_dim`.

    ``make_env`` builds one vector env of ``n_envs`` copies per task: from :meth:`sim_settings` on LeRobot 0.7
    (one task per config there), from :meth:`vector_envs` on LeRobot 0.6. The features are the env's observation
    (``pointcloud``, ``agent_pos``, ``pixels`` with ``use_pixels``) and the action.
    """

    env_class: ClassVar[type[PointCloudSimEnv]]  # the suite's env (registered by :func:`register_suite_env`)
    control_mode: ClassVar[str]  # what an action commands, in LeRobot 0.7's terms: "delta" or "position"
    robot_type: ClassVar[str]
    suite_name: ClassVar[str]  # how errors name the suite's tasks
    gym_fields: ClassVar[tuple[str, ...]] = ("n_points", "image_size", "episode_length", "use_pixels", "fast_render")
    """The fields passed to the env as they are (:attr:`gym_kwargs`)."""

    episode_length: int = 0
    n_points: int = 512
    image_size: int = 128
    use_pixels: bool = False
    fast_render: bool = True
    video_envs: int = VIDEO_ENVS
    """With ``use_pixels`` off on LeRobot 0.7, how many envs of each evaluation batch render the RGB frames LeRobot
    makes its videos from; the others return black frames (point clouds and results are the same either way).
    lerobot-eval records 10 episodes, lerobot-train's evaluations :data:`TRAIN_VIDEO_ENVS`; 0 renders none. Earlier
    LeRobots render their frames on demand and need no such count."""
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=_default_features_map)

    def __post_init__(self) -> None:
        # Validates the names (one clear error with close matches) and spells them as the task table does, so that
        # LeRobot's task groups (`make_env` splits `task`) are the env's own names.
        self.task = ",".join(self.tasks)
        self.require_simulator()
        for name in ("n_points", "image_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"env.{name} must be positive, got {getattr(self, name)}")
        if self.video_envs < 0:
            raise ValueError(f"env.video_envs must be 0 or more, got {self.video_envs=}")
        self.features[ACTION] = PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim(),))
        # FeatureType has no point-cloud member; LeRobot's dataset code also types it STATE.
        self.features["pointcloud"] = PolicyFeature(type=FeatureType.STATE, shape=(self.n_points, 3))
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(len(self.env_class.state_names),))
        if self.use_pixels:
            self.features["pixels"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
            )
        else:
            self.features.pop("pixels", None)

    def canonical_task(self, name: str) -> str:
        """The task table's name of ``name`` (ValueError with close matches when unknown)."""
        raise NotImplementedError

    def action_dim(self) -> int:
        """The action size of the config's tasks."""
        raise NotImplementedError

    @property
    def tasks(self) -> list[str]:
        """The canonical names of the tasks in ``task`` (one, or a comma-separated list)."""
        names = [t.strip() for t in (self.task or "").split(",") if t.strip()]
        if not names:
            raise ValueError(f"env.task must name at least one {self.suite_name} task, got {self.task!r}")
        return [self.canonical_task(name) for name in names]

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        """The env's arguments: the config's fields named in ``gym_fields`` (a suite names its own there)."""
        return {name: getattr(self, name) for name in self.gym_fields}

    def require_simulator(self) -> None:
        """Raises ImportError naming the extra to install when the suite's simulator is missing (cheap check)."""

    def task_description(self, task: str) -> str:
        """The task's description, as the env reports it."""
        return task

    def get_env_processors(self):
        """Identity: the observations already have the shapes and dtypes the policy expects."""
        from lerobot.processor import PolicyProcessorPipeline

        return PolicyProcessorPipeline(steps=[]), PolicyProcessorPipeline(steps=[])

    @property
    def package_name(self) -> str:
        return GYM_NAMESPACE

    @property
    def gym_id(self) -> str:
        return register_suite_env(self.env_class)[0]

    @property
    def factory(self) -> type[PointCloudEnvFactory]:
        return register_suite_env(self.env_class)[1]

    def vector_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{task name: {0: VectorEnv of n_envs copies}}; async envs start their workers by forkserver."""
        self.require_simulator()
        kwargs = tuple(sorted({**self.gym_kwargs, "scene_round": next_evaluation_round(self)}.items()))
        return make_vector_envs(lambda task: self.factory(task, kwargs), self.tasks, n_envs, use_async_envs)

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot 0.7's description of the env: its Gymnasium integration builds ``gym.make(env_id, task=...,
        **gym_kwargs)``. The env also returns ``pixels``, even with ``use_pixels`` off: LeRobot 0.7 renders its
        evaluation videos from the RGB observation and has no other way to get a frame. Only the envs it records
        render them (``video_build``: each call is a new build, since LeRobot builds once per evaluation)."""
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
                "%s: RGB rendered in the first %d envs of each batch (--env.video_envs), for LeRobot %s's "
                "evaluation videos (it records them from the env's RGB observation); the others return black frames",
                self.type,
                self.video_envs,
                compat.lerobot_version(),
            )
            kwargs = {**kwargs, "video_build": next(_video_builds), "video_envs": self.video_envs}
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
