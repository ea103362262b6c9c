"""Expert policies shipped with the package, loaded without pickle.

``adroit/<task>.npz`` are the DAPG experts of aravindr93/hand_dapg (Apache-2.0; ``adroit/LICENSE`` and
``adroit/NOTICE``), converted once from their original pickles by ``tools/convert_dapg_experts.py``. At run time
they load with ``np.load(..., allow_pickle=False)`` and act deterministically: the Gaussian's mean, clipped to the
action space [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["ADROIT_EXPERT_DIR", "DapgExpert", "MissingExpertError", "load_dapg_expert"]

ADROIT_EXPERT_DIR = Path(str(resources.files(__package__) / "adroit"))
"""Folder of the shipped Adroit experts (``<task>.npz``)."""


class MissingExpertError(FileNotFoundError):
    """The expert file of a task is not there."""


@dataclass(frozen=True)
class DapgExpert:
    """mjrl's tanh MLP: ``a = clip(out_scale * f((o - in_shift) / (in_scale + 1e-8)) + out_shift, -1, 1)``.

    ``weights[i]`` is (out, in) and ``biases[i]`` (out,); every layer but the last is followed by tanh.
    """

    in_shift: NDArray[np.float64]
    in_scale: NDArray[np.float64]
    out_shift: NDArray[np.float64]
    out_scale: NDArray[np.float64]
    weights: tuple[NDArray[np.float64], ...]
    biases: tuple[NDArray[np.float64], ...]

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.weights[-1].shape[0])

    def get_action(self, obs: NDArray) -> NDArray[np.float32]:
        """(obs_dim,) gymnasium-robotics observation -> (action_dim,) float32 mean action in [-1, 1]."""
        x = np.asarray(obs, dtype=np.float64).reshape(-1)
        if x.shape != (self.obs_dim,):
            raise ValueError(f"the expert expects an observation of shape ({self.obs_dim},), got {np.shape(obs)}")
        x = (x - self.in_shift) / (self.in_scale + 1e-8)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = w @ x + b
            if i < len(self.weights) - 1:
                x = np.tanh(x)
        return np.clip(x * self.out_scale + self.out_shift, -1.0, 1.0).astype(np.float32)


def load_dapg_expert(path: str | Path) -> DapgExpert:
    """Load a converted DAPG expert (``.npz``, no pickle); a missing file raises :class:`MissingExpertError`."""
    path = Path(path)
    if not path.is_file():
        raise MissingExpertError(
            f"expert file {path} not found; the package ships it under lerobot_pocketdp3/experts/adroit/ "
            "(reinstall the package, or regenerate it with tools/convert_dapg_experts.py)"
        )
    with np.load(path, allow_pickle=False) as f:
        n_layers = sum(1 for k in f.files if k.startswith("w"))
        if n_layers < 1:
            raise ValueError(f"{path} holds no layers (w0, b0, ...): not a converted DAPG expert")
        return DapgExpert(
            in_shift=f["in_shift"],
            in_scale=f["in_scale"],
            out_shift=f["out_shift"],
            out_scale=f["out_scale"],
            weights=tuple(f[f"w{i}"] for i in range(n_layers)),
            biases=tuple(f[f"b{i}"] for i in range(n_layers)),
        )
