"""The MetaWorld v3 task table: expert policy, crop box and camera for each of the 50 tasks.

This module is data. Every task gets :data:`DEFAULT_BOX` and :data:`DEFAULT_CAMERA` unless
:data:`_OVERRIDES` says otherwise; :func:`get_task` looks a row up and fails with close matches.

Camera and box follow DP3 (NOTES.md): MetaWorld's ``corner2`` camera moved to (0.6, 0.295, 0.8),
128 x 128 depth, a box around the table top in world coordinates (the table top is z = 0, so
z > 0.005 drops it). ``corner2`` is mounted upside down in the MetaWorld model (its image's up
vector points at the floor), so by default the camera is turned 180 degrees about its optical axis:
the RGB image comes out upright and the point cloud, being in world coordinates, is unchanged.
In hand-insert, pick-out-of-hole and sweep-into the table top is raised to z ~ 0.05 and stays in the
cloud (its hole is part of the task).

MetaWorld 3.0.0's scripted experts, 200 steps from seeds 0-9, episodes passing DP3's filter (success
on >= 5 steps): 10/10 on 42 tasks; 9/10 on bin-picking, box-close, peg-insert-side, soccer and
sweep-into; 8/10 on handle-press-side; 6/10 on stick-pull; 5/10 on push-back. None fails outright;
collection skips a rejected seed and tries the next one.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, replace

from lerobot_pocketdp3.pointcloud import CropBox

__all__ = ["DEFAULT_BOX", "DEFAULT_CAMERA", "TASKS", "CameraSpec", "MetaWorldTask", "get_task"]


@dataclass(frozen=True)
class CameraSpec:
    """A camera of the MetaWorld model, optionally moved.

    ``position`` (3,) replaces the model's camera position (world frame; None keeps it); the
    orientation and field of view are the model's, turned 180 degrees about the optical axis when
    ``upright`` is set.
    """

    name: str
    position: tuple[float, float, float] | None = None
    upright: bool = True


@dataclass(frozen=True)
class MetaWorldTask:
    """One row of the table."""

    name: str
    """MetaWorld v3 task name, e.g. ``assembly-v3``."""
    expert: str
    """Class name of the scripted expert in ``metaworld.policies``."""
    box: CropBox
    """Workspace crop box, world frame (metres)."""
    camera: CameraSpec


DEFAULT_BOX = CropBox(low=(-0.55, 0.25, 0.005), high=(0.55, 0.95, 0.7))
DEFAULT_CAMERA = CameraSpec(name="corner2", position=(0.6, 0.295, 0.8), upright=True)

_EXPERTS: dict[str, str] = {
    "assembly-v3": "SawyerAssemblyV3Policy",
    "basketball-v3": "SawyerBasketballV3Policy",
    "bin-picking-v3": "SawyerBinPickingV3Policy",
    "box-close-v3": "SawyerBoxCloseV3Policy",
    "button-press-topdown-v3": "SawyerButtonPressTopdownV3Policy",
    "button-press-topdown-wall-v3": "SawyerButtonPressTopdownWallV3Policy",
    "button-press-v3": "SawyerButtonPressV3Policy",
    "button-press-wall-v3": "SawyerButtonPressWallV3Policy",
    "coffee-button-v3": "SawyerCoffeeButtonV3Policy",
    "coffee-pull-v3": "SawyerCoffeePullV3Policy",
    "coffee-push-v3": "SawyerCoffeePushV3Policy",
    "dial-turn-v3": "SawyerDialTurnV3Policy",
    "disassemble-v3": "SawyerDisassembleV3Policy",
    "door-close-v3": "SawyerDoorCloseV3Policy",
    "door-lock-v3": "SawyerDoorLockV3Policy",
    "door-open-v3": "SawyerDoorOpenV3Policy",
    "door-unlock-v3": "SawyerDoorUnlockV3Policy",
    "drawer-close-v3": "SawyerDrawerCloseV3Policy",
    "drawer-open-v3": "SawyerDrawerOpenV3Policy",
    "faucet-close-v3": "SawyerFaucetCloseV3Policy",
    "faucet-open-v3": "SawyerFaucetOpenV3Policy",
    "hammer-v3": "SawyerHammerV3Policy",
    "hand-insert-v3": "SawyerHandInsertV3Policy",
    "handle-press-side-v3": "SawyerHandlePressSideV3Policy",
    "handle-press-v3": "SawyerHandlePressV3Policy",
    "handle-pull-side-v3": "SawyerHandlePullSideV3Policy",
    "handle-pull-v3": "SawyerHandlePullV3Policy",
    "lever-pull-v3": "SawyerLeverPullV3Policy",
    "peg-insert-side-v3": "SawyerPegInsertionSideV3Policy",
    "peg-unplug-side-v3": "SawyerPegUnplugSideV3Policy",
    "pick-out-of-hole-v3": "SawyerPickOutOfHoleV3Policy",
    "pick-place-v3": "SawyerPickPlaceV3Policy",
    "pick-place-wall-v3": "SawyerPickPlaceWallV3Policy",
    "plate-slide-back-side-v3": "SawyerPlateSlideBackSideV3Policy",
    "plate-slide-back-v3": "SawyerPlateSlideBackV3Policy",
    "plate-slide-side-v3": "SawyerPlateSlideSideV3Policy",
    "plate-slide-v3": "SawyerPlateSlideV3Policy",
    "push-back-v3": "SawyerPushBackV3Policy",
    "push-v3": "SawyerPushV3Policy",
    "push-wall-v3": "SawyerPushWallV3Policy",
    "reach-v3": "SawyerReachV3Policy",
    "reach-wall-v3": "SawyerReachWallV3Policy",
    "shelf-place-v3": "SawyerShelfPlaceV3Policy",
    "soccer-v3": "SawyerSoccerV3Policy",
    "stick-pull-v3": "SawyerStickPullV3Policy",
    "stick-push-v3": "SawyerStickPushV3Policy",
    "sweep-into-v3": "SawyerSweepIntoV3Policy",
    "sweep-v3": "SawyerSweepV3Policy",
    "window-close-v3": "SawyerWindowCloseV3Policy",
    "window-open-v3": "SawyerWindowOpenV3Policy",
}

# Per-task departures from the defaults (fields of MetaWorldTask), e.g.
# "shelf-place-v3": {"box": CropBox(...)}. None are needed: the default box keeps 1,000-6,000 points
# of every task's objects at reset (checked for seeds 0-2 of all 50 tasks), and widening it pulls in
# the table's back rim (y ~ 1.0).
_OVERRIDES: dict[str, dict[str, object]] = {}


def _build() -> dict[str, MetaWorldTask]:
    unknown = set(_OVERRIDES) - set(_EXPERTS)
    if unknown:
        raise RuntimeError(f"task-table overrides for unknown tasks: {sorted(unknown)}")
    table = {}
    for name, expert in _EXPERTS.items():
        row = MetaWorldTask(name=name, expert=expert, box=DEFAULT_BOX, camera=DEFAULT_CAMERA)
        table[name] = replace(row, **_OVERRIDES.get(name, {}))
    return table


TASKS: dict[str, MetaWorldTask] = _build()
"""All 50 MetaWorld v3 tasks, by name."""


def get_task(name: str) -> MetaWorldTask:
    """The row for ``name`` (a ``metaworld-`` prefix is accepted).

    An unknown name raises :class:`ValueError` listing close matches.
    """
    if name in TASKS:
        return TASKS[name]
    if name.removeprefix("metaworld-") in TASKS:  # LeRobot's own MetaWorld env spells tasks so
        return TASKS[name.removeprefix("metaworld-")]
    close = difflib.get_close_matches(name, list(TASKS), n=5, cutoff=0.5)
    if not close and not name.endswith("-v3"):
        close = difflib.get_close_matches(f"{name}-v3", list(TASKS), n=5, cutoff=0.5)
    known = f"known tasks: {', '.join(sorted(TASKS))}"
    hint = f"did you mean {', '.join(close)}? ({known})" if close else known
    raise ValueError(f"unknown MetaWorld task {name!r} ({len(TASKS)} v3 tasks known); {hint}")
