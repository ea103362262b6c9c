"""Pre- and post-processors of PocketDP3: LeRobot's default steps plus batching of point clouds."""

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from .configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config


@dataclass
@ProcessorStepRegistry.register(name="pocketdp3_pointcloud_batch")
class PointCloudBatchStep(ObservationProcessorStep):
    """Turns a single point cloud (N, C) (numpy or torch) into a float32 batch of one (1, N, C).

    LeRobot's AddBatchDimension step batches states and images but not point clouds, so a real robot
    loop that passes one unbatched observation needs this step. Batched clouds pass through unchanged.
    """

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if OBS_POINTCLOUD not in observation:
            return observation
        pc = observation[OBS_POINTCLOUD]
        if isinstance(pc, np.ndarray):
            pc = torch.from_numpy(np.ascontiguousarray(pc))
        if isinstance(pc, torch.Tensor):
            if pc.dtype != torch.float32:
                pc = pc.float()
            if pc.ndim == 2:
                pc = pc.unsqueeze(0)
        observation[OBS_POINTCLOUD] = pc
        return observation

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_pocketdp3_pre_post_processors(
    config: PocketDP3Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> batch (states, images, point clouds) -> device -> normalise; unnormalise -> cpu.

    The point cloud is a STATE feature whose stats are per xyz axis, shape (C,), so MIN_MAX maps each
    axis to [-1, 1] (DP3's normalisation), broadcast over steps and points.
    """
    s = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, PointCloudBatchStep(), s.to_device, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )
