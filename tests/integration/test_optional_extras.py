"""The base install needs no simulator: the plugin imports and registers with MetaWorld and MuJoCo missing.

"Missing" is simulated: a subprocess installs an import hook that refuses ``mujoco`` and ``metaworld`` (both
are installed here, for the other tests) before importing the plugin, as a real-robot install without the
``metaworld`` extra would behave.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SCRIPT = r"""
import importlib.abc, sys
class Missing(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("mujoco", "metaworld"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, Missing())

import lerobot_policy_pocketdp3  # what LeRobot's plugin discovery imports
from lerobot.cameras.configs import CameraConfig
from lerobot.configs import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ProcessorStepRegistry

assert "pocketdp3" in PreTrainedConfig.get_known_choices()
assert "intelrealsense_calibrated" in CameraConfig.get_known_choices()
assert "metaworld_pointcloud" in EnvConfig.get_known_choices()
for step in ("pocketdp3_depth_to_pointcloud", "pocketdp3_pointcloud_batch"):
    ProcessorStepRegistry.get(step)

from fixtures.depth_scene import BOX, calibration, depth_raw
from lerobot_pocketdp3.depth import DepthToPointCloud, box_from_values
assert DepthToPointCloud.from_calibration(calibration(), box_from_values(BOX))(depth_raw()).shape == (512, 3)

from lerobot.envs import make_env
from lerobot_pocketdp3.envs.metaworld import MetaWorldPointCloudEnvConfig
try:
    make_env(MetaWorldPointCloudEnvConfig(task="assembly-v3"), 1)
except ImportError as err:
    print("ERROR:", err)
assert not {"mujoco", "metaworld"} & set(sys.modules), sorted(m for m in sys.modules if "mujoco" in m)
print("OK")
"""


def test_plugin_works_without_simulators_and_names_the_extra():
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")]),
    }
    result = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().endswith("OK")
    error = next(line for line in result.stdout.splitlines() if line.startswith("ERROR:"))
    assert "pip install 'lerobot_policy_pocketdp3[metaworld]'" in error
    assert "'mujoco', which is not installed" in error
