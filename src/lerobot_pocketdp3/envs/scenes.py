"""Disjoint scene streams: a demonstration scene can never be an evaluation scene.

Every simulated env of this package turns the ``seed`` a caller passes to ``reset(seed=...)`` into the
seed of the simulator's own random generator through :func:`scene_seed`, which depends on the env's
*scene stream*:

* ``"eval"`` (the default, and the only stream an ``EnvConfig`` can build, so every env that
  ``lerobot-train`` and ``lerobot-eval`` create uses it): seed ``s`` -> ``2 * s + 1`` (odd);
* ``"demo"`` (used by demonstration collection only): seed ``s`` -> ``2 * s`` (even).

The two images never meet, so whatever seeds a user gives the collector and the evaluator (``--seed=0``
for both, say), no evaluation episode starts from the simulator state of a demonstration. The stream is
recorded with every collected dataset (``meta/pocketdp3_collection.json``).

A reset without a seed (``reset()``, ``--seed=null`` in LeRobot) does not fall back on the simulator's own
generator, whose next scene could be anything: :func:`simulator_seed` draws a scene number from the env's
gymnasium generator and maps it through the same stream, so unseeded scenes stay in their stream too.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

__all__ = ["DEMO_STREAM", "EVAL_STREAM", "SCENE_STREAMS", "SceneStream", "scene_seed", "simulator_seed"]

SceneStream = Literal["demo", "eval"]
DEMO_STREAM: SceneStream = "demo"
EVAL_STREAM: SceneStream = "eval"
SCENE_STREAMS: tuple[SceneStream, ...] = (DEMO_STREAM, EVAL_STREAM)


def scene_seed(seed: int, stream: SceneStream) -> int:
    """The simulator seed of scene ``seed`` in ``stream``: ``2 * seed`` (demo) or ``2 * seed + 1`` (eval)."""
    if stream not in SCENE_STREAMS:
        raise ValueError(f"scene stream must be one of {SCENE_STREAMS}, got {stream!r}")
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"reset seeds must be >= 0, got {seed}")
    return 2 * seed + (0 if stream == DEMO_STREAM else 1)


_UNSEEDED_SCENES = 2**31
"""Unseeded resets draw their scene number from [0, 2**31)."""


def simulator_seed(seed: int | None, stream: SceneStream, rng: np.random.Generator) -> int:
    """The simulator seed for ``reset(seed=seed)`` in ``stream``.

    A given ``seed`` goes through :func:`scene_seed`; ``None`` draws a scene number from ``rng`` (the env's
    gymnasium ``np_random``) and maps that, so every reset lands in its stream's half of the simulator seeds.
    """
    if seed is None:
        seed = int(rng.integers(0, _UNSEEDED_SCENES))
    return scene_seed(seed, stream)
