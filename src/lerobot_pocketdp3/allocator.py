"""Freed memory kept for reuse in a process that trains PocketDP3 on a CPU (glibc's malloc).

glibc returns large freed blocks to the operating system: blocks above its mmap threshold are unmapped when freed,
and the top of the heap is trimmed once more than the trim threshold is free there. A training step frees and
allocates its activations and gradients (megabytes each) every step, so under the default, self-adjusting
thresholds the process maps them back in page by page, tens of thousands of page faults a step, each costing
microseconds (more inside a virtual machine). With the mmap threshold set to `MMAP_THRESHOLD` and trimming
off, freed blocks stay in the heap and the next step reuses them: the process keeps its high-water mark (for
a training loop, the memory of its largest step, which it needed anyway) instead of handing it back between steps.

glibc's two thresholds must change together: raising only one stops the other from adjusting itself and makes
things worse, so the trim threshold is set only where the mmap threshold was accepted. Elsewhere (macOS, musl,
Windows) this does nothing. `PocketDP3Policy.forward` calls :func:`keep_freed_memory` at the first training batch
on a CPU, unless `--policy.cpu_keep_freed_memory=false`; importing this module changes nothing.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import platform

logger = logging.getLogger(__name__)

MMAP_THRESHOLD = 1 << 30
"""Blocks up to 1 GiB come from the heap (and are kept there when freed); larger ones are still mapped."""
FALLBACK_MMAP_THRESHOLD = 32 << 20
"""glibc's documented upper bound of its self-adjusting threshold on 64-bit systems, tried where `MMAP_THRESHOLD` is
refused."""
TRIM_THRESHOLD = (1 << 31) - 1
"""Free memory at the top of the heap up to 2 GiB is kept: in effect, no trimming."""

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3


@functools.cache
def keep_freed_memory() -> bool:
    """Raises glibc's mmap and trim thresholds for this process, once; True where they are set.

    Logs one line saying what was set (or, at debug level, why nothing was). Idempotent: later calls return
    the first call's answer. Child processes forked after the call inherit the settings, as they inherit the heap.
    """
    libc_name, _ = platform.libc_ver()
    if platform.system() != "Linux" or libc_name != "glibc":
        logger.debug("PocketDP3: malloc left as it is (no glibc here: %s %s)", platform.system(), libc_name or "-")
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError) as exc:
        logger.debug("PocketDP3: malloc left as it is (mallopt not found: %s)", exc)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    for mmap_threshold in (MMAP_THRESHOLD, FALLBACK_MMAP_THRESHOLD):
        if mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1:
            break
    else:
        logger.warning("PocketDP3: glibc refused a fixed mmap threshold; malloc left as it is")
        return False
    if mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) != 1:
        logger.warning("PocketDP3: glibc refused the trim threshold; only the mmap threshold is set")
        return False
    logger.info(
        "PocketDP3 trains on the CPU: freed memory stays in this process for the next step (glibc mmap threshold "
        "%d MiB, no heap trimming) instead of being faulted back in; --policy.cpu_keep_freed_memory=false leaves "
        "malloc as it is",
        mmap_threshold >> 20,
    )
    return True
