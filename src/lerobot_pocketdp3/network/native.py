"""PocketDP3's C++ CPU operators, built with the machine's C++ compiler on first use.

The first of the ``*_op`` functions below to be called compiles the sources in ``csrc/`` into one library against the
installed torch (seconds, once per machine, torch version and source; the log says how long it took) and loads it:
``torch.ops.lerobot_pocketdp3``'s ``pointnet_winner_search`` and ``pointnet_winner_backward`` (the point encoder's
training search), ``farthest_point_sampling`` (the point pipeline's search with no tree), ``mixer_modulations`` and
``mixer_step`` (the Diffusion Mixer at inference, for the compiled backend on a CPU). The shared library is cached in
``$TORCH_EXTENSIONS_DIR/lerobot_pocketdp3`` (default ``~/.cache/torch_extensions``), under a name that holds a hash of
everything it was built from, so a new source, torch or CPU class builds anew. The sources compile side by side in a
temporary folder, and the library is renamed into place: a build that fails or is interrupted leaves no library
behind. Nothing is built or loaded at import.

The code is compiled for the CPU class torch reports (``torch.backends.cpu.get_cpu_capability()``: AVX2 or AVX-512
instructions where torch uses them, the compiler's defaults elsewhere), never ``-march=native``, so a cache shared
between machines of one class stays valid. It is compiled with OpenMP, whose runtime torch already holds, so that
``at::parallel_for`` spreads the clouds over torch's threads (without it the loop would run on one thread).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

logger = logging.getLogger(__name__)

CSRC = Path(__file__).with_name("csrc")
SOURCES = (CSRC / "winner_search.cpp", CSRC / "farthest_point_sampling.cpp", CSRC / "diffusion_mixer.cpp")

_ARCH_FLAGS = {
    "AVX2": ["-mavx2", "-mfma", "-mf16c"],
    "AVX512": ["-mavx512f", "-mavx512dq", "-mavx512bw", "-mavx512vl", "-mavx2", "-mfma", "-mf16c"],
}


class NativeBuildError(RuntimeError):
    """The C++ operators could not be built or loaded here (no C++ compiler, or the compiler failed)."""


def cache_dir() -> Path:
    """Where the built libraries live: ``$TORCH_EXTENSIONS_DIR/lerobot_pocketdp3``, by default under
    ``~/.cache/torch_extensions`` (``$XDG_CACHE_HOME`` if set)."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root is None:
        root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "torch_extensions"
    return Path(root) / "lerobot_pocketdp3"


def compiler() -> str | None:
    """The C++ compiler: ``$CXX`` if set, else the first of c++, g++, clang++ on the PATH; None if there is none."""
    if os.environ.get("CXX"):
        return shutil.which(os.environ["CXX"])  # None when $CXX names no program
    return next((path for name in ("c++", "g++", "clang++") if (path := shutil.which(name))), None)


def compile_commands(cxx: str, sources: Sequence[Path], output: Path) -> tuple[list[list[str]], list[str]]:
    """The compiler's command lines, against this torch: one per source (the object file beside `output`, named
    after the source), then the one that links them into the shared library `output`."""
    root = Path(torch.__file__).parent
    includes = [root / "include", root / "include" / "torch" / "csrc" / "api" / "include"]
    libs = [root / "lib"]
    x86 = platform.machine() in ("x86_64", "AMD64")
    arch = _ARCH_FLAGS.get(torch.backends.cpu.get_cpu_capability(), []) if x86 else []
    flags = [cxx, "-O3", "-std=c++20", "-fPIC", "-fopenmp", *arch]
    flags += [f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"]
    flags += [f"-I{p}" for p in includes]
    objects = [output.with_name(f"{source.stem}.o") for source in sources]
    compiles = [[*flags, "-c", str(source), "-o", str(obj)] for source, obj in zip(sources, objects, strict=True)]
    link = [cxx, "-shared", "-fopenmp", *map(str, objects), "-o", str(output)]
    link += [f"-L{p}" for p in libs] + [f"-Wl,-rpath,{p}" for p in libs] + ["-lc10", "-ltorch_cpu", "-ltorch"]
    if platform.system() == "Darwin":
        link += ["-undefined", "dynamic_lookup"]
    return compiles, link


def _library_path(cxx: str) -> Path:
    key = hashlib.sha256()
    for source in SOURCES:
        key.update(source.name.encode() + b"\0" + source.read_bytes())
    compiles, link = compile_commands(cxx, [Path(s.name) for s in SOURCES], Path("out.so"))
    key.update(repr([*compiles, link]).encode())
    key.update(torch.__version__.encode())
    return cache_dir() / f"ops-{torch.backends.cpu.get_cpu_capability().lower()}-{key.hexdigest()[:16]}.so"


def _run_all(commands: Sequence[list[str]], names: Sequence[str]) -> None:
    """Runs the commands side by side; one :class:`NativeBuildError` naming the first that failed, with the tail of
    its messages. None is left running when this returns or raises (an interrupt included)."""
    procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for c in commands]
    try:
        results = [(proc.communicate()[1], proc.returncode) for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for name, (stderr, code) in zip(names, results, strict=True):
        if code != 0:
            tail = "\n".join(stderr.strip().splitlines()[-15:])
            raise NativeBuildError(f"{commands[0][0]} failed to build {name} (exit {code}):\n{tail}")


def build(cxx: str | None = None) -> Path:
    """The built library's path, compiling it first if the cache lacks it; one :class:`NativeBuildError` on failure.

    The sources compile side by side, in a temporary folder beside the library. Processes that build at once
    (several ranks of a torchrun job) take turns on a lock file; the second finds the library in place.
    """
    if os.name != "posix":
        raise NativeBuildError(f"building the C++ operators needs a POSIX system, got {os.name=}")
    import fcntl

    cxx = cxx or compiler()
    if cxx is None:
        raise NativeBuildError(
            f"no C++ compiler found (CXX={os.environ.get('CXX', '')!r}; set $CXX or install g++ or clang++)"
        )
    path = _library_path(cxx)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            return path
        for stale in [*path.parent.glob("*.so.tmp"), *path.parent.glob("*.build")]:  # a killed build's (the lock
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink(missing_ok=True)  # is ours: none runs now)
        logger.info("Building PocketDP3's C++ operators (once per machine and torch version) into %s", path)
        start = time.perf_counter()
        work = Path(tempfile.mkdtemp(suffix=".build", dir=path.parent))
        try:
            library = work / path.name
            compiles, link = compile_commands(cxx, SOURCES, library)
            _run_all(compiles, [s.name for s in SOURCES])
            _run_all([link], [path.name])
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(library, 0o755 & ~umask)  # as any library is read, whatever the folder's mode
            os.replace(library, path)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        logger.info("Built PocketDP3's C++ operators in %.0f s", time.perf_counter() - start)
    return path


def load() -> None:
    """Builds (if the cache lacks it) and loads the library, once per process; one :class:`NativeBuildError` when
    that cannot be done here (the same error again on every later call, without a second try)."""
    failure = _load_library()
    if failure is not None:
        raise failure


@functools.cache
def _load_library() -> NativeBuildError | None:
    try:
        torch.ops.load_library(str(build()))
    except NativeBuildError as e:
        return e
    except OSError as e:
        return NativeBuildError(f"could not load PocketDP3's C++ operators: {e}")
    return None


def winner_search_op() -> Callable:
    """``torch.ops.lerobot_pocketdp3.pointnet_winner_search`` (:func:`load` first)."""
    load()
    return torch.ops.lerobot_pocketdp3.pointnet_winner_search


def winner_backward_op() -> Callable:
    """``torch.ops.lerobot_pocketdp3.pointnet_winner_backward`` (:func:`load` first)."""
    load()
    return torch.ops.lerobot_pocketdp3.pointnet_winner_backward


def farthest_point_sampling_op() -> Callable:
    """``torch.ops.lerobot_pocketdp3.farthest_point_sampling`` (:func:`load` first): ``(points (M, 3) float32,
    n_samples, start) -> (n_samples,) int64`` indices, exact farthest point sampling from ``start`` with every point
    checked at every step; among points equally far, the first. Points must be finite."""
    load()
    return torch.ops.lerobot_pocketdp3.farthest_point_sampling


def mixer_modulations_op() -> Callable:
    """``torch.ops.lerobot_pocketdp3.mixer_modulations`` (:func:`load` first): ``(global_cond (B, G), embeddings
    (S, E), weights) -> (K, S, B, 3D)``, float32 on the CPU, the Diffusion Mixer's modulations of S timesteps from
    their sinusoidal embeddings (:meth:`~.mixer.DiffusionMixer.modulation_weights` lists the weights in its order)."""
    load()
    return torch.ops.lerobot_pocketdp3.mixer_modulations


def mixer_step_op() -> Callable:
    """``torch.ops.lerobot_pocketdp3.mixer_step`` (:func:`load` first): ``(sample (B, H, A), modulation (K, B, 3D),
    weights, eps) -> (B, H, A)``, float32 on the CPU, one Diffusion Mixer denoising step with the blocks' modulations
    given (:meth:`~.mixer.DiffusionMixer.step_weights` lists the weights and eps in its order). Both Diffusion Mixer
    operators have Meta kernels, so a compiled program can call them."""
    load()
    return torch.ops.lerobot_pocketdp3.mixer_step


def winner_search_op_for(setting: str) -> Callable:
    """:func:`winner_search_op`, with a failure as one RuntimeError that names `--policy.<setting>=eager`."""
    try:
        return winner_search_op()
    except NativeBuildError as e:
        raise RuntimeError(
            f"{setting}='fused' could not build its C++ operator ({e}). Use --policy.{setting}=eager"
        ) from e


def _works_or_warns(ops: Sequence[Callable], failure: str) -> bool:
    """Whether the operators' accessors `ops` load the library; where they do not, one warning: `failure` with the
    build error in place of ``{error}``."""
    try:
        for op in ops:
            op()
    except NativeBuildError as e:
        logger.warning(failure.format(error=e))
        return False
    return True


@functools.cache
def winner_search_available() -> bool:
    """Whether :func:`winner_search_op` works here; where it does not, one warning says so and what runs instead."""
    return _works_or_warns(
        [winner_search_op],
        "PocketDP3 could not build its C++ winner search ({error}); training on this CPU uses the slower eager "
        "search (--policy.pointnet_winner_search=eager to choose it and skip this attempt)",
    )


@functools.cache
def farthest_point_sampling_available() -> bool:
    """Whether :func:`farthest_point_sampling_op` works here; where it does not, one warning says so and what runs
    instead."""
    return _works_or_warns(
        [farthest_point_sampling_op],
        "PocketDP3 could not build its C++ operators ({error}); farthest point sampling with fps_search_height=0 "
        "searches the KD-tree of fps_tree_height instead (the same start and points, ties aside; slower)",
    )


@functools.cache
def diffusion_mixer_available() -> bool:
    """Whether :func:`mixer_modulations_op` and :func:`mixer_step_op` work here; where they do not, one warning says
    so and what runs instead."""
    return _works_or_warns(
        [mixer_modulations_op, mixer_step_op],
        "PocketDP3 could not build its C++ operators ({error}); the compiled inference backend runs the Diffusion "
        "Mixer's steps as Inductor code instead (the same actions to float rounding; slower on a CPU)",
    )
