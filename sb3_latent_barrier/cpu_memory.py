"""
Process-wide allocator setting for fast CPU updates.

An update at batch 32 x 50 allocates and frees dozens of image-sized tensors (40-200 MB each) per step. glibc
serves every block above its mmap threshold (32 MiB at most) with a fresh ``mmap`` and returns it to the kernel
on ``free``, so each such tensor comes back as zeroed pages that fault in one by one. At the reference size on a
2-core AMX CPU (``benchmarks/update_throughput.py --threads 2``) that was 374k minor page faults and 1.5 s of
kernel time per update, 37k and 0.7 s with :func:`retain_freed_memory`, which keeps the freed memory in the
process instead (``benchmarks/results/update_throughput_default_allocator.json`` and ``update_throughput.json``).
"""

from __future__ import annotations

import ctypes
import platform

# mallopt parameters of glibc's malloc.h.
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: The largest trim threshold mallopt takes (an int): the heap's top is returned to the kernel only above 2 GiB.
_TRIM_THRESHOLD = 2**31 - 1

_retained = False


def retain_freed_memory() -> bool:
    """
    Let glibc keep the memory the process frees, so that large tensors reuse resident pages.

    Sets ``mallopt(M_MMAP_MAX, 0)`` (large blocks come from the heap, not from one ``mmap`` each) and
    ``mallopt(M_TRIM_THRESHOLD, 2**31 - 1)`` (free memory at the heap's top stays mapped up to 2 GiB). Values
    computed are unchanged; the process's resident memory stays near its peak instead of falling back between
    updates, and glibc still falls back to ``mmap`` where the heap cannot grow. The setting is process-wide and
    applied once.

    :return: whether the setting is in force: ``False`` where the C library is not glibc (macOS, Windows, musl)
    """
    global _retained
    if _retained:
        return True
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    # mallopt returns 1 on success.
    _retained = libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
    return _retained
