"""MetaWorld v3 with DP3 point-cloud observations, as a gymnasium env and a LeRobot ``EnvConfig``.

Observation dict (one env; a vector env adds a leading batch axis):

* ``pointcloud``: (N, 3) float32 world-frame points, N = ``n_points`` (512), from the task's depth
  camera through the one depth -> points converter (:class:`lerobot_pocketdp3.depth.DepthToPointCloud`; crop box and
  camera from the task table);
* ``agent_pos``: (9,) float32, DP3's state: the ``endEffector``, ``rightEndEffector`` and
  ``leftEndEffector`` site positions;
* ``pixels``: (H, W, 3) uint8 RGB from the same camera (128 x 128), present when ``use_pixels`` (or ``video_build``);
* ``depth``: (depth_height, depth_width, 1) float32 millimetres from the same camera, rendered at a real depth
  camera's resolution (480 x 640), *instead of* ``pointcloud`` when ``use_depth``: the policy's depth step
  makes the cloud, as on a robot (:mod:`lerobot_pocketdp3.depth`). The config renames it to ``depth_key``.

Actions are (4,) in [-1, 1]. Episodes are truncated after ``episode_length`` (200) steps and, by
default, terminated at the first successful step; ``info["is_success"]`` is that step's success.
``reset(seed=s)`` fixes object and goal placement: the same seed gives the same scene. Seeds go through
:func:`lerobot_pocketdp3.envs.scenes.scene_seed`: envs built by LeRobot (``EnvConfig``) draw evaluation
scenes, the collector draws demonstration scenes, and the two never meet.

The simulator and its renderer are built on the first ``reset()``, so the env object is cheap to
create and pickles into LeRobot's async (forkserver) vector envs. Rendering, its errors, the scene streams and the
LeRobot config body are :mod:`lerobot_pocketdp3.envs.base`'s, shared with Adroit.

With LeRobot: ``--env.type=metaworld_pointcloud --env.task=assembly-v3`` in lerobot-train and
lerobot-eval (the plugin package imports :mod:`lerobot_pocketdp3.envs`, which registers the type).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ObservationProcessorStep

from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD
from lerobot_pocketdp3.envs import base
from lerobot_pocketdp3.envs.metaworld_tasks import MetaWorldTask, get_task
from lerobot_pocketdp3.pointcloud import CameraIntrinsics

__all__ = [
    "ACTION_DIM",
    "ACTION_NAMES",
    "CONTROL_FPS",
    "GYM_ID",
    "OBS_POINTCLOUD",
    "STATE_DIM",
    "STATE_NAMES",
    "STATE_SITES",
    "MetaWorldPointCloudEnv",
    "MetaWorldPointCloudEnvConfig",
    "MetaWorldPointCloudEnvFactory",
    "require_metaworld",
]

logger = logging.getLogger(__name__)

STATE_SITES = ("endEffector", "rightEndEffector", "leftEndEffector")
STATE_NAMES = tuple(f"{site}.{axis}" for site in STATE_SITES for axis in "xyz")
STATE_DIM = len(STATE_NAMES)
ACTION_NAMES = ("dx", "dy", "dz", "gripper")
ACTION_DIM = len(ACTION_NAMES)
CONTROL_FPS = 80
"""MetaWorld's control rate: 5 MuJoCo steps of 2.5 ms per env step."""

SIM_EXTRA_HINT = "pip install 'lerobot_policy_pocketdp3[metaworld]'"


def require_metaworld() -> None:
    """Raise ImportError naming the extra to install when MetaWorld or MuJoCo is missing (cheap check)."""
    base.require_modules(
        "MetaWorld",
        ("mujoco", "metaworld"),
        f"{SIM_EXTRA_HINT} (MetaWorld 3.0.0 with mujoco 3.3.0; the policy and the real-robot path work without it)",
    )


class _Simulation(base.MujocoSimulation):
    """The MetaWorld env, its task camera (and a second renderer at a depth camera's resolution); built lazily."""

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
        mujoco = base.import_mujoco()
        import metaworld.policies
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self._mujoco = mujoco
        self.row = row
        self.n_points = n_points
        self.use_pixels = use_pixels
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
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam.name)
        if cam_id < 0:
            raise ValueError(f"task {row.name}: the MetaWorld model has no camera named {cam.name!r}")
        if cam.position is not None:
            model.cam_pos[cam_id] = cam.position
        if cam.upright:  # turn 180 degrees about the optical axis (the camera's z)
            quat = np.empty(4)
            mujoco.mju_mulQuat(quat, model.cam_quat[cam_id].copy(), np.array([0.0, 0.0, 0.0, 1.0]))
            model.cam_quat[cam_id] = quat
        self.camera = base.MujocoCamera(
            mujoco,
            model,
            cam_id,
            image_size=image_size,
            box=row.box,
            n_points=n_points,
            fast_render=fast_render,
            label=f"task {row.name}, camera {cam.name}",
        )
        mujoco.mj_forward(model, data)
        self.site_ids = [model.site(name).id for name in STATE_SITES]
        self.depth_renderer = None
        if depth_size is not None:  # a second renderer at a real depth camera's resolution
            height, width = depth_size
            self.depth_intrinsics = CameraIntrinsics.from_fovy(self.camera.fovy, width=width, height=height)
            self.depth_renderer = base.MujocoCamera.make_renderer(model, height, width)
            self.depth_renderer.enable_depth_rendering()

    def render_depth(self) -> np.ndarray:
        """Metric depth (depth_height, depth_width) float32 metres from the depth-sized renderer."""
        self.depth_renderer.update_scene(self.env.data, camera=self.camera.cam_id)
        return self.depth_renderer.render().copy()

    def agent_pos(self) -> np.ndarray:
        xpos = self.env.data.site_xpos
        return np.concatenate([xpos[i] for i in self.site_ids]).astype(np.float32)

    def close(self) -> None:
        if self.depth_renderer is not None:
            self.depth_renderer.close()
        super().close()


class MetaWorldPointCloudEnv(base.PointCloudSimEnv):
    """One MetaWorld v3 task with DP3 observations (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}
    demo_kwargs: ClassVar[dict[str, Any]] = {"terminate_on_success": False}
    state_names: ClassVar[tuple[str, ...]] = STATE_NAMES

    def __init__(
        self,
        task: str = "assembly-v3",
        *,
        episode_length: int = 200,
        use_pixels: bool = True,
        terminate_on_success: bool = True,
        use_depth: bool = False,
        depth_height: int = 480,
        depth_width: int = 640,
        **common: Any,
    ) -> None:
        """``common``: the arguments every suite's env takes (:class:`~lerobot_pocketdp3.envs.base.PointCloudSimEnv`:
        ``n_points``, ``image_size``, ``fast_render``, ``render_mode``, ``scene_stream``, ``scene_round``,
        ``video_build``, ``video_envs``)."""
        self.row = get_task(task)
        self.task = self.task_description = self.row.name
        super().__init__(
            episode_length=episode_length,
            use_pixels=use_pixels,
            action_names=ACTION_NAMES,
            **common,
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
        _, *settings = self._sim_settings()
        return _Simulation(self.row, *settings)

    def _sim_settings(self) -> tuple[Any, ...]:
        """The task's name and :class:`_Simulation`'s other arguments."""
        return (self.row.name, self.n_points, self.image_size, self.use_pixels, self.fast_render, self.depth_size)

    def _observe(self) -> dict[str, np.ndarray]:
        if not self.use_depth:
            return super()._observe()
        sim = self._ensure_sim()
        rgb, _ = sim.render(rgb=self._renders_rgb, depth=False)
        # millimetres, (H, W, 1): what LeRobot's reader gives for a recorded depth camera
        obs = {"depth": (sim.render_depth() * np.float32(1000.0))[..., None], "agent_pos": sim.agent_pos()}
        return self._with_pixels(obs, rgb)

    def _reset_sim(self, sim: _Simulation, sim_seed: int) -> np.ndarray:
        sim.env.seed(sim_seed)  # MetaWorld's reset ignores its seed argument
        raw_obs, _ = sim.env.reset()
        sim._mujoco.mj_forward(sim.env.model, sim.env.data)  # some tasks move bodies in reset
        return raw_obs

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


GYM_ID, MetaWorldPointCloudEnvFactory = base.register_suite_env(MetaWorldPointCloudEnv)


@EnvConfig.register_subclass("metaworld_pointcloud")
@dataclass
class MetaWorldPointCloudEnvConfig(base.PointCloudEnvConfig):
    """``--env.type=metaworld_pointcloud``: MetaWorld v3 with DP3 point clouds.

    ``task`` is one task name or, on LeRobot 0.6, a comma-separated list (one vector env per task). With
    ``use_depth`` the env returns the depth frame in place of the point cloud, renamed to ``depth_key`` for the
    policy's depth step; ``n_points`` is then the size of the cloud that step makes (the checkpoint's
    ``depth_n_points``), which LeRobot 0.7 checks before it evaluates.
    """

    env_class: ClassVar[type[base.PointCloudSimEnv]] = MetaWorldPointCloudEnv
    control_mode: ClassVar[str] = "delta"  # end-effector displacement and gripper
    robot_type: ClassVar[str] = "sawyer"
    suite_name: ClassVar[str] = "MetaWorld v3"
    gym_fields: ClassVar[tuple[str, ...]] = (
        *base.PointCloudEnvConfig.gym_fields,
        "terminate_on_success",
        "use_depth",
        "depth_height",
        "depth_width",
    )

    task: str = "assembly-v3"
    fps: int = CONTROL_FPS
    episode_length: int = 200
    use_pixels: bool = True
    terminate_on_success: bool = True
    use_depth: bool = False
    depth_height: int = 480
    depth_width: int = 640
    depth_key: str = "observation.images.corner2_depth"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.use_depth:  # the policy's depth step makes the point cloud
            del self.features["pointcloud"]
            self.features["depth"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.depth_height, self.depth_width, 1)
            )
            self.features_map["depth"] = self.depth_key

    def canonical_task(self, name: str) -> str:
        return get_task(name).name

    def action_dim(self) -> int:
        return ACTION_DIM

    def require_simulator(self) -> None:
        require_metaworld()

    def get_env_processors(self):
        """Identity; with ``use_depth``: the depth frame channel first, (B, 1, H, W) as in a dataset, under
        ``depth_key``, the policy's depth input (:class:`DepthObservationStep`)."""
        from lerobot.processor import PolicyProcessorPipeline

        steps = [DepthObservationStep(depth_key=self.depth_key, n_points=self.n_points)] if self.use_depth else []
        return PolicyProcessorPipeline(steps=steps), PolicyProcessorPipeline(steps=[])
