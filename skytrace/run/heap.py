"""Keep freed frame-sized buffers in the process instead of handing them back to the OS.

Every stage allocates full-frame temporaries (a 1280x720 grey frame is 0.9 MB, a float32
image 3.7 MB). glibc's malloc serves blocks that large with ``mmap`` and returns them on
``free``, or trims them off the heap top, so each new temporary costs fresh zeroed pages
from the kernel: a median of three 720p frames took 0.86 ms that way and 0.17 ms in
reused buffers. Raising the mmap and trim thresholds keeps the freed blocks for the next
frame's temporaries: `label` ran 75 frames/s before and 82 after on a 10 s 720p render
(best of 4, alternating runs).

Memory stays flat with clip length (each frame frees what it allocated, and the next
reuses it; ``benchmarks/label_throughput.py`` reports peak memory for 60 s and 300 s).
Elsewhere than glibc (macOS, musl) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
# Above any frame temporary at 4K (3840x2160 float32: 33 MB), below what would starve a
# long-running process of address space.
_MMAP_THRESHOLD_BYTES = 64 << 20
_TRIM_THRESHOLD_BYTES = 256 << 20


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """The C library (``find_library`` may run ``ldconfig``: looked up once)."""
    try:
        return ctypes.CDLL(ctypes.util.find_library("c"))
    except (OSError, TypeError):
        return None


@functools.cache
def reuse_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed blocks up to 64 MB; True where it took effect.
    Call once before frames stream (it is cached, so later calls cost nothing)."""
    mallopt = getattr(_libc(), "mallopt", None)
    if mallopt is None:
        return False  # not glibc: its allocator has its own policy
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES)
    )
    if not ok:
        log.debug("mallopt refused the thresholds; freed frame buffers go back to the OS")
    return ok


def release_freed_memory() -> bool:
    """Hand the freed memory malloc keeps (see :func:`reuse_freed_memory`) back to the OS
    now; True where glibc did. For a one-off release of what no frame will reuse, such as
    a clip's head once the experts that looked ahead have started (60 frames at 720p grey
    are 55 MB): kept, it stayed resident for the whole clip."""
    malloc_trim = getattr(_libc(), "malloc_trim", None)
    if malloc_trim is None:
        return False
    malloc_trim.argtypes = [ctypes.c_size_t]
    malloc_trim.restype = ctypes.c_int
    return bool(malloc_trim(0))
