"""torch.compile for the network's optional compiled paths (``inference_backend``, ``pointnet_winner_search``).

One way to compile and one error when compiling cannot work on the machine (no C++ compiler on a CPU, no Triton on a
GPU): the error names the setting that asked for the compiled path and its eager value.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def compile_static(fn: Callable, cpp_wrapper: bool) -> Callable:
    """`fn` through torch.compile (Inductor, static shapes): compiled on its first call for each input shape, dtype
    and device. Module weights stay inputs of the program (no freezing), so in-place updates and `load_state_dict`
    are seen by the next call. `cpp_wrapper`: the program's kernels and matrix calls are launched from C++ instead of
    a generated Python function, which costs less per call (for programs of many small calls)."""
    return torch.compile(fn, dynamic=False, options={"cpp_wrapper": cpp_wrapper})


def call_compiled(compiled: Callable, setting: str, *args):
    """`compiled(*args)`; a failed compilation becomes one RuntimeError naming `--policy.<setting>=eager`."""
    try:
        return compiled(*args)
    except torch._dynamo.exc.BackendCompilerFailed as e:
        device = next((a.device.type for a in args if isinstance(a, torch.Tensor)), "cpu")
        raise RuntimeError(
            f"{setting}='compile' could not compile for {device} "
            f"({type(e.inner_exception).__name__}: {e.inner_exception}); it needs a C++ compiler "
            f"on a CPU or Triton on a GPU. Use --policy.{setting}=eager instead."
        ) from e
