"""Atomic, verified writes: every file the package writes goes through a temporary name,
a check of what the writer produced, ``fsync`` and a rename.

Writers that go through C++ libraries (OpenVDB, Open3D) do not report a short write: on
a full disk they leave a truncated file and return success. So nothing is published on
the writer's word. The temporary is synced (``fsync`` reports delayed write errors) and
checked by a verifier of its format (:mod:`o3d_fluidsurf.formats.checks`), and only a
complete file is renamed onto its target. Every failure to write — no space, quota, an
I/O error, a read-only folder, a file the check refuses — is one :class:`OutputError`
naming the final path, and leaves no temporary behind.

Temporary names carry the writing process's PID (``.NAME.tmp<pid>-<random>.EXT``), so a
later run can tell the temporaries of a dead process (removed, see
:func:`o3d_fluidsurf.formats.checks.stale_temp_files`) from those of a live one (left alone).
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import shutil
import stat
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from o3d_fluidsurf.errors import OutputError

__all__ = ["Verifier", "atomic_output", "output_error", "temp_path", "write_atomic"]

#: Checks a written temporary: None if it is complete, else why not (one line).
Verifier = Callable[[Path], "str | None"]

#: errno values that mean the storage is full (a file-size limit counts: the file cannot grow).
NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
#: errno values that mean the folder cannot be written at all.
READ_ONLY_ERRNOS = frozenset({errno.EACCES, errno.EPERM, errno.EROFS})

# Temporaries of this process that an outer atomic_output is staging, → their final
# path: a writer handed one of them (write_frame stages the VDB and the mesh together)
# writes and verifies it in place, and the outer stage renames it.
_STAGED: dict[str, Path] = {}
_STAGED_LOCK = threading.Lock()


def temp_path(target: Path) -> Path:
    """A new, empty temporary file next to ``target``: ``.STEM.tmp<pid>-<8 hex>SUFFIX``."""
    while True:
        tmp = target.parent / f".{target.stem}.tmp{os.getpid()}-{secrets.token_hex(4)}{target.suffix}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:  # pragma: no cover - 2^32 names
            continue
        os.close(fd)
        return tmp


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{max(n, 1) / 1e3:.0f} kB"


def _free_bytes(folder: Path) -> int | None:
    try:
        return int(shutil.disk_usage(folder).free)
    except OSError:
        return None


def output_error(target: Path, exc: BaseException | None = None, *, reason: str | None = None,
                 expected_bytes: int | None = None) -> OutputError:  # fmt: skip
    """The one :class:`OutputError` for a failed write of ``target``: from the OSError the
    writer raised, or from why the written file was refused (``reason``)."""
    code = getattr(exc, "errno", None)
    need = f" (needed ~{_mb(expected_bytes)})" if expected_bytes else ""
    if code in NO_SPACE_ERRNOS:
        what = "file size limit reached" if code == errno.EFBIG else "no space left"
        return OutputError(f"{what} writing {target}{need}", code)
    if code in READ_ONLY_ERRNOS:
        return OutputError(f"cannot write {target}: the folder {target.parent} is not writable", code)
    if code == errno.EIO:
        return OutputError(f"I/O error writing {target}", code)
    detail = reason if reason is not None else (getattr(exc, "strerror", None) or str(exc) or type(exc).__name__)
    free = _free_bytes(target.parent)
    # a writer hit a full disk without an errno (a C++ writer's short file, numpy's
    # "N requested and M written"): the disk is (nearly) full
    if code is None and free is not None and free < max(1 << 20, expected_bytes or 0):
        return OutputError(f"no space left writing {target}{need} ({detail})", errno.ENOSPC)
    if reason is not None:
        return OutputError(f"writing {target} failed: the written file is incomplete ({reason})")
    return OutputError(f"writing {target} failed: {detail}", code)


def _sync(tmp: Path) -> None:
    """fsync ``tmp``: delayed write errors (NFS, quota, EIO) surface here, before the rename."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(
    path: str | os.PathLike[str], *, verify: Verifier | None = None, expected_bytes: int | None = None
) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; verify it and move it onto ``path`` on success.

    The temporary (:func:`temp_path`) lies in the same directory (so ``os.replace`` is
    atomic) and keeps the extension (writers that pick the format by extension, like
    Open3D's, still do). After the block: the file must exist, ``fsync`` must succeed and
    ``verify(tmp)`` (if given) must return None; then it replaces ``path``, with the
    permissions of the file it replaces or the usual ``0o666 & ~umask`` for a new one.

    If the block raises — also on KeyboardInterrupt or a signal turned into an
    exception — or a check fails, the temporary is removed and an existing ``path`` is
    left untouched. An ``OSError`` of the writer and a refused file become one
    :class:`OutputError` naming ``path`` (``expected_bytes``, if known, is quoted as what
    was needed).

    A ``path`` that is itself a temporary staged by an enclosing ``atomic_output`` of this
    process is written in place: it is verified here and renamed by the enclosing stage.

    Yields
    ------
    tmp : Path, an existing empty file the caller overwrites.
    """
    target = Path(path)
    with _STAGED_LOCK:
        final = _STAGED.get(os.path.abspath(target))
    if final is not None:
        try:
            yield target
        except OSError as exc:
            if isinstance(exc, OutputError):
                raise
            raise output_error(final, exc, expected_bytes=expected_bytes) from exc
        _check(target, final, verify, expected_bytes)
        return
    parent = target.parent
    if not parent.is_dir():
        # Named here: the temporary's own error would name the temporary file.
        raise FileNotFoundError(errno.ENOENT, "no such directory", os.fspath(parent))
    if target.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory", os.fspath(target))
    try:
        tmp = temp_path(target)
    except OSError as exc:
        raise output_error(target, exc, expected_bytes=expected_bytes) from exc
    key = os.path.abspath(tmp)
    with _STAGED_LOCK:
        _STAGED[key] = target
    try:
        yield tmp
        _check(tmp, target, verify, expected_bytes)
        os.chmod(tmp, _mode_for(target))
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise output_error(target, exc, expected_bytes=expected_bytes) from exc
        raise
    finally:
        with _STAGED_LOCK:
            _STAGED.pop(key, None)


def _check(tmp: Path, target: Path, verify: Verifier | None, expected_bytes: int | None) -> None:
    """The file exists, syncs and passes ``verify``; else an OutputError naming ``target``."""
    if not tmp.exists():
        raise OutputError(f"writing {target} failed: the writer left no file")
    try:
        _sync(tmp)
    except OSError as exc:
        raise output_error(target, exc, expected_bytes=expected_bytes) from exc
    reason = verify(tmp) if verify is not None else None
    if reason is not None:
        raise output_error(target, reason=reason, expected_bytes=expected_bytes)


def write_atomic(
    path: str | os.PathLike[str],
    writer: Callable[[str], None],
    *,
    verify: Verifier | None = None,
    expected_bytes: int | None = None,
) -> Path:
    """Call ``writer(tmp_path)`` and move the result onto ``path`` atomically, verified.

    Parameters
    ----------
    path : str or os.PathLike, final destination (its directory must exist).
    writer : callable taking the temporary path as a str; it must write the whole file
        there and raise on failure.
    verify, expected_bytes : as in :func:`atomic_output`.

    Returns
    -------
    path : Path, the destination written.
    """
    target = Path(path)
    with atomic_output(target, verify=verify, expected_bytes=expected_bytes) as tmp:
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
