"""Simulated environments with point-cloud observations.

Importing this package registers ``metaworld_pointcloud`` and ``adroit_pointcloud`` as LeRobot env types;
MuJoCo, MetaWorld and gymnasium-robotics themselves are imported only when an env first resets.
"""

from lerobot_pocketdp3.envs.adroit import (  # noqa: E402
    AdroitPointCloudEnv,
    AdroitPointCloudEnvConfig,
    AdroitPointCloudEnvFactory,
)
from lerobot_pocketdp3.envs.adroit_tasks import is_adroit_task  # noqa: E402
from lerobot_pocketdp3.envs.base import TRAIN_VIDEO_ENVS, RenderingUnavailableError  # noqa: E402
from lerobot_pocketdp3.envs.metaworld import (  # noqa: E402
    MetaWorldPointCloudEnv,
    MetaWorldPointCloudEnvConfig,
    MetaWorldPointCloudEnvFactory,
)
from lerobot_pocketdp3.envs.metaworld_tasks import TASKS, MetaWorldTask, get_task  # noqa: E402

__all__ = [
    "TASKS",
    "TRAIN_VIDEO_ENVS",
    "AdroitPointCloudEnv",
    "AdroitPointCloudEnvConfig",
    "AdroitPointCloudEnvFactory",
    "MetaWorldPointCloudEnv",
    "MetaWorldPointCloudEnvConfig",
    "MetaWorldPointCloudEnvFactory",
    "MetaWorldTask",
    "RenderingUnavailableError",
    "env_type_for",
    "get_task",
]


def env_type_for(task: str) -> str:
    """The LeRobot ``--env.type`` that runs ``task``: ``adroit_pointcloud`` for Adroit tasks (``adroit-door``),
    ``metaworld_pointcloud`` otherwise."""
    return "adroit_pointcloud" if is_adroit_task(task) else "metaworld_pointcloud"
