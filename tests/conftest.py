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


@pytest.fixture
def drawn_axes(monkeypatch) -> list:
    """The axes of every ``matplotlib.pyplot.subplots`` call made while the test runs, in call order (a picture's
    bars and lines are asserted on them rather than on its pixels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    drawn, real_subplots = [], plt.subplots

    def spy(*args, **kwargs):
        fig, axes = real_subplots(*args, **kwargs)
        drawn.append(axes)
        return fig, axes

    monkeypatch.setattr(plt, "subplots", spy)
    return drawn
