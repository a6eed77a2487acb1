"""Memory settings for the duration of a reconstruction."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

try:  # numpy ≥ 2 (1.26 has it too); numpy.core is its deprecated alias there
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - older numpy
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]

__all__ = ["small_pages"]

_PAGES_LOCK = threading.Lock()
_PAGES_USERS = [0, True]  # reconstructions running, numpy's setting before the first


@contextlib.contextmanager
def small_pages() -> Iterator[None]:
    """numpy's transparent huge pages off while reconstructions run (restored after the last).

    numpy asks the kernel for 2 MB pages for every large array (``madvise``); each of
    our many short-lived arrays then faults in fresh huge pages, which made the numpy
    stages slower than with 4 KB pages (``docs/performance.md``, "What was made faster", row "memory"). The
    network's own memory is torch's and is unaffected.
    """
    setter = getattr(_multiarray, "_set_madvise_hugepage", None)
    if setter is None:  # pragma: no cover - other numpy builds
        yield
        return
    with _PAGES_LOCK:
        if _PAGES_USERS[0] == 0:
            _PAGES_USERS[1] = bool(setter(False))
        _PAGES_USERS[0] += 1
    try:
        yield
    finally:
        with _PAGES_LOCK:
            _PAGES_USERS[0] -= 1
            if _PAGES_USERS[0] == 0:
                setter(_PAGES_USERS[1])
