#!/usr/bin/env python
"""One-off: the DAPG expert pickles of aravindr93/hand_dapg -> pickle-free ``.npz`` files for the package.

``python tools/convert_dapg_experts.py --src ../shared/adroit/dapg_policies \
--dst src/lerobot_pocketdp3/experts/adroit``

Each pickle holds an ``mjrl.policies.gaussian_mlp.MLP`` whose ``model`` is an ``mjrl.utils.fc_network.FCNetwork``:
``a = out_scale * fc_L(tanh(... tanh(fc_1((o - in_shift) / (in_scale + 1e-8))))) + out_shift``, torch tensors
inside. This script is the only place in the project that unpickles them: mjrl classes are replaced by empty stubs
(mjrl is not installed), ``numpy.core`` is mapped to ``numpy._core`` (NumPy 2), and the torch pieces load through
torch. Every class the pickle names must be in an allow-list, so nothing else can be executed. The output per task
(``<task>.npz``, loaded at run time with ``allow_pickle=False``; see :mod:`lerobot_pocketdp3.experts`):

* ``in_shift``, ``in_scale`` (obs,), ``out_shift``, ``out_scale`` (act,): float64;
* ``w0``, ``b0``, ..., ``w{L-1}``, ``b{L-1}``: the Linear layers, weights (out, in), float64;
* ``log_std`` (act,): the Gaussian's log standard deviation (unused by the deterministic rollout);
* ``source``: a 0-d unicode array naming the original file.
"""

from __future__ import annotations

import argparse
import io
import pickle
import shutil
import sys
from pathlib import Path

import numpy as np

TASKS = ("door", "hammer", "pen", "relocate")


class _Stub:
    """Stands in for an mjrl class (or a removed torch internal): keeps the pickled state as attributes."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        pass

    def __setstate__(self, state: object) -> None:
        self.__dict__.update(state if isinstance(state, dict) else {"_state": state})


_ALLOWED_MODULE_PREFIXES = ("numpy", "collections", "builtins", "copyreg", "_codecs", "torch")


class _DapgUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> object:
        import torch

        if module.startswith("mjrl.") or name == "_get_thnn_function_backend":
            return type(name, (_Stub,), {})
        if module.startswith("numpy.core"):
            module = "numpy._core" + module.removeprefix("numpy.core")
        if module == "torch._C" and name == "_VariableFunctions":
            return torch  # only its `tanh` is referenced, as the network's nonlinearity
        if module == "torch.storage" and name == "_load_from_bytes":
            return lambda raw: torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
        if not module.startswith(_ALLOWED_MODULE_PREFIXES):
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a DAPG pickle")
        return super().find_class(module, name)


def _array(t: object) -> np.ndarray:
    return np.asarray(t.detach().cpu().numpy() if hasattr(t, "detach") else t, dtype=np.float64)


def convert(src: Path, dst: Path) -> dict[str, np.ndarray]:
    """Read one DAPG pickle ``src`` and write ``dst`` (.npz); returns the arrays written."""
    with src.open("rb") as f:
        policy = _DapgUnpickler(f).load()
    model = policy.model
    if "tanh" not in repr(getattr(model, "nonlinearity", "")):
        raise ValueError(f"{src}: expected a tanh network, got nonlinearity {model.nonlinearity!r}")
    layers = list(model._modules["fc_layers"]._modules.values())
    arrays: dict[str, np.ndarray] = {
        "in_shift": _array(model.in_shift),
        "in_scale": _array(model.in_scale),
        "out_shift": _array(model.out_shift),
        "out_scale": _array(model.out_scale),
        "log_std": _array(policy.log_std),
        "source": np.array(f"aravindr93/hand_dapg dapg/policies/{src.name}"),
    }
    for i, layer in enumerate(layers):
        arrays[f"w{i}"] = _array(layer.weight)
        arrays[f"b{i}"] = _array(layer.bias)
    tmp = dst.with_name(f".{dst.name}.tmp")
    with tmp.open("wb") as f:
        np.savez(f, **arrays)
    tmp.replace(dst)
    return arrays


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", type=Path, required=True, help="folder with <task>-v0.pickle and LICENSE")
    p.add_argument("--dst", type=Path, required=True, help="folder to write <task>.npz into")
    args = p.parse_args(argv)
    args.dst.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        arrays = convert(args.src / f"{task}-v0.pickle", args.dst / f"{task}.npz")
        sizes = [arrays[f"w{i}"].shape for i in range(sum(k.startswith("w") for k in arrays))]
        print(f"{task}: layers {sizes} -> {args.dst / f'{task}.npz'}")
    shutil.copyfile(args.src / "LICENSE", args.dst / "LICENSE")
    return 0


if __name__ == "__main__":
    sys.exit(main())
