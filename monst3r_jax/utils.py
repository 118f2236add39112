"""Small process utilities shared by commands and benchmarks."""

from __future__ import annotations

import resource
import sys


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024 * 1024) if sys.platform == "darwin" else r / 1024


def aligned_empty(shape, dtype, align: int = 64):
    """Uninitialised C-contiguous array whose data pointer is ``align``-byte aligned.

    Why: XLA:CPU takes such a buffer without copying (``jax.device_put(a, may_alias=True)``), so the large
    pairwise arrays of the alignment live once in memory instead of twice (numpy + device copy)."""
    import numpy as np

    dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    buf = np.empty(n + align, np.uint8)
    off = (-buf.ctypes.data) % align
    return buf[off:off + n].view(dtype).reshape(shape)


def aligned(a, align: int = 64):
    """``a`` itself if it is C-contiguous and aligned, else an aligned copy."""
    import numpy as np

    a = np.asarray(a)
    if a.flags.c_contiguous and a.ctypes.data % align == 0:
        return a
    out = aligned_empty(a.shape, a.dtype, align)
    out[...] = a
    return out


def to_device_shared(a):
    """Host array -> jax array sharing its memory where the backend allows it (CPU, aligned, contiguous).
    The caller must not modify ``a`` afterwards (jax arrays are immutable)."""
    import jax

    return jax.device_put(aligned(a), may_alias=True)


def tune_malloc(mmap_threshold: int = 1 << 20) -> bool:
    """Fix glibc's mmap threshold (``mallopt(M_MMAP_THRESHOLD)``) for this process; True if applied.

    Why: by default glibc raises the threshold up to 32 MB each time a large block is freed, so the
    pipeline's many 1-30 MB temporaries (XLA:CPU buffers, per-chunk numpy arrays) then come from the heap
    arenas, where fragmentation keeps them resident after they are freed. A fixed 1 MB threshold gives each
    such block its own mapping, returned to the OS on free: the bench alignment's self-mask stage left 110 MB
    resident before, 48 MB with it, at no measurable cost in time (`python benchmarks/align_e2e.py`).
    Called by the CLI (process-wide setting); a library user may call it once at start-up. No-op where glibc
    is not available."""
    import ctypes

    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(-3, int(mmap_threshold)))  # -3 = M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False


def release_memory() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim``) between pipeline stages.

    Why: XLA's compiler and the stages' temporaries free their memory, but glibc keeps the pages in its
    arenas, so the process RSS only grows and each stage's peak stacks on the previous ones (~300 MB held
    after one LM compile in the bench alignment, `python benchmarks/align_e2e.py`). No-op where glibc is not
    available."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
