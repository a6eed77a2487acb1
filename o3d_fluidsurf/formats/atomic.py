"""Atomic writes: every file the package writes goes through a temporary name and a rename."""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path


# --------------------------------------------------------------------------- writing
@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it onto ``path`` on success.

    The temporary file ``.<stem>.tmpXXXXXXXX<suffix>`` lies in the same directory (so
    ``os.replace`` is atomic) and keeps the extension (so writers that pick the format
    by extension, like Open3D's, still do). If the block raises — also on
    KeyboardInterrupt — the temporary file is removed and an existing ``path`` is left
    untouched. The result gets the permissions of the file it replaces, or the usual
    ``0o666 & ~umask`` for a new file (``mkstemp`` alone would leave ``0o600``).

    Yields
    ------
    tmp : Path, an existing empty file the caller overwrites.
    """
    target = Path(path)
    parent = target.parent
    if not parent.is_dir():
        # Named here: mkstemp's own error would name the temporary file.
        raise FileNotFoundError(errno.ENOENT, "no such directory", os.fspath(parent))
    if target.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory", os.fspath(target))
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.stem}.tmp", suffix=target.suffix, dir=parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if not tmp.exists():
            raise OSError(f"the writer left no file at {tmp}")
        os.chmod(tmp, _mode_for(target))
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_atomic(path: str | os.PathLike[str], writer: Callable[[str], None]) -> Path:
    """Call ``writer(tmp_path)`` and move the result onto ``path`` atomically.

    Parameters
    ----------
    path : str or os.PathLike, final destination (its directory must exist).
    writer : callable taking the temporary path as a str; it must write the whole file
        there and raise on failure.

    Returns
    -------
    path : Path, the destination written.

    See :func:`atomic_output` for the guarantees on failure.
    """
    target = Path(path)
    with atomic_output(target) as tmp:
        writer(os.fspath(tmp))
    return target


def _mode_for(target: Path) -> int:
    try:
        return stat.S_IMODE(target.stat().st_mode)
    except OSError:
        # The umask can only be read by setting it; restore at once.
        mask = os.umask(0o022)
        os.umask(mask)
        return 0o666 & ~mask
