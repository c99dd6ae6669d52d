"""Keep freed memory in the process: glibc's malloc tuned so that big temporaries are reused, not re-faulted.

By default glibc serves every allocation above its mmap threshold (128 KiB at first) with a fresh ``mmap``
and gives it back with ``munmap`` on free, and trims the heap's top above 128 KiB. A network's forward pass
allocates hundreds of temporaries of 0.1-3 MB (one per operator), so each one is mapped, touched page by page
(a minor page fault per 4 KiB, costly in a virtual machine) and unmapped again: the segmenter's forward pass
on a 4,650-point cloud took ~6,000 page faults. With the mmap threshold at 32 MiB (glibc's maximum on 64-bit)
and the heap kept up to 512 MiB above its top, freed blocks are reused: ~200 faults per forward pass and
20-35 % less time on the 2-core machine (docs/experiments/benchmarks.md). Memory that the process once used
stays with it (up to the trim threshold), which a robot PC with gigabytes to spare can afford.

``keep_freed_memory()`` sets this once per process (idempotent; a no-op where there is no glibc). The CLI
calls it at start; the Segmenter calls it when built, so a library user gets it too. ``MALLOC_*`` settings in
the environment are left as the user set them, and ``LAPCLIP_KEEP_FREED_MEMORY=0`` keeps glibc's defaults.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

# mallopt parameters (malloc.h).
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024  # glibc's largest allowed value on 64-bit
TRIM_THRESHOLD_BYTES = 512 * 1024 * 1024
TOP_PAD_BYTES = 16 * 1024 * 1024

_ENV_KEYS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")
_state: dict = {}


def keep_freed_memory() -> bool:
    """Tune glibc malloc as the module docstring says; True when it is tuned (now or before), False where it
    cannot be (no glibc, or the environment sets it)."""
    if "done" in _state:
        return _state["done"]
    ok = False
    if os.environ.get("LAPCLIP_KEEP_FREED_MEMORY", "1") != "0" and not any(key in os.environ for key in _ENV_KEYS):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            mallopt = None
        if mallopt is not None:
            mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
            ok = all(mallopt(param, value) == 1 for param, value in (
                (M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES), (M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
                (M_TOP_PAD, TOP_PAD_BYTES)))
    _state["done"] = ok
    return ok
