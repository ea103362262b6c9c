"""Shared fixtures: small PocketDP3 configs and batches with fixed seeds."""

import os
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # tests/synthetic.py
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests never reach the Hub
os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402

from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config  # noqa: E402

METAWORLD_SHAPES = {"points": 512, "state": 9, "action": 4}


def make_config(n_points: int = 64, state_dim: int | None = 9, action_dim: int = 4, **kwargs) -> PocketDP3Config:
    inputs = {"observation.pointcloud": PolicyFeature(FeatureType.STATE, (n_points, 3))}
    if state_dim is not None:
        inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    kwargs.setdefault("device", "cpu")
    return PocketDP3Config(
        input_features=inputs, output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}, **kwargs
    )


def make_batch(cfg: PocketDP3Config, batch_size: int = 4, seed: int = 0, with_action: bool = True) -> dict:
    g = torch.Generator().manual_seed(seed)
    n = cfg.input_features["observation.pointcloud"].shape[0]
    s = cfg.input_features["observation.state"].shape[0]
    a = cfg.action_feature.shape[0]
    batch = {
        "observation.pointcloud": torch.rand(batch_size, cfg.n_obs_steps, n, 3, generator=g) * 2 - 1,
        "observation.state": torch.rand(batch_size, cfg.n_obs_steps, s, generator=g) * 2 - 1,
    }
    if with_action:
        batch["action"] = torch.rand(batch_size, cfg.horizon, a, generator=g) * 2 - 1
        batch["action_is_pad"] = torch.zeros(batch_size, cfg.horizon, dtype=torch.bool)
    return batch


@pytest.fixture
def cfg() -> PocketDP3Config:
    return make_config()
