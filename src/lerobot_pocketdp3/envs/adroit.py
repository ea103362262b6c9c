"""Adroit (door, hammer, pen) with DP3 point-cloud observations, as a gymnasium env and a LeRobot ``EnvConfig``.

Built on gymnasium-robotics' ``AdroitHand*-v1`` envs (the ``adroit`` extra: ``pip install
'lerobot_policy_pocketdp3[adroit]'``). Observation dict (one env; a vector env adds a leading batch axis):

* ``pointcloud``: (N, 3) float32 world-frame points, N = ``n_points`` (512), from the task's depth camera
  (``mujoco.Renderer`` depth in metres) through the one depth -> points converter
  (:class:`lerobot_pocketdp3.depth.DepthToPointCloud`), cropped to the task's box;
* ``agent_pos``: (24,) float32, DP3's hand joints (a slice of ``qpos``, per task);
* ``pixels``: (H, W, 3) uint8 RGB from the same camera, present when ``use_pixels`` (off by default) or ``video_build``.

Actions are (28,) door, (26,) hammer, (24,) pen, in [-1, 1]; each env step applies the action for the task's
``action_repeat`` (2) simulator steps. Episodes are truncated after the task's length (door and hammer 100, pen 50
env steps) and never end early. ``info["is_success"]`` (False before the final step) follows the env's
``success_rule``: ``"dp3"`` (default), DP3's goal test held at each of the last 2 env steps, or ``"gymnasium"``,
gymnasium-robotics' test at the final step (:data:`lerobot_pocketdp3.envs.adroit_tasks.SUCCESS_RULES`);
``info["goal_achieved"]`` is the rule's goal test after the step, and ``info["success_steps"]`` counts the simulator
steps on which it held so far.
``reset(seed=s)`` fixes the scene (door, nail board or pen-target placement); seeds go through
:func:`lerobot_pocketdp3.envs.scenes.scene_seed`, so LeRobot-built envs draw evaluation scenes and the collector
demonstration scenes. The task table (cameras, boxes, protocol and where it departs from DP3) is
:mod:`lerobot_pocketdp3.envs.adroit_tasks`.

Door and hammer need DP3's ``top`` camera, which gymnasium-robotics' XMLs lack: the task's XML is compiled a second
time through ``mujoco.MjSpec`` with that camera added, and each frame the simulator's pose and its per-episode
model changes (body, geom and site placement) are copied into that render-only model before rendering.

The simulator and renderer are built on the first ``reset()``, so the env object is cheap and pickles into
LeRobot's async (forkserver) vector envs. Rendering, its errors, the scene streams and the LeRobot config body are
:mod:`lerobot_pocketdp3.envs.base`'s, shared with MetaWorld.

With LeRobot: ``--env.type=adroit_pointcloud --env.task=door``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from lerobot.envs.configs import EnvConfig

from lerobot_pocketdp3.envs import base
from lerobot_pocketdp3.envs.adroit_tasks import (
    DEFAULT_SUCCESS_RULE,
    SUCCESS_RULES,
    AdroitTask,
    get_success_rule,
    get_task,
)

__all__ = [
    "ADROIT_EXTRA_HINT",
    "CONTROL_FPS",
    "GYM_ID",
    "STATE_DIM",
    "STATE_NAMES",
    "AdroitPointCloudEnv",
    "AdroitPointCloudEnvConfig",
    "AdroitPointCloudEnvFactory",
    "goal_measures",
    "require_gymnasium_robotics",
]

logger = logging.getLogger(__name__)

STATE_DIM = 24
STATE_NAMES = tuple(f"hand_joint_{i}" for i in range(STATE_DIM))
CONTROL_FPS = 50
"""Env steps per second: 2 (action repeat) x 5 MuJoCo steps of 2 ms = 20 ms per env step."""
ADROIT_EXTRA_HINT = "install the adroit extra: pip install 'lerobot_policy_pocketdp3[adroit]' (gymnasium-robotics)"


def require_gymnasium_robotics() -> None:
    """Raise :class:`ImportError` naming the extra to install when gymnasium-robotics is missing (cheap check)."""
    base.require_modules("adroit_pointcloud", ("gymnasium_robotics",), ADROIT_EXTRA_HINT)


def goal_measures(task: str, env: Any) -> dict[str, float]:
    """What the success rules compare (:class:`~lerobot_pocketdp3.envs.adroit_tasks.GoalBound`), read from the current
    state of ``env``, the bare gymnasium-robotics env of ``task`` (``door``, ``hammer``, ``pen``), as its step
    computes them."""
    data = env.data
    if task == "door":
        return {"hinge": float(data.qpos[env.door_hinge_addrs])}
    if task == "hammer":
        nail = data.site_xpos[env.target_obj_site_id]
        return {"nail_distance": float(np.linalg.norm(nail - data.site_xpos[env.goal_site_id]))}
    if task != "pen":
        raise ValueError(f"goal measures exist for door, hammer and pen, got {task!r}")
    pen_axis = (data.site_xpos[env.obj_t_site_id] - data.site_xpos[env.obj_b_site_id]) / env.pen_length
    target_axis = (data.site_xpos[env.tar_t_site_id] - data.site_xpos[env.tar_b_site_id]) / env.tar_length
    distance = np.linalg.norm(data.xpos[env.obj_body_id] - data.site_xpos[env.eps_ball_site_id])
    return {"pen_distance": float(distance), "orientation": float(np.dot(pen_axis, target_axis))}


class _AdroitSimulation(base.MujocoSimulation):
    """The gymnasium-robotics env and the render-only model with the task's camera."""

    def __init__(self, row: AdroitTask, n_points: int, image_size: int, fast_render: bool) -> None:
        mujoco = base.import_mujoco()
        try:
            import gymnasium_robotics
        except ImportError as err:
            raise ImportError(
                f"the adroit_pointcloud env needs gymnasium-robotics ({err}); {ADROIT_EXTRA_HINT}"
            ) from err

        self._mujoco = mujoco
        self.row = row
        self.n_points = n_points
        gym.register_envs(gymnasium_robotics)
        # The bare env: our step limit and seeding are the only ones.
        self.env = gym.make(row.gym_id, disable_env_checker=True).unwrapped
        model = self.env.model
        if model.nu != row.action_dim:
            raise RuntimeError(
                f"task {row.name}: {row.gym_id} has {model.nu} actuators, the table says {row.action_dim}"
            )

        # The render-only model: the same XML, with the task's camera added or moved.
        spec = mujoco.MjSpec.from_file(self.env.fullpath)
        cam = row.camera
        found = [c for c in spec.cameras if c.name == cam.name]
        camera = found[0] if found else spec.worldbody.add_camera()
        camera.name = cam.name
        camera.pos = cam.position
        camera.quat = cam.quat
        self.render_model = spec.compile()
        for attr in ("nbody", "ngeom", "nsite", "nq", "nmocap"):
            if getattr(self.render_model, attr) != getattr(model, attr):
                raise RuntimeError(f"task {row.name}: the render model differs from the simulator's in {attr}")
        self._render_data = mujoco.MjData(self.render_model)
        self.camera = base.MujocoCamera(
            mujoco,
            self.render_model,
            mujoco.mj_name2id(self.render_model, mujoco.mjtObj.mjOBJ_CAMERA, cam.name),
            image_size=image_size,
            box=row.box,
            n_points=n_points,
            fast_render=fast_render,
            label=f"Adroit task {row.name}, camera {cam.name}",
        )
        start, stop = row.qpos_slice
        self.state_index = np.arange(model.nq)[start:stop]
        if len(self.state_index) != STATE_DIM:
            raise RuntimeError(f"task {row.name}: qpos[{start}:{stop}] has {len(self.state_index)} values, not 24")

    @property
    def render_data(self) -> Any:
        return self._render_data

    def _before_render(self) -> None:
        """Copy the simulator's pose and per-episode placements into the render model; forward kinematics."""
        m, d = self.env.model, self.env.data
        rm, rd = self.render_model, self._render_data
        for name in ("body_pos", "body_quat", "geom_pos", "geom_quat", "site_pos", "site_quat"):
            getattr(rm, name)[:] = getattr(m, name)
        rd.qpos[:] = d.qpos
        rd.mocap_pos[:] = d.mocap_pos
        rd.mocap_quat[:] = d.mocap_quat
        self._mujoco.mj_kinematics(rm, rd)
        self._mujoco.mj_camlight(rm, rd)

    def agent_pos(self) -> np.ndarray:
        return self.env.data.qpos[self.state_index].astype(np.float32)

    def goal_measures(self) -> dict[str, float]:
        """:func:`goal_measures` of the simulator's current state."""
        return goal_measures(self.row.name, self.env)


class AdroitPointCloudEnv(base.PointCloudSimEnv):
    """One Adroit task with DP3 observations (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}
    fps = CONTROL_FPS
    state_names: ClassVar[tuple[str, ...]] = STATE_NAMES
    robot_type = "adroit_hand"

    def __init__(
        self,
        task: str = "door",
        *,
        episode_length: int | None = None,
        use_pixels: bool = False,
        success_rule: str = DEFAULT_SUCCESS_RULE,
        **common: Any,
    ) -> None:
        """``episode_length`` None: the task's. ``common``: the arguments every suite's env takes
        (:class:`~lerobot_pocketdp3.envs.base.PointCloudSimEnv`: ``n_points``, ``image_size``, ``fast_render``,
        ``render_mode``, ``scene_stream``, ``scene_round``, ``video_build``, ``video_envs``)."""
        self.row = get_task(task)
        self.success_rule = get_success_rule(success_rule)
        require_gymnasium_robotics()
        self.task = self.row.name
        self.task_description = f"adroit-{self.row.name}"
        super().__init__(
            episode_length=self.row.episode_length if episode_length is None else episode_length,
            use_pixels=use_pixels,
            action_names=[f"a{i}" for i in range(self.row.action_dim)],
            **common,
        )

    def _make_sim(self) -> _AdroitSimulation:
        _, *settings = self._sim_settings()
        return _AdroitSimulation(self.row, *settings)

    def _sim_settings(self) -> tuple[Any, ...]:
        """The task's name and :class:`_AdroitSimulation`'s other arguments."""
        return (self.row.name, self.n_points, self.image_size, self.fast_render)

    def _reset_sim(self, sim: _AdroitSimulation, sim_seed: int) -> np.ndarray:
        raw_obs, _ = sim.env.reset(seed=sim_seed)
        return raw_obs

    def _reset_episode(self) -> None:
        self._recent_goals: list[bool] = []

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        act = self._checked_action(action)
        reward = 0.0
        goal = False
        rule = self.success_rule
        for _ in range(self.row.action_repeat):
            raw_obs, r, _, _, _ = self._sim.env.step(act)
            reward += float(r)
            goal = rule.goal(self.row.name, self._sim.goal_measures())
            self._success_steps += int(goal)
        self._raw_obs = raw_obs
        self._steps += 1
        self._recent_goals = [*self._recent_goals, goal][-rule.final_steps :]
        truncated = self._steps >= self.episode_length
        self._needs_reset = truncated
        # Scored at the end of the episode, from the goal tests of its last `final_steps` env steps.
        info = {
            "is_success": truncated and len(self._recent_goals) == rule.final_steps and all(self._recent_goals),
            "goal_achieved": goal,
            "success_steps": self._success_steps,
        }
        if truncated:
            info["final_goal_fraction"] = sum(self._recent_goals) / rule.final_steps
        return self._observe(), reward, False, truncated, info

    # -- for the expert (demo collection); `expert_observation` is gymnasium-robotics' own observation vector ---
    # (door 39, hammer 46, pen 45), as the DAPG expert reads it
    def make_expert(self) -> Any:
        """The task's DAPG expert (deterministic: mean action, clipped), loaded without pickle."""
        from lerobot_pocketdp3.experts import ADROIT_EXPERT_DIR, load_dapg_expert

        return load_dapg_expert(ADROIT_EXPERT_DIR / self.row.expert_file)


GYM_ID, AdroitPointCloudEnvFactory = base.register_suite_env(AdroitPointCloudEnv)


@EnvConfig.register_subclass("adroit_pointcloud")
@dataclass
class AdroitPointCloudEnvConfig(base.PointCloudEnvConfig):
    """``--env.type=adroit_pointcloud``: Adroit door / hammer / pen with DP3 point clouds.

    Args:
        task: ``door``, ``hammer`` or ``pen`` (``adroit-door`` also works), or, on LeRobot 0.6, a comma-separated
            list of tasks with the same action size (one vector env per task).
        episode_length: env steps per episode; 0 takes the task's (door, hammer 100; pen 50).
        n_points: points per cloud.
        image_size: depth (and RGB) image side in pixels.
        use_pixels: also return ``pixels`` (RGB) for image policies.
        fast_render: no multisampling, shadows or reflections (depth is unchanged).
        success_rule: ``dp3`` (default: DP3's goal test over the last 2 env steps) or ``gymnasium``
            (gymnasium-robotics' test at the final step); see ``adroit_tasks.SUCCESS_RULES``.
    """

    env_class: ClassVar[type[base.PointCloudSimEnv]] = AdroitPointCloudEnv
    control_mode: ClassVar[str] = "position"  # joint position targets
    robot_type: ClassVar[str] = "adroit_hand"
    suite_name: ClassVar[str] = "Adroit"

    task: str = "door"
    fps: int = CONTROL_FPS
    episode_length: int = 0
    success_rule: str = DEFAULT_SUCCESS_RULE

    def __post_init__(self) -> None:
        if self.episode_length < 0:
            raise ValueError(f"env.episode_length must be >= 0 (0: the task's own), got {self.episode_length}")
        if self.success_rule not in SUCCESS_RULES:
            raise ValueError(f"env.success_rule must be one of {tuple(SUCCESS_RULES)}, got {self.success_rule!r}")
        super().__post_init__()

    def canonical_task(self, name: str) -> str:
        return get_task(name).name

    def action_dim(self) -> int:
        action_dims = {get_task(name).action_dim for name in self.tasks}
        if len(action_dims) != 1:
            raise ValueError(
                f"env.task={self.task!r} mixes action sizes {sorted(action_dims)}; "
                "one lerobot run evaluates tasks of one action size (run one task at a time)"
            )
        return action_dims.pop()

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {**super().gym_kwargs, "episode_length": self.episode_length or None, "success_rule": self.success_rule}

    def require_simulator(self) -> None:
        require_gymnasium_robotics()

    def task_description(self, task: str) -> str:
        return f"adroit-{task}"
