"""MetaWorld v3 with DP3 point-cloud observations, as a gymnasium env and a LeRobot ``EnvConfig``.

Observation dict (one env; a vector env adds a leading batch axis):

* ``pointcloud``: (N, 3) float32 world-frame points, N = ``n_points`` (512), from the task's depth
  camera through :mod:`lerobot_pocketdp3.pointcloud` (crop box and camera from the task table);
* ``agent_pos``: (9,) float32, DP3's state: the ``endEffector``, ``rightEndEffector`` and
  ``leftEndEffector`` site positions;
* ``pixels``: (H, W, 3) uint8 RGB from the same camera (128 x 128), present when ``use_pixels``;
* ``depth``: (depth_height, depth_width, 1) float32 millimetres from the same camera, rendered at a real depth
  camera's resolution (480 x 640), *instead of* ``pointcloud`` when ``use_depth``: the policy's depth step
  makes the cloud, as on a robot (:mod:`lerobot_pocketdp3.depth`). The config renames it to ``depth_key``.

Actions are (4,) in [-1, 1]. Episodes are truncated after ``episode_length`` (200) steps and, by
default, terminated at the first successful step; ``info["is_success"]`` is that step's success.
``reset(seed=s)`` fixes object and goal placement: the same seed gives the same scene. Seeds go through
:func:`lerobot_pocketdp3.envs.scenes.scene_seed`: envs built by LeRobot (``EnvConfig``) draw evaluation
scenes, the collector draws demonstration scenes, and the two never meet.

The simulator and its renderer are built on the first ``reset()``, so the env object is cheap to
create and pickles into LeRobot's async (forkserver) vector envs. Headless machines render through EGL: set
``MUJOCO_GL=egl`` before the process starts (the Makefile and the tests do; Mesa's llvmpipe on a machine without a
GPU). Where no GL backend works, the first ``reset()`` raises :class:`RenderingUnavailableError` saying what to set.

With LeRobot: ``--env.type=metaworld_pointcloud --env.task=assembly-v3`` in lerobot-train and
lerobot-eval (the plugin package imports :mod:`lerobot_pocketdp3.envs`, which registers the type).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field  # noqa: E402
from typing import Any, ClassVar  # noqa: E402

import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402
from lerobot.processor import ObservationProcessorStep  # noqa: E402
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE  # noqa: E402

from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD  # noqa: E402
from lerobot_pocketdp3.envs.base import (  # noqa: E402
    GYM_NAMESPACE,
    PointCloudEnvConfig,
    PointCloudEnvFactory,
    PointCloudSimEnv,
    register_gym_env,
)
from lerobot_pocketdp3.envs.metaworld_tasks import MetaWorldTask, get_task  # noqa: E402
from lerobot_pocketdp3.envs.scenes import EVAL_STREAM, SceneStream, simulator_seed  # noqa: E402
from lerobot_pocketdp3.pointcloud import (  # noqa: E402
    DEFAULT_MIN_POINTS,
    CameraIntrinsics,
    CameraPose,
    _world_points_in_box,
    camera_rays,
    sample_fixed_size,
)

__all__ = [
    "ACTION_DIM",
    "CONTROL_FPS",
    "GYM_ID",
    "OBS_POINTCLOUD",
    "STATE_DIM",
    "STATE_SITES",
    "MetaWorldPointCloudEnv",
    "MetaWorldPointCloudEnvConfig",
    "MetaWorldPointCloudEnvFactory",
    "RenderingUnavailableError",
    "require_metaworld",
]

logger = logging.getLogger(__name__)

ACTION_DIM = 4
STATE_SITES = ("endEffector", "rightEndEffector", "leftEndEffector")
STATE_DIM = 3 * len(STATE_SITES)
CONTROL_FPS = 80
"""MetaWorld's control rate: 5 MuJoCo steps of 2.5 ms per env step."""

_FAST_RENDER_OFF_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION")


class RenderingUnavailableError(RuntimeError):
    """MuJoCo cannot render offscreen on this machine."""


SIM_EXTRA_HINT = "pip install 'lerobot_policy_pocketdp3[metaworld]'"


def require_metaworld() -> None:
    """Raise ImportError naming the extra to install when MetaWorld or MuJoCo is missing.

    The plugin itself needs neither (a real robot has no simulator); only the MetaWorld env does.
    """
    import importlib.util

    for module in ("mujoco", "metaworld"):
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):  # a module set to None in sys.modules, or a broken install
            found = False
        if not found:
            raise ImportError(
                f"the MetaWorld env needs {module!r}, which is not installed: {SIM_EXTRA_HINT} "
                "(MetaWorld 3.0.0 with mujoco 3.3.0; the policy and the real-robot path work without it)"
            )


def _rendering_error(err: BaseException) -> RenderingUnavailableError:
    gl = os.environ.get("MUJOCO_GL")
    setting = f"MUJOCO_GL={gl!r}" if gl else "MUJOCO_GL unset (MuJoCo then uses GLFW, which needs a display)"
    return RenderingUnavailableError(
        f"MuJoCo cannot render offscreen with {setting} ({type(err).__name__}: {err}). "
        "Headless machines need EGL: set MUJOCO_GL=egl before the process starts and install Mesa's EGL driver "
        "(Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri), or use MUJOCO_GL=glfw on a machine with a display."
    )


class _Simulation:
    """The MetaWorld env, its renderer and the point-cloud stages; built once per env, lazily."""

    def __init__(
        self,
        row: MetaWorldTask,
        n_points: int,
        image_size: int,
        use_pixels: bool,
        fast_render: bool,
        depth_size: tuple[int, int] | None = None,
    ) -> None:
        require_metaworld()
        try:
            import mujoco
        except ImportError:
            raise
        except Exception as err:  # an EGL/OSMesa problem surfaces at import time
            raise _rendering_error(err) from err
        import metaworld.policies
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self._mujoco = mujoco
        self.row = row
        self.n_points = n_points
        self.use_pixels = use_pixels
        self.fast_render = fast_render
        # The goal-observable class: the plain one zeroes the goal in the state vector that some
        # experts read (assembly's peg position, for one).
        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{row.name}-goal-observable"]()
        env._freeze_rand_vec = False  # new placement on every reset ...
        env.seeded_rand_vec = True  # ... drawn from env.np_random, which seed() resets
        env.max_path_length = 10**9  # our step limit is the only one (MetaWorld's is 500)
        self.env = env
        self.expert_cls = getattr(metaworld.policies, row.expert)

        model, data = env.model, env.data
        cam = row.camera
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam.name)
        if self.cam_id < 0:
            raise ValueError(f"task {row.name}: the MetaWorld model has no camera named {cam.name!r}")
        if cam.position is not None:
            model.cam_pos[self.cam_id] = cam.position
        if cam.upright:  # turn 180 degrees about the optical axis (the camera's z)
            quat = np.empty(4)
            mujoco.mju_mulQuat(quat, model.cam_quat[self.cam_id].copy(), np.array([0.0, 0.0, 0.0, 1.0]))
            model.cam_quat[self.cam_id] = quat
        if fast_render:
            model.vis.quality.offsamples = 0  # no multisampling (costly on a software renderer)
        mujoco.mj_forward(model, data)

        fovy = float(model.cam_fovy[self.cam_id])
        self.intrinsics = CameraIntrinsics.from_fovy(fovy, width=image_size, height=image_size)
        self.rays = camera_rays(self.intrinsics)
        try:
            self.renderer = mujoco.Renderer(model, height=image_size, width=image_size)
        except Exception as err:
            raise _rendering_error(err) from err
        self.site_ids = [model.site(name).id for name in STATE_SITES]
        self.depth_renderer = None
        if depth_size is not None:  # a second renderer at a real depth camera's resolution
            height, width = depth_size
            self.depth_intrinsics = CameraIntrinsics.from_fovy(fovy, width=width, height=height)
            try:
                self.depth_renderer = mujoco.Renderer(model, height=height, width=width)
            except Exception as err:
                raise _rendering_error(err) from err
            self.depth_renderer.enable_depth_rendering()

    def render_depth(self) -> np.ndarray:
        """Metric depth (depth_height, depth_width) float32 metres from the depth-sized renderer."""
        self.depth_renderer.update_scene(self.env.data, camera=self.cam_id)
        return self.depth_renderer.render().copy()

    def camera_pose(self) -> CameraPose:
        data = self.env.data
        return CameraPose.from_arrays(data.cam_xpos[self.cam_id], data.cam_xmat[self.cam_id])

    def render(self, rgb: bool, depth: bool = True) -> tuple[np.ndarray | None, np.ndarray | None]:
        """RGB (H, W, 3) uint8 and metric depth (H, W) float32 of the current state, as asked."""
        r = self.renderer
        r.update_scene(self.env.data, camera=self.cam_id)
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

    def pointcloud(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth -> (n_points, 3) float32."""
        # Back-projection and crop in one pass: the same points as crop_to_box(depth_to_world_points(...)).
        cropped = _world_points_in_box(depth, self.intrinsics, self.camera_pose(), self.row.box, self.rays)
        try:
            return sample_fixed_size(cropped, self.n_points, min_points=DEFAULT_MIN_POINTS, box=self.row.box)
        except ValueError as err:
            raise ValueError(f"task {self.row.name}, camera {self.row.camera.name}: {err}") from err

    def agent_pos(self) -> np.ndarray:
        xpos = self.env.data.site_xpos
        return np.concatenate([xpos[i] for i in self.site_ids]).astype(np.float32)

    def close(self) -> None:
        self.renderer.close()
        if self.depth_renderer is not None:
            self.depth_renderer.close()
        self.env.close()


class MetaWorldPointCloudEnv(PointCloudSimEnv):
    """One MetaWorld v3 task with DP3 observations (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}

    def __init__(
        self,
        task: str = "assembly-v3",
        *,
        n_points: int = 512,
        image_size: int = 128,
        episode_length: int = 200,
        use_pixels: bool = True,
        terminate_on_success: bool = True,
        fast_render: bool = True,
        render_mode: str | None = "rgb_array",
        scene_stream: SceneStream = EVAL_STREAM,
        scene_round: int = 0,
        use_depth: bool = False,
        depth_height: int = 480,
        depth_width: int = 640,
    ) -> None:
        super().__init__()
        self.row = get_task(task)
        self.task = self.row.name
        self.task_description = self.row.name
        self._setup(
            n_points=n_points,
            image_size=image_size,
            episode_length=episode_length,
            use_pixels=use_pixels,
            fast_render=fast_render,
            render_mode=render_mode,
            scene_stream=scene_stream,
            state_dim=STATE_DIM,
            action_dim=ACTION_DIM,
            scene_round=scene_round,
        )
        self.terminate_on_success = terminate_on_success
        self.use_depth = use_depth
        self.depth_size = (depth_height, depth_width) if use_depth else None
        if use_depth and (depth_height <= 0 or depth_width <= 0):
            raise ValueError(f"depth image size must be positive, got {depth_height} x {depth_width}")
        if use_depth:  # the depth frame in place of the point cloud
            obs = dict(self.observation_space.spaces)
            del obs["pointcloud"]
            obs = {
                "agent_pos": obs.pop("agent_pos"),
                "depth": spaces.Box(0.0, np.inf, shape=(depth_height, depth_width, 1), dtype=np.float32),
                **obs,
            }
            self.observation_space = spaces.Dict(obs)

    def _make_sim(self) -> _Simulation:
        return _Simulation(self.row, self.n_points, self.image_size, self.use_pixels, self.fast_render, self.depth_size)

    def _observe(self) -> dict[str, np.ndarray]:
        sim = self._ensure_sim()
        rgb, depth = sim.render(rgb=self.use_pixels, depth=not self.use_depth)
        if self.use_depth:  # millimetres, (H, W, 1): what LeRobot's reader gives for a recorded depth camera
            obs = {"depth": (sim.render_depth() * np.float32(1000.0))[..., None], "agent_pos": sim.agent_pos()}
        else:
            obs = {"pointcloud": sim.pointcloud(depth), "agent_pos": sim.agent_pos()}
        if rgb is not None:
            obs["pixels"] = rgb
        self._last_rgb = rgb
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        sim = self._ensure_sim()
        # MetaWorld's reset ignores its seed argument; the stream keeps demo and eval scenes apart, and an
        # unseeded reset draws its scene from the stream too (never the simulator's own next draw).
        sim.env.seed(simulator_seed(seed, self.scene_stream, self.np_random, self.scene_round))
        self._raw_obs, _ = sim.env.reset()
        sim._mujoco.mj_forward(sim.env.model, sim.env.data)  # some tasks move bodies in reset
        self._steps = 0
        self._success_steps = 0
        self._needs_reset = False
        return self._observe(), {"is_success": False, "success_steps": 0}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        act = self._checked_action(
            action,
            hint=f": a policy trained on a dataset whose action dimension is not {ACTION_DIM} cannot act in "
            "this env; train on demos collected from it (lerobot-pocketdp3-collect)",
        )
        raw_obs, reward, _, _, mw_info = self._sim.env.step(act)
        self._raw_obs = raw_obs
        self._steps += 1
        success = bool(mw_info.get("success", 0.0))
        self._success_steps += int(success)
        terminated = success and self.terminate_on_success
        truncated = self._steps >= self.episode_length and not terminated
        self._needs_reset = terminated or truncated
        info = {"is_success": success, "success_steps": self._success_steps}
        return self._observe(), float(reward), terminated, truncated, info

    # -- for the scripted expert (demo collection); `expert_observation` is MetaWorld's (39,) state with the goal --
    def make_expert(self) -> Any:
        """A fresh instance of the task's scripted expert (``metaworld.policies``)."""
        return self._ensure_sim().expert_cls()


@dataclass
class DepthObservationStep(ObservationProcessorStep):
    """The env's depth frame as the policy's depth step reads it: ``observation.depth`` (..., H, W, 1) moved channel
    first, (..., 1, H, W) as LeRobot lays out a dataset's images, and renamed to ``depth_key``.

    Its features also name the point cloud the policy's depth step makes from that frame, ``observation.pointcloud``
    (``n_points``, 3): LeRobot 0.7 admits a checkpoint only on the features the env processors produce.

    Args:
        depth_key: the policy's depth input, e.g. "observation.images.corner2_depth".
        n_points: points in the cloud the policy's depth step makes (its ``depth_n_points``).
    """

    depth_key: str = "observation.images.corner2_depth"
    n_points: int = 512

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        depth = observation.pop("observation.depth", None)
        if depth is None:
            return observation
        if depth.ndim >= 3 and depth.shape[-1] == 1:
            depth = depth.movedim(-1, -3) if hasattr(depth, "movedim") else np.moveaxis(depth, -1, -3)
        observation[self.depth_key] = depth
        return observation

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        depth = obs.pop("observation.depth", None)
        if depth is not None:
            shape = tuple(depth.shape)
            if len(shape) == 3 and shape[-1] == 1:
                shape = (1, *shape[:2])
            obs[self.depth_key] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
            obs.setdefault(OBS_POINTCLOUD, PolicyFeature(type=FeatureType.STATE, shape=(self.n_points, 3)))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


class MetaWorldPointCloudEnvFactory(PointCloudEnvFactory):
    """Picklable factory of one :class:`MetaWorldPointCloudEnv` (see :class:`.base.PointCloudEnvFactory`)."""

    env_class = MetaWorldPointCloudEnv


GYM_ID = f"{GYM_NAMESPACE}/MetaWorldPointCloud-v0"
register_gym_env(GYM_ID, f"{__name__}:MetaWorldPointCloudEnv")


@EnvConfig.register_subclass("metaworld_pointcloud")
@dataclass
class MetaWorldPointCloudEnvConfig(PointCloudEnvConfig):
    """``--env.type=metaworld_pointcloud``: MetaWorld v3 with DP3 point clouds.

    ``task`` is one task name or, on LeRobot 0.6, a comma-separated list (one vector env per task). With
    ``use_depth`` the env returns the depth frame in place of the point cloud, renamed to ``depth_key`` for the
    policy's depth step; ``n_points`` is then the size of the cloud that step makes (the checkpoint's
    ``depth_n_points``), which LeRobot 0.7 checks before it evaluates.
    """

    env_id: ClassVar[str] = GYM_ID
    factory: ClassVar[type[PointCloudEnvFactory]] = MetaWorldPointCloudEnvFactory
    control_mode: ClassVar[str] = "delta"  # end-effector displacement and gripper
    robot_type: ClassVar[str] = "sawyer"

    task: str = "assembly-v3"
    fps: int = CONTROL_FPS
    episode_length: int = 200
    n_points: int = 512
    image_size: int = 128
    use_pixels: bool = True
    terminate_on_success: bool = True
    fast_render: bool = True
    use_depth: bool = False
    depth_height: int = 480
    depth_width: int = 640
    depth_key: str = "observation.images.corner2_depth"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "pointcloud": OBS_POINTCLOUD,
            "agent_pos": OBS_STATE,
            "pixels": OBS_IMAGE,
        }
    )

    def __post_init__(self) -> None:
        # Validates the names (one clear error with close matches) and spells them as the task table does, so that
        # LeRobot's task groups (`make_env` splits `task`) are the env's own names.
        self.task = ",".join(self.tasks)
        # FeatureType has no point-cloud member; LeRobot's dataset code also types it STATE.
        self.features["pointcloud"] = PolicyFeature(type=FeatureType.STATE, shape=(self.n_points, 3))
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
        if self.use_pixels:
            self.features["pixels"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
            )
        else:
            self.features.pop("pixels", None)
        if self.use_depth:  # the policy's depth step makes the point cloud
            del self.features["pointcloud"]
            self.features["depth"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.depth_height, self.depth_width, 1)
            )
            self.features_map["depth"] = self.depth_key

    @property
    def tasks(self) -> list[str]:
        names = [t.strip() for t in (self.task or "").split(",") if t.strip()]
        if not names:
            raise ValueError(f"env.task must name at least one MetaWorld v3 task, got {self.task!r}")
        return [get_task(name).name for name in names]

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {
            "n_points": self.n_points,
            "image_size": self.image_size,
            "episode_length": self.episode_length,
            "use_pixels": self.use_pixels,
            "terminate_on_success": self.terminate_on_success,
            "fast_render": self.fast_render,
            "use_depth": self.use_depth,
            "depth_height": self.depth_height,
            "depth_width": self.depth_width,
        }

    def require_simulator(self) -> None:
        require_metaworld()

    def get_env_processors(self):
        """Identity; with ``use_depth``: the depth frame channel first, (B, 1, H, W) as in a dataset, under
        ``depth_key``, the policy's depth input (:class:`DepthObservationStep`)."""
        from lerobot.processor import PolicyProcessorPipeline

        steps = [DepthObservationStep(depth_key=self.depth_key, n_points=self.n_points)] if self.use_depth else []
        return PolicyProcessorPipeline(steps=steps), PolicyProcessorPipeline(steps=[])
