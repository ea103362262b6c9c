"""Pre- and post-processors of PocketDP3: LeRobot's default steps, depth -> point cloud, batching of point clouds."""

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from .configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config
from .depth import SAVED_SETTINGS

logger = logging.getLogger(__name__)


@dataclass
@ProcessorStepRegistry.register(name="pocketdp3_depth_to_pointcloud")
class DepthToPointCloudStep(ObservationProcessorStep):
    """Replaces a depth observation with `observation.pointcloud` (..., N, 3) in the robot base frame.

    Runs :class:`lerobot_pocketdp3.depth.DepthToPointCloud`; its whole configuration (the camera file
    included) is saved with the policy's preprocessor, so a checkpoint converts depth on any machine.
    With `intrinsics_key` and `extrinsics_key` instead of a camera file, every frame is converted with the
    calibration it carries (LeRobot's `observation.intrinsics.<cam>` (..., 3, 3) and
    `observation.extrinsics.<cam>` (..., 4, 4), camera to base, OpenCV axes), by
    :class:`lerobot_pocketdp3.depth.FrameCalibratedDepthToPointCloud`; those observations are consumed with the
    depth.

    Args:
        depth_key: the depth observation, e.g. "observation.images.top_depth".
        camera: the camera file's content (intrinsics, depth scale, camera-to-base pose); empty with
            per-frame calibration.
        box: crop box (x_min, y_min, z_min, x_max, y_max, z_max), robot base frame, metres.
        n_points: points per cloud.
        pixel_stride: keep every n-th pixel in each direction before back-projection.
        max_points_before_fps: at most this many cropped points reach farthest point sampling.
        float_unit: unit of float depth, "mm" (LeRobot's dataset reader) or "m".
        min_points: fewest points the box may keep before a frame is refused.
        keep_depth: leave the depth observation (and its per-frame calibration) in place (default: drop them
            once converted).
        intrinsics_key: the per-frame intrinsics observation (with `extrinsics_key`, instead of `camera`).
        extrinsics_key: the per-frame camera-to-base extrinsics observation.
        depth_scale: metres per raw unit of integer depth with per-frame calibration (None: 1e-3, millimetres);
            a camera file carries its own.
        fps_search_height: KD-tree height of the farthest point sampling search (None: fpsample's own; see the
            config's `depth_fps_search_height`).
    """

    depth_key: str = ""
    camera: dict[str, Any] = field(default_factory=dict)
    box: list[float] = field(default_factory=list)
    n_points: int = 512
    pixel_stride: int = 4
    max_points_before_fps: int = 2048
    float_unit: str = "mm"
    min_points: int = 32
    keep_depth: bool = False
    intrinsics_key: str = ""
    extrinsics_key: str = ""
    depth_scale: float | None = None
    fps_search_height: int | None = None

    def __post_init__(self) -> None:
        from .camera import CameraCalibration
        from .depth import DepthToPointCloud, PointCloudSettings

        if not self.depth_key:
            raise ValueError("DepthToPointCloudStep needs `depth_key`, the depth observation to convert")
        self.box = [float(v) for v in self.box]
        values = {name: getattr(self, name) for name in SAVED_SETTINGS}
        if self.per_frame:
            if not (self.intrinsics_key and self.extrinsics_key):
                raise ValueError(
                    f"per-frame calibration of {self.depth_key!r} needs both keys, got "
                    f"{self.intrinsics_key=}, {self.extrinsics_key=}"
                )
            if self.camera:
                raise ValueError(
                    f"DepthToPointCloudStep for {self.depth_key!r}: give a camera file (`camera`) or "
                    f"per-frame calibration keys, not both; got {self.intrinsics_key=}"
                )
            settings = PointCloudSettings.from_values(values, depth_scale=self.depth_scale)
            self.converter = DepthToPointCloud(
                settings, name=self.depth_key, intrinsics_name=self.intrinsics_key, extrinsics_name=self.extrinsics_key
            )
            return
        if not self.camera:
            raise ValueError(f"DepthToPointCloudStep for {self.depth_key!r} needs `camera`, a camera file's content")
        if self.depth_scale is not None:
            raise ValueError(
                f"`depth_scale` is for per-frame calibration; the camera file of {self.depth_key!r} "
                f"has its own, got {self.depth_scale=}"
            )
        calibration = CameraCalibration.from_dict(self.camera, source=f"the camera of {self.depth_key!r}")
        settings = PointCloudSettings.from_values(values, **PointCloudSettings.camera_values(calibration))
        self.converter = DepthToPointCloud(settings, name=self.depth_key, camera=calibration.serial or "")

    @classmethod
    def from_config(cls, config: PocketDP3Config) -> "DepthToPointCloudStep":
        return cls(
            depth_key=config.depth_key,
            camera=dict(config.depth_camera or {}),
            **{name: value for name, value in config.depth_settings_values().items() if value is not None},
            intrinsics_key=config.depth_intrinsics_key or "",
            extrinsics_key=config.depth_extrinsics_key or "",
            depth_scale=config.depth_scale,
        )

    @property
    def per_frame(self) -> bool:
        """Whether frames carry their own calibration (`intrinsics_key` / `extrinsics_key`)."""
        return bool(self.intrinsics_key or self.extrinsics_key)

    @property
    def last_timings_ms(self) -> dict[str, float]:
        """Stage times (ms) of the last call: units, backproject, crop, thin, fps."""
        return self.converter.last_timings_ms

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.depth_key not in observation:
            if OBS_POINTCLOUD in observation:
                return observation  # already converted (e.g. a baked dataset)
            raise KeyError(
                f"the depth step expects {self.depth_key!r} in the observation, got keys {sorted(observation)}; "
                "pass --rename_map to map the camera's key, or fix --policy.depth_key"
            )
        depth = observation[self.depth_key]
        if self.per_frame:
            missing = [k for k in (self.intrinsics_key, self.extrinsics_key) if k not in observation]
            if missing:
                raise KeyError(
                    f"the depth step converts {self.depth_key!r} with the calibration of each frame and expects "
                    f"{missing} in the observation, got keys {sorted(observation)}"
                )
            points = torch.from_numpy(
                self.converter(depth, observation[self.intrinsics_key], observation[self.extrinsics_key])
            )
        else:
            points = torch.from_numpy(self.converter(depth))
        if isinstance(depth, torch.Tensor) and depth.device.type != "cpu":
            points = points.to(depth.device)
        observation[OBS_POINTCLOUD] = points
        if not self.keep_depth:
            for key in self._consumed_keys():
                del observation[key]
        return observation

    def _consumed_keys(self) -> list[str]:
        return [self.depth_key, *((self.intrinsics_key, self.extrinsics_key) if self.per_frame else ())]

    def get_config(self) -> dict[str, Any]:
        values = self.converter.settings.to_values()
        search_height = values.pop("fps_search_height")
        return (
            {"depth_key": self.depth_key, "camera": self.camera, **values, "keep_depth": self.keep_depth}
            | (  # per-frame calibration only: a camera-file step saves what it always saved
                {
                    "intrinsics_key": self.intrinsics_key,
                    "extrinsics_key": self.extrinsics_key,
                    "depth_scale": self.depth_scale,
                }
                if self.per_frame
                else {}
            )
            | ({"fps_search_height": search_height} if search_height is not None else {})
        )

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if not self.keep_depth:
            for key in self._consumed_keys():
                obs.pop(key, None)
        obs[OBS_POINTCLOUD] = PolicyFeature(type=FeatureType.STATE, shape=(self.n_points, 3))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


def pointcloud_stats_from_box(box: list[float] | tuple[float, ...]) -> dict[str, torch.Tensor]:
    """MIN_MAX stats (3,) per axis of clouds cropped to ``box``: every point lies inside it by construction."""
    vals = torch.tensor([float(v) for v in box], dtype=torch.float32)
    return {"min": vals[:3].clone(), "max": vals[3:].clone()}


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


_STATS_OF_MODE = {
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
}


def unset_normalisation_stats(step) -> list[str]:
    """The features a LeRobot (un)normaliser step would pass through unchanged although its mode normalises them:
    statistics missing, or not finite (never set). Reads the step's public `features`, `norm_map` and state dict."""
    state = step.state_dict()
    unset = []
    for key, feature in step.features.items():
        mode = step.norm_map.get(feature.type, NormalizationMode.IDENTITY)
        names = _STATS_OF_MODE.get(mode, ())
        if any(f"{key}.{name}" not in state or not torch.isfinite(state[f"{key}.{name}"]).all() for name in names):
            unset.append(key)
    return unset


@dataclass
@ProcessorStepRegistry.register(name="pocketdp3_unset_normalisation_stats")
class UnsetStatsStep(ProcessorStep):
    """Stands first in processors built without normalisation statistics and refuses every call with one error.

    LeRobot's normaliser passes a feature without statistics through unchanged, so a policy served by processors
    built from a config alone (``make_pre_post_processors(config)`` without ``pretrained_path``) would act on raw
    values without any sign. The verdict is taken once, when the processors are built; processors built with
    statistics hold no such step. Saved and loaded with the processors, it keeps refusing.
    """

    features: list[str] = field(default_factory=list)

    @property
    def message(self) -> str:
        return (
            f"PocketDP3's processors were built without normalisation statistics for {self.features} (missing, or "
            "min/max not finite): they would pass raw values to and from the policy. Pass pretrained_path=<the "
            "checkpoint directory> to make_pre_post_processors to use the statistics saved with the policy (to train, "
            "dataset_stats=<dataset.meta.stats>)"
        )

    def __call__(self, transition):
        raise ValueError(self.message)

    def get_config(self) -> dict[str, Any]:
        return {"features": list(self.features)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _refusing_if_unset(step) -> list:
    """[UnsetStatsStep] when the (un)normaliser `step` lacks statistics it needs, else []."""
    unset = unset_normalisation_stats(step)
    return [UnsetStatsStep(features=unset)] if unset else []


def make_pocketdp3_pre_post_processors(
    config: PocketDP3Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> [depth -> point cloud] -> batch (states, images, point clouds) -> device -> normalise;
    unnormalise -> cpu.

    The point cloud is a STATE feature whose stats are per xyz axis, shape (C,), so MIN_MAX maps each
    axis to [-1, 1] (DP3's normalisation), broadcast over steps and points. With `config.depth_key` the
    depth step makes the cloud, and its stats are the crop box's bounds, whether the points are made on the fly
    (a dataset of depth frames has no point stats) or were baked by the converter. Built without the statistics
    a feature needs, both processors refuse every call with one error (:class:`UnsetStatsStep`).
    """
    depth_steps = []
    if config.depth_key is not None:
        depth_step = DepthToPointCloudStep.from_config(config)
        depth_steps.append(depth_step)
        if dataset_stats is not None:  # on the fly or baked, the same normalisation: the box
            dataset_stats = {**dataset_stats, OBS_POINTCLOUD: pointcloud_stats_from_box(depth_step.box)}
    s = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[
            *_refusing_if_unset(s.normalize),
            s.rename_observations,
            *depth_steps,
            s.add_batch_dim,
            PointCloudBatchStep(),
            s.to_device,
            s.normalize,
        ],
        output_steps=[*_refusing_if_unset(s.unnormalize), s.unnormalize, s.to_cpu],
    )
