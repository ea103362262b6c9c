"""The network's C++ CPU operators, built with the machine's C++ compiler on first use (``pointnet_winner_search``).

:func:`winner_search_op` compiles ``csrc/winner_search.cpp`` against the installed torch (seconds, once per machine,
torch version and source; the log says how long it took) and loads it as
``torch.ops.lerobot_pocketdp3.pointnet_winner_search``. The shared library is cached in
``$TORCH_EXTENSIONS_DIR/lerobot_pocketdp3`` (default ``~/.cache/torch_extensions``), under a name that holds a hash of
everything it was built from, so a new source, torch or CPU class builds anew. It is compiled into a temporary file and
renamed into place: a build that fails or is interrupted leaves no library behind. Nothing is built or loaded at import.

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
from collections.abc import Callable
from pathlib import Path

import torch

logger = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("csrc") / "winner_search.cpp"

_ARCH_FLAGS = {
    "AVX2": ["-mavx2", "-mfma", "-mf16c"],
    "AVX512": ["-mavx512f", "-mavx512dq", "-mavx512bw", "-mavx512vl", "-mavx2", "-mfma", "-mf16c"],
}


class NativeBuildError(RuntimeError):
    """The C++ operator could not be built or loaded here (no C++ compiler, or the compiler failed)."""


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


def compile_command(cxx: str, source: Path, output: Path) -> list[str]:
    """The compiler's command line for `source` as a shared library at `output`, against this torch."""
    root = Path(torch.__file__).parent
    includes = [root / "include", root / "include" / "torch" / "csrc" / "api" / "include"]
    libs = [root / "lib"]
    x86 = platform.machine() in ("x86_64", "AMD64")
    arch = _ARCH_FLAGS.get(torch.backends.cpu.get_cpu_capability(), []) if x86 else []
    command = [cxx, "-O3", "-std=c++20", "-shared", "-fPIC", "-fopenmp", *arch]
    command += [f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"]
    command += [f"-I{p}" for p in includes]
    command += [str(source), "-o", str(output)]
    command += [f"-L{p}" for p in libs] + [f"-Wl,-rpath,{p}" for p in libs] + ["-lc10", "-ltorch_cpu", "-ltorch"]
    if platform.system() == "Darwin":
        command += ["-undefined", "dynamic_lookup"]
    return command


def _library_path(cxx: str) -> Path:
    key = hashlib.sha256()
    key.update(SOURCE.read_bytes())
    key.update(" ".join(compile_command(cxx, Path("src.cpp"), Path("out.so"))).encode())
    key.update(torch.__version__.encode())
    return cache_dir() / f"winner_search-{torch.backends.cpu.get_cpu_capability().lower()}-{key.hexdigest()[:16]}.so"


def build(cxx: str | None = None) -> Path:
    """The built library's path, compiling it first if the cache lacks it; one :class:`NativeBuildError` on failure.

    Processes that build at once (several ranks of a torchrun job) take turns on a lock file; the second finds the
    library in place.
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
        for stale in path.parent.glob("*.so.tmp"):  # left by a build that was killed (none runs: the lock is ours)
            stale.unlink(missing_ok=True)
        logger.info("Building PocketDP3's C++ winner search (once per machine and torch version) into %s", path)
        start = time.perf_counter()
        fd, tmp = tempfile.mkstemp(suffix=".so.tmp", dir=path.parent)
        os.close(fd)
        try:
            result = subprocess.run(compile_command(cxx, SOURCE, Path(tmp)), capture_output=True, text=True)
            if result.returncode != 0:
                tail = "\n".join(result.stderr.strip().splitlines()[-15:])
                raise NativeBuildError(f"{cxx} failed to build {SOURCE.name} (exit {result.returncode}):\n{tail}")
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o755 & ~umask)  # mkstemp's file is private; the library is read like any other
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        logger.info("Built PocketDP3's C++ winner search in %.0f s", time.perf_counter() - start)
    return path


def winner_search_op() -> Callable:
    """``torch.ops.lerobot_pocketdp3.pointnet_winner_search``, built and loaded once per process; one
    :class:`NativeBuildError` when that cannot be done here (the same error again on every later call, without a
    second try)."""
    op = _load_winner_search()
    if isinstance(op, NativeBuildError):
        raise op
    return op


@functools.cache
def _load_winner_search() -> Callable | NativeBuildError:
    try:
        path = build()
        torch.ops.load_library(str(path))
    except NativeBuildError as e:
        return e
    except OSError as e:
        return NativeBuildError(f"could not load the C++ winner search: {e}")
    return torch.ops.lerobot_pocketdp3.pointnet_winner_search


def winner_backward_op() -> Callable:
    """``torch.ops.lerobot_pocketdp3.pointnet_winner_backward``, from the library of :func:`winner_search_op`."""
    winner_search_op()
    return torch.ops.lerobot_pocketdp3.pointnet_winner_backward


def winner_search_op_for(setting: str) -> Callable:
    """:func:`winner_search_op`, with a failure as one RuntimeError that names `--policy.<setting>=eager`."""
    try:
        return winner_search_op()
    except NativeBuildError as e:
        raise RuntimeError(
            f"{setting}='fused' could not build its C++ operator ({e}). Use --policy.{setting}=eager"
        ) from e


@functools.cache
def winner_search_available() -> bool:
    """Whether :func:`winner_search_op` works here; where it does not, one warning says so and what runs instead."""
    try:
        winner_search_op()
    except NativeBuildError as e:
        logger.warning(
            "PocketDP3 could not build its C++ winner search (%s); training on this CPU uses the slower eager "
            "search (--policy.pointnet_winner_search=eager to choose it and skip this attempt)",
            e,
        )
        return False
    return True
