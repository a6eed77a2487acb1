"""Particle files in, mesh files out — with atomic writes.

Readers (by extension, case-insensitive):

``.ply``
    Open3D's point-cloud reader (the vertices of any PLY, meshes included).
``.xyz``
    Text (``x y z`` per line, further columns ignored, ``#`` comments and blank lines
    allowed) or splashsurf's binary dump of little-endian float32 triples. Which one is
    decided from the bytes, not the name (see :func:`_xyz_is_text`).
``.npy`` / ``.npz``
    An ``(N, 3)`` array; in an ``.npz`` the key ``positions``, else ``points``, else
    the only array in the archive.
``.vtk`` / ``.vtu``
    The points of the dataset, through meshio's legacy-VTK and VTU readers.
``.bgeo`` / ``.bgeo.gz``
    Houdini's classic binary geometry, version 5 (as written by Partio, SPlisHSPlasH
    and splashsurf), gzipped or not. Our own reader, see :func:`_read_bgeo`.

Every reader returns validated ``(N, 3) float64`` positions or raises
:class:`~o3d_fluidsurf.errors.ParticleFileError` naming the path and the problem.
"""

from __future__ import annotations

import contextlib
import errno
import gzip
import os
import stat
import struct
import sys
import tempfile
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from .errors import FluidSurfError, InputError, InputTypeError, MeshError, ParticleFileError
from .particles import as_positions

__all__ = [
    "PARTICLE_EXTENSIONS",
    "MESH_EXTENSIONS",
    "read_particles",
    "particle_extension",
    "atomic_output",
    "write_atomic",
    "write_mesh",
]

#: Extensions :func:`read_particles` understands (lower case, with the dot).
PARTICLE_EXTENSIONS = (".ply", ".xyz", ".npy", ".npz", ".vtk", ".vtu", ".bgeo", ".bgeo.gz")

#: Extensions :func:`write_mesh` writes (Open3D's triangle-mesh writers).
MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".off", ".gltf", ".glb")

# How much of an .xyz file is inspected to tell text from binary.
_XYZ_SNIFF_BYTES = 4096


# --------------------------------------------------------------------------- reading
def read_particles(path: str | os.PathLike[str]) -> np.ndarray:
    """Read particle positions from a file, choosing the reader by extension.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.ply``, ``.xyz`` (text or binary float32), ``.npy``, ``.npz``, ``.vtk``,
        ``.vtu``, ``.bgeo`` or ``.bgeo.gz`` file.

    Returns
    -------
    positions : (N, 3) float64, C-contiguous, finite, N ≥ 1.

    Raises
    ------
    ParticleFileError
        Unknown extension, missing or unreadable file, corrupt content, wrong shape,
        no particles or non-finite positions. The message starts with the path.
    InputTypeError
        ``path`` is not a str or os.PathLike.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise InputTypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    ext = particle_extension(p)
    if ext is None:
        raise ParticleFileError(
            f"{p}: unknown particle file extension {p.suffix or '(none)'!r}; "
            f"supported: {', '.join(PARTICLE_EXTENSIONS)}"
        )
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ParticleFileError(f"{p}: no such file") from None
    except OSError as exc:
        raise ParticleFileError(f"{p}: cannot access file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ParticleFileError(f"{p}: not a regular file")
    if st.st_size == 0:
        raise ParticleFileError(f"{p}: the file is empty")

    reader = _READERS[ext]
    try:
        raw = reader(p)
    except OSError as exc:  # permissions, I/O errors, a file removed meanwhile
        raise ParticleFileError(f"{p}: cannot read file ({exc.strerror or exc})") from None
    try:
        return as_positions(raw, name=str(p))
    except FluidSurfError as exc:
        raise ParticleFileError(str(exc)) from None


def particle_extension(path: str | os.PathLike[str]) -> str | None:
    """The supported extension of ``path`` (lower case, ``.bgeo.gz`` as one), or None."""
    name = Path(path).name.lower()
    for ext in sorted(PARTICLE_EXTENSIONS, key=len, reverse=True):
        if name.endswith(ext) and len(name) > len(ext):
            return ext
    return None


def _read_ply(path: Path) -> np.ndarray:
    _check_ply_header(path)
    import open3d as o3d

    # RPly reports truncated or corrupt bodies only on the C stderr and still returns
    # a full-size (zero-padded) cloud, so its diagnostics decide success here.
    with _capture_c_stderr() as captured, o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(
            os.fspath(path), format="ply", remove_nan_points=False, remove_infinite_points=False
        )
    diagnostics = [line for line in captured.text.splitlines() if line.strip()]
    rply = [line for line in diagnostics if line.startswith("RPly")]
    others = [line for line in diagnostics if not line.startswith("RPly")]
    if others:  # not ours to swallow (another thread's output, say)
        sys.stderr.write("\n".join(others) + "\n")
    if rply:
        raise ParticleFileError(f"{path}: corrupt or truncated PLY file ({rply[0].removeprefix('RPly: ')})")
    pts = np.asarray(cloud.points)
    if pts.shape[0] == 0:
        raise ParticleFileError(f"{path}: the PLY file holds no points")
    return pts


def _check_ply_header(path: Path) -> None:
    """Reject non-PLY files and vertex-less PLYs before Open3D sees them.

    Open3D answers both with an empty cloud and a line on the C stderr; checking
    ourselves gives the reason in the message.
    """
    with open(path, "rb") as fh:
        head = fh.read(65536)
    if not head.startswith(b"ply"):
        raise ParticleFileError(f"{path}: not a PLY file (no 'ply' magic number)")
    end = head.find(b"end_header")
    if end < 0:
        raise ParticleFileError(f"{path}: corrupt PLY header (no 'end_header' in the first 64 KiB)")
    n_vertex = None
    props: list[str] = []
    in_vertex = False
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if not words:
            continue
        if words[0] == "element":
            in_vertex = len(words) == 3 and words[1] == "vertex"
            if in_vertex:
                try:
                    n_vertex = int(words[2])
                except ValueError:
                    raise ParticleFileError(f"{path}: corrupt PLY header ({line.strip()!r})") from None
        elif words[0] == "property" and in_vertex:
            props.append(words[-1])
    if n_vertex is None:
        raise ParticleFileError(f"{path}: the PLY file has no 'vertex' element")
    if n_vertex <= 0:
        raise ParticleFileError(f"{path}: the PLY file holds no points (element vertex {n_vertex})")
    missing = [c for c in ("x", "y", "z") if c not in props]
    if missing:
        raise ParticleFileError(f"{path}: the PLY vertices lack the coordinate(s) {'/'.join(missing)}")


class _Captured:
    text = ""


@contextlib.contextmanager
def _capture_c_stderr() -> Iterator[_Captured]:
    """Redirect file descriptor 2 (what C libraries print to) into a buffer."""
    out = _Captured()
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, AttributeError, ValueError):  # no real fd 2 (embedded interpreters)
        yield out
        return
    with tempfile.TemporaryFile() as buf:
        os.dup2(buf.fileno(), 2)
        try:
            yield out
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            buf.seek(0)
            out.text = buf.read().decode("utf-8", errors="replace")


def _read_xyz(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if _looks_like_text(data):
        return _parse_xyz_text(path, data)
    if len(data) % 12:
        raise ParticleFileError(
            f"{path}: neither a text .xyz file nor binary float32 x y z triples "
            f"(binary bytes, but {len(data)} is not a multiple of 12)"
        )
    # splashsurf writes native-endian f32; every platform it targets is little-endian.
    return np.frombuffer(data, dtype="<f4").reshape(-1, 3).astype(np.float64)


def _looks_like_text(data: bytes) -> bool:
    """Whether the start of ``.xyz`` bytes is text rather than binary float32 triples.

    Binary float32 triples practically always contain a NUL or another control byte,
    or a byte sequence that is not UTF-8, within the first few particles (1.0f is
    ``00 00 80 3f``); text consists of printable characters and whitespace. Twelve
    bytes of text such as ``b"1.0 2.0 3.0\\n"`` therefore read as text, not as one
    binary particle.
    """
    head = data[:_XYZ_SNIFF_BYTES]
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:
        # A multi-byte character cut at the sniff boundary is still text.
        if len(data) <= _XYZ_SNIFF_BYTES or exc.start < len(head) - 3:
            return False
        text = head[: exc.start].decode("utf-8")
    return all(ch.isprintable() or ch in "\t\n\r\f\v" for ch in text)


def _parse_xyz_text(path: Path, data: bytes) -> np.ndarray:
    import io as _io

    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParticleFileError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": reported below instead
            arr = np.loadtxt(_io.StringIO(text), dtype=np.float64, comments="#", usecols=(0, 1, 2), ndmin=2)
    except ValueError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else "malformed"
        raise ParticleFileError(f"{path}: not a text .xyz file of 'x y z' lines ({msg})") from None
    if arr.shape[0] == 0:
        raise ParticleFileError(f"{path}: the .xyz file holds no particles")
    return arr


def _read_npy(path: Path) -> np.ndarray:
    try:
        obj = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ParticleFileError(f"{path}: not a readable .npy array ({_first_line(exc)})") from None
    if isinstance(obj, np.lib.npyio.NpzFile):
        obj.close()
        raise ParticleFileError(f"{path}: holds an .npz archive, not an .npy array; rename it to .npz")
    return obj


def _read_npz(path: Path) -> np.ndarray:
    try:
        archive = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ParticleFileError(f"{path}: not a readable .npz archive ({_first_line(exc)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ParticleFileError(f"{path}: holds a single .npy array, not an .npz archive; rename it to .npy")
    with archive:
        keys = list(archive.files)
        if "positions" in keys:
            key = "positions"
        elif "points" in keys:
            key = "points"
        elif len(keys) == 1:
            key = keys[0]
        else:
            shown = ", ".join(repr(k) for k in keys) or "none"
            raise ParticleFileError(
                f"{path}: no 'positions' or 'points' array in the .npz archive and not exactly one array "
                f"to fall back on (arrays: {shown})"
            )
        try:
            return archive[key]
        except (ValueError, EOFError, zlib.error, zipfile.BadZipFile, OSError) as exc:
            raise ParticleFileError(
                f"{path}: array {key!r} of the .npz archive is unreadable ({_first_line(exc)})"
            ) from None


def _read_meshio(path: Path, kind: str) -> np.ndarray:
    # The format modules directly: meshio.read() prints and calls sys.exit(1) on
    # files it cannot parse.
    if kind == "vtk":
        from meshio import vtk as reader_module
    else:
        from meshio import vtu as reader_module
    try:
        mesh = reader_module.read(os.fspath(path))
    except (MemoryError, OSError):
        raise
    except Exception as exc:  # meshio raises ReadError, XML ParseError, ValueError, IndexError, ...
        raise ParticleFileError(
            f"{path}: not a readable .{kind} file ({type(exc).__name__}: {_first_line(exc) or 'corrupt or truncated'})"
        ) from None
    pts = np.asarray(mesh.points)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise ParticleFileError(f"{path}: the .{kind} dataset holds no points")
    return pts


# Houdini attribute types of the classic format → words per element of the stored data.
_BGEO_FLOAT, _BGEO_INT, _BGEO_STRING, _BGEO_INDEX, _BGEO_VECTOR = 0, 1, 2, 4, 5


def _read_bgeo(path: Path) -> np.ndarray:
    """Classic Houdini BGEO, version 5: header, point-attribute definitions, points.

    Layout (all big-endian): ``b"Bgeo"``, ``b"V"``, int32 version, then eight int32
    counts (points, primitives, point groups, primitive groups, point / vertex /
    primitive / detail attributes). Each point attribute definition is a uint16 name
    length, the name, uint16 size, int32 type and its default value (``size`` words;
    for indexed strings an int32 count and that many uint16-length strings). Each point
    then stores ``P`` as four float32 (x, y, z, w) followed by its attributes, one
    32-bit word per element. Only the points are read: primitives, groups and detail
    attributes come after them.

    The fourth component of P is Houdini's spline weight ``Pw`` (1 for particles), not
    a homogeneous divisor, so positions are the first three components as stored.
    """
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as exc:
            raise ParticleFileError(f"{path}: corrupt gzip stream ({_first_line(exc)})") from None
    if raw[:4] == b"\x7fNSJ":
        raise ParticleFileError(
            f"{path}: Houdini's newer binary-JSON .bgeo is not supported; save it as classic BGEO V5 "
            "(Partio/SPlisHSPlasH format) or export .ply/.vtk"
        )
    if raw[:5] != b"BgeoV":
        raise ParticleFileError(f"{path}: not a BGEO file (no 'BgeoV' magic number)")
    if len(raw) < 41:
        raise ParticleFileError(f"{path}: truncated BGEO header ({len(raw)} bytes)")
    version, n_points, _n_prims, _pg, _rg, n_point_attr, _va, _ra, _da = struct.unpack_from(">9i", raw, 5)
    if version != 5:
        raise ParticleFileError(f"{path}: BGEO version {version} is not supported (only version 5)")
    if n_points < 0 or n_point_attr < 0:
        raise ParticleFileError(f"{path}: corrupt BGEO header (negative counts)")
    if n_points == 0:
        raise ParticleFileError(f"{path}: the BGEO file holds no points")

    offset = 41
    words = 4  # P = (x, y, z, w)
    try:
        for _ in range(n_point_attr):
            (name_len,) = struct.unpack_from(">H", raw, offset)
            offset += 2 + name_len
            size, kind = struct.unpack_from(">Hi", raw, offset)
            offset += 6
            if kind in (_BGEO_FLOAT, _BGEO_INT, _BGEO_VECTOR):
                offset += 4 * size
            elif kind == _BGEO_INDEX:
                (n_strings,) = struct.unpack_from(">i", raw, offset)
                offset += 4
                for _ in range(n_strings):
                    (slen,) = struct.unpack_from(">H", raw, offset)
                    offset += 2 + slen
            else:
                name = raw[offset - 6 - name_len : offset - 6].decode("utf-8", errors="replace")
                raise ParticleFileError(f"{path}: BGEO point attribute {name!r} has unsupported type {kind}")
            words += size
    except struct.error:
        raise ParticleFileError(f"{path}: truncated BGEO attribute definitions") from None
    need = offset + 4 * words * n_points
    if need > len(raw):
        raise ParticleFileError(
            f"{path}: truncated BGEO file ({len(raw):,} bytes, {need:,} needed for {n_points:,} points)"
        )
    table = np.frombuffer(raw, dtype=">f4", count=words * n_points, offset=offset).reshape(n_points, words)
    return table[:, :3].astype(np.float64)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


_READERS: dict[str, Callable[[Path], Any]] = {
    ".ply": _read_ply,
    ".xyz": _read_xyz,
    ".npy": _read_npy,
    ".npz": _read_npz,
    ".vtk": lambda p: _read_meshio(p, "vtk"),
    ".vtu": lambda p: _read_meshio(p, "vtu"),
    ".bgeo": _read_bgeo,
    ".bgeo.gz": _read_bgeo,
}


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


def write_mesh(mesh: Any, path: str | os.PathLike[str], *, write_ascii: bool = False) -> Path:
    """Write a triangle mesh with Open3D, atomically.

    Parameters
    ----------
    mesh : open3d.geometry.TriangleMesh (or open3d.t.geometry.TriangleMesh)
        Vertices ``(V, 3) float64``, triangles ``(T, 3) int32``.
    path : str or os.PathLike, ending in one of :data:`MESH_EXTENSIONS`.
    write_ascii : bool, text instead of binary where the format has both (PLY, STL).

    Returns
    -------
    path : Path, the file written.

    Raises
    ------
    InputError
        Unsupported extension.
    InputTypeError
        ``mesh`` is not an Open3D triangle mesh.
    MeshError
        Open3D refused to write the mesh (for example an empty mesh as PLY).
    OSError
        The directory does not exist or is not writable.
    """
    import open3d as o3d

    target = Path(path)
    ext = target.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(
            f"{target}: unsupported mesh extension {target.suffix or '(none)'!r}; "
            f"supported: {', '.join(MESH_EXTENSIONS)}"
        )
    if isinstance(mesh, o3d.t.geometry.TriangleMesh):
        mesh = mesh.to_legacy()
    if not isinstance(mesh, o3d.geometry.TriangleMesh):
        raise InputTypeError(f"mesh must be an open3d TriangleMesh, got {type(mesh).__name__}")
    if ext == ".stl" and not mesh.has_triangle_normals():
        mesh = o3d.geometry.TriangleMesh(mesh)  # Open3D's STL writer needs face normals; leave the caller's mesh alone
        mesh.compute_triangle_normals()

    def _write(tmp: str) -> None:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            ok = o3d.io.write_triangle_mesh(tmp, mesh, write_ascii=write_ascii)
        if not ok:
            raise MeshError(
                f"{target}: Open3D could not write the mesh ({len(mesh.vertices)} vertices, "
                f"{len(mesh.triangles)} triangles) as {ext}"
            )

    return write_atomic(target, _write)
