"""Particle files in: PLY, XYZ, NPY/NPZ, VTK/VTU, JSON, BGEO, by extension."""

from __future__ import annotations

import contextlib
import os
import re
import stat
import sys
import tempfile
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import FluidSurfError, InputError, InputTypeError, ParticleFileError, first_line
from o3d_fluidsurf.formats.bgeo import read_bgeo, read_bgeo_data
from o3d_fluidsurf.formats.extensions import PARTICLE_EXTENSIONS  # what read_particles understands
from o3d_fluidsurf.structures.particles import ParticleData, as_positions, check_xyz_array, normalise_attribute

# How much of an .xyz file is inspected to tell text from binary.
_XYZ_SNIFF_BYTES = 4096


# --------------------------------------------------------------------------- reading
def read_particles(path: str | os.PathLike[str], *, finite: bool = True) -> np.ndarray:
    """Read particle positions from a file, choosing the reader by extension.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.ply``, ``.xyz`` (text or binary float32), ``.npy``, ``.npz``, ``.vtk``,
        ``.vtu``, ``.json`` (``[[x, y, z], …]``, splashsurf's JSON), ``.bgeo`` or
        ``.bgeo.gz`` file.
    finite : bool, refuse non-finite positions (default). False keeps them, for a
        reconstruction with a particle domain (``ReconstructionParams.particle_aabb``),
        which drops them.

    Returns
    -------
    positions : (N, 3) float64, C-contiguous, finite (unless ``finite=False``), N ≥ 1.

    Raises
    ------
    ParticleFileError
        Unknown extension, missing or unreadable file, corrupt content, wrong shape,
        no particles or non-finite positions. The message starts with the path.
    InputTypeError
        ``path`` is not a str or os.PathLike.
    """
    p, ext = _check_particle_path(path)
    try:
        raw = _READERS[ext](p)
    except OSError as exc:  # permissions, I/O errors, a file removed meanwhile
        raise ParticleFileError(f"{p}: cannot read file ({exc.strerror or exc})") from None
    if not finite:
        return _checked_array(p, raw)
    return _checked_positions(p, raw)


def _checked_array(p: Path, raw: Any) -> np.ndarray:
    """``raw`` as ``(N ≥ 1, 3) float64`` (non-finite values kept)."""
    arr = np.asarray(raw)
    check_xyz_array(arr, str(p), errors=(ParticleFileError, ParticleFileError))
    return np.array(arr, dtype=np.float64, order="C")


def _check_particle_path(path: Any) -> tuple[Path, str]:
    """``(path, extension)`` of an existing, non-empty regular file with a known extension."""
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
    return p, ext


def _checked_positions(p: Path, raw: Any) -> np.ndarray:
    try:
        return as_positions(raw, name=str(p))
    except FluidSurfError as exc:
        raise ParticleFileError(str(exc)) from None


def read_particle_data(
    path: str | os.PathLike[str], attributes: Sequence[str] | None = None, *, aabb: Any = None
) -> ParticleData:
    """Read particle positions and per-particle attributes from a file.

    Parameters
    ----------
    path : str or os.PathLike, any extension :func:`read_particles` reads.
    attributes : sequence of str or None
        The attributes to keep (names or aliases, see
        :func:`o3d_fluidsurf.structures.particles.resolve_attribute`); None keeps every attribute
        the file has. Where they come from:

        - BGEO: the point attributes (float, int, vector; indexed strings as str).
        - VTK / VTU: the point data.
        - PLY: the vertex properties other than ``x y z`` (Open3D's tensor reader:
          ``nx ny nz`` → ``normals``, ``red green blue`` → ``colors``, and columns
          ``name_0 … name_{k-1}`` — how Open3D and :func:`write_mesh` store a
          k-vector — regrouped into one ``(N, k)`` attribute ``name``).
        - NPZ: every further array whose first dimension is N (1-D or 2-D).
        - NPY, XYZ, JSON: none (the format has no named attributes).

    aabb : ``(lower (x, y, z), upper (x, y, z))`` or None, world units
        Keep only the particles inside this box (and finite), with their attributes;
        how many were dropped is the result's ``dropped``. Used with a particle domain
        (``ReconstructionParams.particle_aabb``).

    Returns
    -------
    ParticleData, positions ``(N, 3) float64`` and the attributes (file names kept).

    Raises
    ------
    ParticleFileError
        Everything :func:`read_particles` raises; an attribute whose length is not N;
        a requested attribute the file lacks (the message lists the ones it has).
    InputTypeError
        ``path`` is not a path, ``attributes`` not a sequence of str.
    """
    if isinstance(attributes, str) or (
        attributes is not None
        and (not isinstance(attributes, Sequence) or not all(isinstance(a, str) for a in attributes))
    ):
        raise InputTypeError(f"attributes must be None or a sequence of str (e.g. ['velocity']), got {attributes!r}")
    p, ext = _check_particle_path(path)
    try:
        raw, raw_attrs = _DATA_READERS[ext](p)
    except OSError as exc:
        raise ParticleFileError(f"{p}: cannot read file ({exc.strerror or exc})") from None
    dropped = 0
    if aabb is not None:
        from o3d_fluidsurf.params import check_aabb

        lo, hi = check_aabb(*aabb, name="particle_aabb")
        arr = _checked_array(p, raw)
        with np.errstate(invalid="ignore"):
            inside = ((arr >= np.asarray(lo)) & (arr <= np.asarray(hi))).all(axis=1)
        if not inside.any():
            raise ParticleFileError(f"{p}: particle_aabb {lo} – {hi} leaves no particle of {arr.shape[0]:,}")
        dropped = int((~inside).sum())
        if dropped:
            raw = arr[inside]
            raw_attrs = {
                k: (np.asarray(v)[inside] if np.ndim(v) >= 1 and np.shape(v)[0] == arr.shape[0] else v)
                for k, v in raw_attrs.items()
            }
    positions = _checked_positions(p, raw)
    n = positions.shape[0]
    if attributes is not None:
        from o3d_fluidsurf.structures.particles import resolve_attribute

        try:
            keep = list(dict.fromkeys(resolve_attribute(a, raw_attrs, where=str(p)) for a in attributes))
        except InputError as exc:
            raise ParticleFileError(str(exc)) from None
        raw_attrs = {k: raw_attrs[k] for k in keep}
    attrs = {k: normalise_attribute(v, n, f"{p}: attribute {k!r}", ParticleFileError) for k, v in raw_attrs.items()}
    # Everything is validated and owned here: skip __post_init__'s second pass and copies.
    positions.setflags(write=False)
    data = object.__new__(ParticleData)
    object.__setattr__(data, "positions", positions)
    object.__setattr__(data, "attributes", MappingProxyType(attrs))
    object.__setattr__(data, "source", p)
    object.__setattr__(data, "dropped", dropped)
    return data


def particle_extension(path: str | os.PathLike[str]) -> str | None:
    """The supported extension of ``path`` (lower case, ``.bgeo.gz`` as one), or None."""
    name = Path(path).name.lower()
    for ext in sorted(PARTICLE_EXTENSIONS, key=len, reverse=True):
        if name.endswith(ext) and len(name) > len(ext):
            return ext
    return None


def _read_ply(path: Path) -> np.ndarray:
    _ply_vertex_properties(path)
    import open3d as o3d

    # RPly reports truncated or corrupt bodies only on the C stderr and still returns
    # a full-size (zero-padded) cloud, so its diagnostics decide success here.
    with _capture_c_stderr() as captured, o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(
            os.fspath(path),  # type: ignore[arg-type]  # Open3D takes str too
            format="ply",
            remove_nan_points=False,
            remove_infinite_points=False,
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


def _ply_vertex_properties(path: Path) -> list[str]:
    """The vertex property names of a PLY file, in header order.

    Rejects non-PLY files and vertex-less PLYs before Open3D sees them: Open3D answers
    both with an empty cloud and a line on the C stderr; checking ourselves gives the
    reason in the message.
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
    return props


# A PLY column ``name_<i>``: one component of a vector attribute ``name``.
_COMPONENT = re.compile(r"^(.+)_(\d+)$")


def _read_ply_data(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Positions (the legacy reader, with its checks) and the other vertex properties."""
    positions = _read_ply(path)
    props = _ply_vertex_properties(path)
    if not set(props) - {"x", "y", "z"}:
        return positions, {}
    import open3d as o3d

    with _capture_c_stderr(), o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.t.io.read_point_cloud(
            os.fspath(path),  # type: ignore[arg-type]  # Open3D takes str too
            format="ply",
            remove_nan_points=False,
            remove_infinite_points=False,
        )
    columns = {k: cloud.point[k].numpy() for k in cloud.point if k != "positions"}
    if any(v.shape[0] != positions.shape[0] for v in columns.values()):
        raise ParticleFileError(f"{path}: Open3D's tensor PLY reader disagrees on the number of vertices")
    return positions, _group_components(columns, order=props)


def _group_components(columns: dict[str, np.ndarray], order: Sequence[str]) -> dict[str, np.ndarray]:
    """Stack columns ``name_0 … name_{k-1}`` (each ``(N,)`` or ``(N, 1)``) into ``name (N, k)``.

    Only complete runs from 0 (k ≥ 2) of one dtype whose ``name`` is not itself a
    column are grouped; everything else is kept as it is. The result follows the
    header ``order`` (Open3D's ``normals`` / ``colors`` sit where ``nx`` / ``red`` were).
    """
    rank = {name: i for i, name in enumerate(order)}
    rank.setdefault("normals", rank.get("nx", len(rank)))
    rank.setdefault("colors", rank.get("red", len(rank)))
    groups: dict[str, dict[int, str]] = {}
    for key in columns:
        m = _COMPONENT.match(key)
        if m and m.group(1) not in columns:
            groups.setdefault(m.group(1), {})[int(m.group(2))] = key
    stacked: dict[str, list[str]] = {}
    for base, parts in groups.items():
        if any(i not in parts for i in range(len(parts))):
            continue  # the components must be 0 … k−1
        keys = [parts[i] for i in range(len(parts))]
        if len(keys) >= 2 and len({columns[k].dtype for k in keys}) == 1:
            stacked[base] = keys
    members = {k for keys in stacked.values() for k in keys}
    items: list[tuple[int, str, np.ndarray]] = []
    for base, keys in stacked.items():
        items.append((rank.get(keys[0], len(rank)), base, np.stack([columns[k].reshape(-1) for k in keys], axis=1)))
    for key, value in columns.items():
        if key not in members:
            items.append((rank.get(key, len(rank)), key, value))
    items.sort(key=lambda item: item[0])
    return {name: value for _, name, value in items}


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


def _npy_header_fits(path: Path, fh: Any, available: int, what: str) -> None:
    """Check the ``.npy`` header at ``fh``'s position: readable, and its array fits in ``available`` bytes.

    numpy allocates the array the header describes before reading it, so a corrupt
    count would ask for terabytes; refused here instead (found by tests/test_particle_fuzz.py).
    """
    from numpy.lib import format as npy_format

    start = fh.tell()
    try:
        version = npy_format.read_magic(fh)
        if version == (1, 0):
            shape, _order, dtype = npy_format.read_array_header_1_0(fh)
        else:
            shape, _order, dtype = npy_format.read_array_header_2_0(fh)
    except Exception as exc:  # ValueError, tokenize.TokenError, SyntaxError, ... from a corrupt header
        raise ParticleFileError(
            f"{path}: {what} is not a readable .npy array (corrupt header: {type(exc).__name__})"
        ) from None
    need = int(np.prod(shape, dtype=np.float64)) * max(1, dtype.itemsize) if not dtype.hasobject else 0
    body = available - (fh.tell() - start)
    if need > body:
        raise ParticleFileError(
            f"{path}: {what} is truncated or corrupt: its header describes a {dtype} array of shape {shape} "
            f"({need:,} bytes) but only {max(body, 0):,} bytes follow"
        )


def _read_npy(path: Path) -> np.ndarray:
    with open(path, "rb") as fh:
        if fh.read(6) == b"\x93NUMPY":  # else np.load says what it is (an .npz, garbage)
            fh.seek(0)
            _npy_header_fits(path, fh, path.stat().st_size, "the file")
    try:
        obj = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ParticleFileError(f"{path}: not a readable .npy array ({first_line(exc)})") from None
    if isinstance(obj, np.lib.npyio.NpzFile):
        obj.close()
        raise ParticleFileError(f"{path}: holds an .npz archive, not an .npy array; rename it to .npz")
    return obj


def _open_npz(path: Path) -> Any:
    """The archive at ``path`` (an ``NpzFile``), or a ParticleFileError saying why not."""
    try:
        archive = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ParticleFileError(f"{path}: not a readable .npz archive ({first_line(exc)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ParticleFileError(f"{path}: holds a single .npy array, not an .npz archive; rename it to .npy")
    return archive


def _read_npz(path: Path) -> np.ndarray:
    with _open_npz(path) as archive:
        return _npz_array(path, archive, _npz_position_key(path, list(archive.files)))


def _npz_position_key(path: Path, keys: list[str]) -> str:
    if "positions" in keys:
        return "positions"
    if "points" in keys:
        return "points"
    if len(keys) == 1:
        return keys[0]
    shown = ", ".join(repr(k) for k in keys) or "none"
    raise ParticleFileError(
        f"{path}: no 'positions' or 'points' array in the .npz archive and not exactly one array "
        f"to fall back on (arrays: {shown})"
    )


def _npz_array(path: Path, archive: Any, key: str) -> np.ndarray:
    try:
        name = key if key in archive.zip.namelist() else f"{key}.npy"
        info = archive.zip.getinfo(name)
        with archive.zip.open(name) as fh:
            _npy_header_fits(path, fh, info.file_size, f"array {key!r} of the .npz archive")
        return archive[key]
    except (ValueError, EOFError, zlib.error, zipfile.BadZipFile, OSError) as exc:
        raise ParticleFileError(
            f"{path}: array {key!r} of the .npz archive is unreadable ({first_line(exc)})"
        ) from None


def _read_npz_data(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The positions array and every other array of the same length (1-D or 2-D)."""
    with _open_npz(path) as archive:
        keys = list(archive.files)
        key = _npz_position_key(path, keys)
        positions = _npz_array(path, archive, key)
        n = positions.shape[0] if positions.ndim else -1
        attrs = {}
        for k in keys:
            if k == key:
                continue
            arr = _npz_array(path, archive, k)
            # Archives often carry per-frame scalars (time, step, ...) next to the particles.
            if arr.ndim in (1, 2) and arr.shape[0] == n:
                attrs[k] = arr
    return positions, attrs


def _read_meshio(path: Path, kind: str) -> np.ndarray:
    return _read_meshio_data(path, kind)[0]


def _read_meshio_data(path: Path, kind: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The points of a VTK/VTU dataset and its point data."""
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
            f"{path}: not a readable .{kind} file ({type(exc).__name__}: {first_line(exc) or 'corrupt or truncated'})"
        ) from None
    pts = np.asarray(mesh.points)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise ParticleFileError(f"{path}: the .{kind} dataset holds no points")
    return pts, {str(k): np.asarray(v) for k, v in mesh.point_data.items()}


def _read_json(path: Path) -> np.ndarray:
    """A JSON array of ``[x, y, z]`` number triples (splashsurf's JSON particle format)."""
    import json

    data = path.read_bytes()
    try:
        obj = json.loads(data)
    except UnicodeDecodeError as exc:
        raise ParticleFileError(f"{path}: not a JSON text (not UTF-8 at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise ParticleFileError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        raise ParticleFileError(f"{path}: JSON nested too deeply to be a list of [x, y, z] triples") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise ParticleFileError(f"{path}: not a readable JSON particle list ({first_line(exc)})") from None
    if not isinstance(obj, list):
        raise ParticleFileError(
            f"{path}: the JSON must be a list of [x, y, z] triples, got a {type(obj).__name__} at the top"
        )
    if not obj:
        raise ParticleFileError(f"{path}: the JSON list holds no particles")
    for i, item in enumerate(obj):
        if (
            not isinstance(item, list)
            or len(item) != 3
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in item)
        ):
            shown = json.dumps(item)
            shown = shown if len(shown) <= 40 else shown[:37] + "..."
            raise ParticleFileError(f"{path}: particle {i} is not an [x, y, z] triple of numbers: {shown}")
    try:
        return np.array(obj, dtype=np.float64)
    except OverflowError:  # an integer beyond float64's range
        raise ParticleFileError(f"{path}: a coordinate is too large for a 64-bit float") from None


# Houdini attribute types of the classic format → words per element of the stored data.


_READERS: dict[str, Callable[[Path], Any]] = {
    ".ply": _read_ply,
    ".xyz": _read_xyz,
    ".npy": _read_npy,
    ".npz": _read_npz,
    ".vtk": lambda p: _read_meshio(p, "vtk"),
    ".vtu": lambda p: _read_meshio(p, "vtu"),
    ".json": _read_json,
    ".bgeo": read_bgeo,
    ".bgeo.gz": read_bgeo,
}


# Positions and attributes (ParticleData); formats without named attributes give none.
_DATA_READERS: dict[str, Callable[[Path], tuple[Any, dict[str, np.ndarray]]]] = {
    ".ply": _read_ply_data,
    ".xyz": lambda p: (_read_xyz(p), {}),
    ".npy": lambda p: (_read_npy(p), {}),
    ".npz": _read_npz_data,
    ".vtk": lambda p: _read_meshio_data(p, "vtk"),
    ".vtu": lambda p: _read_meshio_data(p, "vtu"),
    ".json": lambda p: (_read_json(p), {}),
    ".bgeo": read_bgeo_data,
    ".bgeo.gz": read_bgeo_data,
}
