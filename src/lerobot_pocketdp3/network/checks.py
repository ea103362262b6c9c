"""Input checks of the policy: one clear error for every malformed batch."""

from __future__ import annotations

import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from ..configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config

FINITE_CHECK_TRAINING_BATCHES = 2
"""Training batches checked for NaN/inf at the start of a run (every one with `check_finite_every_step`)."""


def _check_finite(name: str, value: Tensor) -> None:
    """Raises on NaN or inf. On a GPU this reads one value back to the host: a sync, so not on every step."""
    if not torch.isfinite(value).all():
        bad = (~torch.isfinite(value)).sum().item()
        raise ValueError(
            f"`{name}` contains {bad} NaN or inf value(s) (shape {tuple(value.shape)}); "
            "clean or drop those frames (the dataset's recording or the sensor produced them)"
        )


def check_observation(
    batch: dict[str, Tensor], config: PocketDP3Config, step_dims: int, check_finite: bool = True
) -> None:
    """Checks the policy inputs. `step_dims` is 1 for (B, ...) single-step inputs, 2 for (B, T, ...).

    Shapes are checked on the host (no sync); `check_finite` adds the NaN/inf check, which syncs on a GPU.
    """
    if OBS_POINTCLOUD not in batch:
        raise ValueError(
            f"PocketDP3 needs `{OBS_POINTCLOUD}` in the batch, got keys {sorted(batch)}; record point clouds "
            "with lerobot-pocketdp3-collect or convert depth with lerobot_pocketdp3.pointcloud"
        )
    pc = batch[OBS_POINTCLOUD]
    channels = config.pointcloud_feature.shape[-1]
    if pc.ndim != step_dims + 2 or pc.shape[-1] != channels or pc.shape[-2] < 1:
        lead = "(B, N, C)" if step_dims == 1 else "(B, T, N, C)"
        raise ValueError(
            f"`{OBS_POINTCLOUD}` must have shape {lead} with C={channels} and N >= 1, got {tuple(pc.shape)}"
        )
    n_points = config.pointcloud_feature.shape[0]
    if pc.shape[-2] != n_points:
        raise ValueError(
            f"`{OBS_POINTCLOUD}` has {pc.shape[-2]} points per cloud but this policy was configured for "
            f"{n_points} (the dataset's feature shape); every cloud must have {n_points} points: resample with "
            "lerobot_pocketdp3.pointcloud.sample_fixed_size (or the env's n_points)"
        )
    if step_dims == 2 and pc.shape[1] != config.n_obs_steps:
        raise ValueError(
            f"`{OBS_POINTCLOUD}` must have {config.n_obs_steps} observation steps (dim 1), got {tuple(pc.shape)}"
        )
    if check_finite:
        _check_finite(OBS_POINTCLOUD, pc)
    state_ft = config.robot_state_feature
    if state_ft is not None:
        if OBS_STATE not in batch:
            raise ValueError(
                f"PocketDP3 was configured with `{OBS_STATE}` {tuple(state_ft.shape)} but the "
                f"batch has none, got keys {sorted(batch)}"
            )
        state = batch[OBS_STATE]
        if state.ndim != step_dims + 1 or state.shape[-1] != state_ft.shape[0]:
            raise ValueError(f"`{OBS_STATE}` must end in dimension {state_ft.shape[0]}, got shape {tuple(state.shape)}")
        if check_finite:
            _check_finite(OBS_STATE, state)


def check_action(batch: dict[str, Tensor], config: PocketDP3Config, check_finite: bool = True) -> None:
    """Checks the training target `action` (B, horizon, A); `check_finite` as in :func:`check_observation`."""
    if ACTION not in batch:
        raise ValueError(f"Training PocketDP3 needs `{ACTION}` in the batch, got keys {sorted(batch)}")
    action = batch[ACTION]
    a = config.action_feature.shape[0]
    if action.ndim != 3 or action.shape[1:] != (config.horizon, a):
        raise ValueError(f"`{ACTION}` must have shape (B, horizon={config.horizon}, A={a}), got {tuple(action.shape)}")
    if check_finite:
        _check_finite(ACTION, action)
