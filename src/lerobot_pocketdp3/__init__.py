"""PocketDP3 for LeRobot: a pocket-scale 3D diffusion policy (point clouds, Diffusion Mixer, 2-step DDIM).

Importing this package registers the `pocketdp3` policy config and the `metaworld_pointcloud` env config.
"""

from .configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config
from .processor_pocketdp3 import DepthToPointCloudStep, PointCloudBatchStep  # registers the steps for loading

__all__ = ["OBS_POINTCLOUD", "DepthToPointCloudStep", "PocketDP3Config", "PointCloudBatchStep"]

from . import fast_loading

fast_loading.install()  # numeric dataset windows from numpy instead of python lists; POCKETDP3_FAST_LOADER=0 skips

from .envs import metaworld as _metaworld_env  # noqa: E402,F401  registers the `metaworld_pointcloud` env
