"""Shared fixtures. Test helpers live in ``tests/fixtures`` (importable as ``fixtures``: pytest puts ``tests/`` and
the repository root on the path, see pyproject.toml)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests never reach the Hub; set before LeRobot is imported
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from fixtures.configs import make_config  # noqa: E402
from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config  # noqa: E402


@pytest.fixture
def cfg() -> PocketDP3Config:
    return make_config()
