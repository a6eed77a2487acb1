"""One writer per output folder: an ``flock`` on ``FOLDER/.o3d-fluidsurf.lock`` held for a run.

The kernel releases the lock when its process dies, however it dies (``kill -9``
included), so a lock is never stale. The holder writes its PID into the file, for the
message another run gives, and removes the file before it lets go; a process that
locked a file just removed notices (its inode is no longer the path's) and tries again,
so the removal cannot let two runs in.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from o3d_fluidsurf.errors import OutputBusyError

__all__ = ["LOCK_NAME", "output_lock"]

#: The lock file in each output folder.
LOCK_NAME = ".o3d-fluidsurf.lock"


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", errors="replace").strip()
    except OSError:
        return "?"
    return text if text.isdigit() else "?"


@contextlib.contextmanager
def output_lock(folders: Iterable[str | os.PathLike[str]], what: str = "run") -> Iterator[list[Path]]:
    """Hold the lock of every folder in ``folders`` (each once) for the block.

    Yields the lock files. Raises :class:`OutputBusyError` at once — no waiting — when
    another live process holds one of them, naming the folder and that process's PID;
    the locks taken so far are released.
    """
    import fcntl  # POSIX only, like the rest of the command line's guarantees

    held: list[tuple[int, Path]] = []
    try:
        for folder in sorted({Path(os.path.abspath(f)) for f in folders}):
            path = folder / LOCK_NAME
            held.append((_acquire(path, folder, what, fcntl), path))
        yield [p for _, p in held]
    finally:
        for fd, path in reversed(held):
            with contextlib.suppress(OSError):
                path.unlink()  # before the release: whoever locks next makes a new file
            with contextlib.suppress(OSError):
                os.close(fd)  # closing the last descriptor releases the flock


def _acquire(path: Path, folder: Path, what: str, fcntl: Any) -> int:
    """The descriptor of ``path``, flocked, its inode still the path's, our PID written."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise OutputBusyError(
                f"another o3d-fluidsurf {what} (pid {holder}) is writing into {folder}; wait for it to finish "
                "or write elsewhere"
            ) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
            return fd
        os.close(fd)  # the holder removed it as we locked it: lock the new one
