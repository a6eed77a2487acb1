"""Timed scopes: ``with scope("name"):`` adds its seconds to the active :class:`Profile`.

Like splashsurf's ``profile!`` scopes: code names its parts once, and whoever wants the
seconds activates a profile around the call (:func:`profiling`) instead of threading a
``timings=`` dict through every function. Without an active profile a scope costs one
context-variable lookup. Profiles are per thread (and per asyncio task).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from contextvars import ContextVar

__all__ = ["Profile", "profiling", "scope", "add_seconds"]


class Profile:
    """Seconds per scope name, summed over every time the scope ran."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def scope(self, name: str) -> Iterator[None]:
        """Time the block under ``name`` in this profile (whether or not it is the active one)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


_ACTIVE: ContextVar[Profile | None] = ContextVar("o3d_fluidsurf_profile", default=None)


@contextlib.contextmanager
def profiling(profile: Profile | None = None) -> Iterator[Profile]:
    """Make ``profile`` (a new one by default) the active profile inside the block."""
    prof = Profile() if profile is None else profile
    token = _ACTIVE.set(prof)
    try:
        yield prof
    finally:
        _ACTIVE.reset(token)


@contextlib.contextmanager
def scope(name: str) -> Iterator[None]:
    """Time the block under ``name`` in the active profile, if there is one."""
    prof = _ACTIVE.get()
    if prof is None:
        yield
        return
    with prof.scope(name):
        yield


def add_seconds(name: str, seconds: float) -> None:
    """Add ``seconds`` under ``name`` to the active profile, if there is one (for passes timed by hand)."""
    prof = _ACTIVE.get()
    if prof is not None:
        prof.seconds[name] = prof.seconds.get(name, 0.0) + seconds
