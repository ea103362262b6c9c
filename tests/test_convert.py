"""The converter CLI: atomic, keeps every other feature, and gives the points the on-the-fly step gives."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fixtures.depth_scene import BOX, KEY, H, W, calibration, depth_raw, record_dataset
from lerobot_pocketdp3.camera import write_dataset_calibration
from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD
from lerobot_pocketdp3.convert import DEPTH_SOURCE_INFO_KEY
from lerobot_pocketdp3.convert import main as convert_main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def depth_dataset(tmp_path_factory):
    """Two episodes as lerobot-record writes them (uint16 depth video), with the camera file stored."""
    root = tmp_path_factory.mktemp("rs") / "ds"
    seeds = iter(range(100))
    record_dataset(root, 4, lambda: depth_raw(seed=next(seeds)), tasks=("first", "second"))
    write_dataset_calibration(root, KEY, calibration())
    return root


def run_convert(src, out, *extra):
    return convert_main(
        [
            "--root",
            str(src),
            "--repo-id",
            "local/rs",
            "--out",
            str(out),
            "--out-repo-id",
            "local/rs-points",
            "--depth-key",
            KEY,
            "--box",
            *map(str, BOX),
            "--n-points",
            "128",
            "--no-progress",
            *extra,
        ]
    )


def test_converted_points_equal_the_on_the_fly_step(depth_dataset, tmp_path):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config
    from lerobot_pocketdp3.processor_pocketdp3 import DepthToPointCloudStep

    out = tmp_path / "points"
    assert run_convert(depth_dataset, out) == 0
    src = LeRobotDataset("local/rs", root=depth_dataset)
    dst = LeRobotDataset("local/rs-points", root=out)
    # Every other feature, episode, task kept; the depth replaced by the points.
    assert set(dst.meta.features) == (set(src.meta.features) - {KEY}) | {OBS_POINTCLOUD}
    assert (dst.meta.total_episodes, len(dst)) == (2, 7)
    assert dst[5]["task"] == "second"
    # The policy's depth step, configured from the source dataset, on the frames lerobot-train decodes.
    cfg = PocketDP3Config(
        input_features={KEY: PolicyFeature(FeatureType.VISUAL, (1, H, W))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        device="cpu",
        depth_key=KEY,
        depth_box=BOX,
        depth_n_points=128,
    )
    cfg.set_dataset_feature_metadata(src.meta.features)
    step = DepthToPointCloudStep.from_config(cfg)
    for i in range(len(src)):
        a, b = src[i], dst[i]
        on_the_fly = step.observation({KEY: a[KEY]})[OBS_POINTCLOUD]
        torch.testing.assert_close(on_the_fly, b[OBS_POINTCLOUD], rtol=0, atol=0)  # identical points
        torch.testing.assert_close(a["observation.state"], b["observation.state"])
        torch.testing.assert_close(a["action"], b["action"])
    # A policy trained on the copy gets the step's settings from the copy, and the depth key as input.
    cfg2 = PocketDP3Config(
        input_features={OBS_POINTCLOUD: PolicyFeature(FeatureType.STATE, (128, 3))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        device="cpu",
        depth_key=KEY,
    )
    cfg2.set_dataset_feature_metadata(dst.meta.features)
    cfg2.validate_features()
    assert cfg2.depth_box == BOX and cfg2.depth_n_points == 128
    assert cfg2.input_features[KEY] == PolicyFeature(FeatureType.VISUAL, (1, H, W))
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"][OBS_POINTCLOUD]["info"][DEPTH_SOURCE_INFO_KEY]["depth_key"] == KEY


def test_keep_depth_and_refusals(depth_dataset, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "both"
    assert run_convert(depth_dataset, out, "--keep-depth") == 0
    dst = LeRobotDataset("local/rs-points", root=out)
    src = LeRobotDataset("local/rs", root=depth_dataset)
    # The kept depth is re-encoded from metres, so it reads back in millimetres within the codec's step.
    np.testing.assert_allclose(dst[2][KEY].numpy(), src[2][KEY].numpy(), rtol=4e-3, atol=0.6)
    assert run_convert(depth_dataset, out) == 2
    assert "already exists" in capsys.readouterr().err
    assert run_convert(depth_dataset, tmp_path / "x", "--box", "5", "5", "5", "6", "6", "6") == 2
    assert "only 0 points inside the crop box" in capsys.readouterr().err
    # Nothing half-written next to the output after a failure.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["both"]
