"""What the soft side asks of the OS once it has started: a frozen, trimmed heap.

Everything built at start-up (modules, models, the configuration) lives as long as the
process: a full collection scanning it took 60-75 ms here, a stall the 1 kHz control loop's
records would wait behind. :func:`freeze_startup_heap` collects once, freezes what is left
(the collector never looks at it again) and gives the pages freed by start-up back to the
OS (glibc's ``malloc_trim``; about 1 MiB of RSS).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc

__all__ = ["freeze_startup_heap", "release_free_heap"]


def freeze_startup_heap() -> None:
    """Collect, freeze the survivors, release the freed heap (see the module docstring)."""
    gc.collect()
    gc.freeze()
    release_free_heap()


def release_free_heap() -> None:
    """Give the heap pages freed so far back to the OS (glibc's malloc_trim). A no-op where
    there is no glibc."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).malloc_trim(0)  # the process's own symbols: libc's on Linux
