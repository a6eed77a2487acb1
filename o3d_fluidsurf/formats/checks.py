"""Is an output complete? VDB and mesh files checked to their last byte; stale temporaries."""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    pass


# --------------------------------------------------------------------- output checks
_VDB_MAGIC = 0x56444220  # "VDB " as the little-endian int64 OpenVDB files start with


# File format versions (openvdb/version.h): grid instancing adds a descriptor field at
# 216; per-grid compression flags precede the grid metadata from 222 on.
_VDB_FILE_VERSION_INSTANCING = 216


_VDB_FILE_VERSION_NODE_MASK_COMPRESSION = 222


class _Reader:
    """Bounds-checked little-endian reads from a file, for the header walk."""

    def __init__(self, fh: Any, size: int) -> None:
        self.fh = fh
        self.size = size

    def read(self, n: int) -> bytes:
        if n < 0 or self.fh.tell() + n > self.size:
            raise ValueError(f"truncated at byte {self.fh.tell():,} (needs {n:,} more bytes, file has {self.size:,})")
        return self.fh.read(n)

    def unpack(self, fmt: str) -> tuple[Any, ...]:
        return struct.unpack(fmt, self.read(struct.calcsize(fmt)))

    def string(self) -> bytes:
        (n,) = self.unpack("<I")
        if n > 1 << 20:
            raise ValueError(f"implausible string length {n:,} at byte {self.fh.tell() - 4:,}")
        return self.read(n)

    def metamap(self) -> dict[str, tuple[str, bytes]]:
        (count,) = self.unpack("<i")
        if not 0 <= count < 1 << 16:
            raise ValueError(f"implausible metadata count {count}")
        out = {}
        for _ in range(count):
            name = self.string().decode("utf-8", errors="replace")
            kind = self.string().decode("utf-8", errors="replace")
            (n,) = self.unpack("<i")
            if n < 0:
                raise ValueError(f"negative metadata size for {name!r}")
            out[name] = (kind, self.read(n))
        return out


def _vdb_header(r: _Reader) -> tuple[int, int]:
    """Read an OpenVDB file's header through its file metadata: (file version, grid count).

    Raises
    ------
    ValueError
        Not an OpenVDB file, a stream without grid offsets, or cut short.
    """
    (magic,) = r.unpack("<q")
    if magic != _VDB_MAGIC:
        raise ValueError("not an OpenVDB file (no 'VDB' magic number)")
    version, _major, _minor = r.unpack("<III")
    (has_offsets,) = r.unpack("<B")
    if not has_offsets:
        raise ValueError("no grid offsets (a stream, not a file): cannot be checked cheaply")
    r.read(36)  # UUID
    r.metamap()
    (n_grids,) = r.unpack("<i")
    return version, n_grids


def _grid_descriptor(r: _Reader, version: int) -> tuple[str, int, int, int]:
    """The next grid descriptor: (name, grid, block and end offsets); the type and
    instance parent are skipped."""
    name = r.string().decode("utf-8", errors="replace")
    r.string()  # grid type
    if version >= _VDB_FILE_VERSION_INSTANCING:
        r.string()  # instance parent
    grid_pos, block_pos, end_pos = r.unpack("<qqq")
    return name, grid_pos, block_pos, end_pos


def _grid_metadata(r: _Reader, version: int, grid_pos: int) -> dict[str, tuple[str, bytes]]:
    """A grid's metadata, read at its offset ``grid_pos``."""
    r.fh.seek(grid_pos)
    if version >= _VDB_FILE_VERSION_NODE_MASK_COMPRESSION:
        r.unpack("<I")  # compression flags
    return r.metamap()


def check_vdb_file(path: str | os.PathLike[str]) -> str | None:
    """Whether ``path`` is a complete OpenVDB file, from its header and grid table.

    Walks the file header, the file metadata and every grid descriptor: OpenVDB writes
    each grid's start, data and end offsets after the grid itself, and the next
    descriptor starts at the previous grid's end, so a file cut short anywhere, or one
    whose grids were never finished, fails the walk. Reads a few hundred bytes, not the
    voxels (what the writer holds is checked before it writes:
    :func:`o3d_fluidsurf.formats.vdb.write_vdb`; ``tests/test_vdb_checks.py`` shows that
    the two catch what a full read-back catches). Returns None if the file is complete,
    else why not (one line).
    """
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            r = _Reader(fh, size)
            version, n_grids = _vdb_header(r)
            if n_grids < 1:
                return f"holds {n_grids} grids"
            for g in range(n_grids):
                name, grid_pos, block_pos, end_pos = _grid_descriptor(r, version)
                here = fh.tell()
                if not here <= grid_pos <= block_pos <= end_pos:
                    return f"grid {g} ({name!r}) has inconsistent offsets {grid_pos}, {block_pos}, {end_pos}"
                if end_pos > size:
                    return f"truncated: grid {name!r} ends at byte {end_pos:,}, the file has {size:,}"
                _grid_metadata(r, version, grid_pos)
                fh.seek(end_pos)
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    except ValueError as exc:
        return str(exc)
    return None


def vdb_feature_voxel_size(path: str | os.PathLike[str]) -> float | None:
    """The ``feature_voxel_size`` (Δx) metadata of the first grid of an o3d_fluidsurf VDB, or None."""
    from o3d_fluidsurf.formats.vdb_read import META_FEATURE_VOXEL_SIZE

    try:
        with open(path, "rb") as fh:
            r = _Reader(fh, os.fstat(fh.fileno()).st_size)
            version, _n = _vdb_header(r)
            _name, grid_pos, _block, _end = _grid_descriptor(r, version)
            meta = _grid_metadata(r, version, grid_pos)
    except (OSError, ValueError, struct.error):
        return None
    kind, data = meta.get(META_FEATURE_VOXEL_SIZE, ("", b""))
    if kind == "double" and len(data) == 8:
        return float(struct.unpack("<d", data)[0])
    if kind == "float" and len(data) == 4:
        return float(struct.unpack("<f", data)[0])
    return None


# PLY property type → bytes (both spellings of the PLY spec).
_PLY_TYPE_SIZES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip


def check_mesh_file(path: str | os.PathLike[str]) -> str | None:
    """Whether ``path`` is a complete, non-empty triangle mesh file.

    Binary PLY (what :func:`o3d_fluidsurf.formats.mesh_files.write_mesh` writes) and binary STL are
    checked from their headers: the file size must be exactly what the header's
    counts imply for a triangle mesh, and every PLY face must have three corners.
    OBJ must end with a newline and have a face line. Other formats are read back
    (Open3D; meshio for VTK/VTU; the glTF's own counts) and must hold at least one
    triangle.

    Returns
    -------
    reason : None if the file is complete, else why not (one line).
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        if size == 0:
            return "empty file"
        with open(p, "rb") as fh:
            head = fh.read(4096)
        ext = p.suffix.lower()
        if ext == ".ply" and head.startswith(b"ply") and b"binary_" in head.split(b"end_header")[0]:
            return _check_binary_ply(p, head, size)
        if ext == ".obj":
            count, reason = _obj_faces(p)
            return reason if reason is not None or count > 0 else "OBJ with no faces"
        if ext == ".stl" and not head[:5].lower().startswith(b"solid") and size >= 84:
            (n,) = struct.unpack_from("<I", head, 80)
            if n == 0:
                return "binary STL with no triangles"
            if size != 84 + 50 * n:
                return f"binary STL of {n:,} triangles should have {84 + 50 * n:,} bytes, has {size:,}"
            return None
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    return _check_mesh_open3d(p)


def _check_binary_ply(p: Path, head: bytes, size: int) -> str | None:
    end = head.find(b"end_header")
    if end < 0:
        return "PLY header without end_header in the first 4 KiB"
    body = end + len(b"end_header")
    body += 2 if head[body : body + 2] == b"\r\n" else 1
    if b"binary_little_endian" not in head[:end]:
        return _check_mesh_open3d(p)  # big-endian PLY: rare, let Open3D judge
    elements: list[list[Any]] = []  # [name, count, fixed bytes, list (count size, index size) or None]
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        w = line.split()
        if not w:
            continue
        if w[0] == "element" and len(w) == 3:
            elements.append([w[1], int(w[2]), 0, None])
        elif w[0] == "property" and elements:
            if w[1] == "list" and len(w) == 5:
                elements[-1][3] = (_PLY_TYPE_SIZES[w[2]], _PLY_TYPE_SIZES[w[3]])
            elif len(w) == 3:
                elements[-1][2] += _PLY_TYPE_SIZES[w[1]]
    counts = {e[0]: e[1] for e in elements}
    if counts.get("vertex", 0) <= 0 or counts.get("face", 0) <= 0:
        return f"PLY with {counts.get('vertex', 0)} vertices and {counts.get('face', 0)} faces"
    offset = body
    for name, count, fixed, lst in elements:
        if lst is None:
            offset += count * fixed
            continue
        csize, isize = lst
        if fixed:
            return _check_mesh_open3d(p)  # list plus other face properties: not our writer's layout
        # triangles only: each face is a count (= 3) followed by three indices
        stride = csize + 3 * isize
        if offset + count * stride != size:
            return f"PLY of {counts['vertex']:,} vertices and {count:,} triangles should have {offset + count * stride:,} bytes, has {size:,}"
        with open(p, "rb") as fh:
            fh.seek(offset)
            table = np.frombuffer(fh.read(count * stride), dtype=np.uint8).reshape(count, stride)
        corners = table[:, :csize].copy().view(f"<u{csize}").reshape(-1)
        if not (corners == 3).all():
            return f"PLY {name} {int(np.flatnonzero(corners != 3)[0])} is not a triangle"
        offset += count * stride
    if offset != size:
        return f"PLY should have {offset:,} bytes, has {size:,}"
    return None


def _check_mesh_open3d(p: Path) -> str | None:
    """The file read back (Open3D; meshio for VTK/VTU; our glTF walk) holds a triangle."""
    try:
        count = _read_triangle_count(p, p.suffix.lower())
    except Exception as exc:  # a cut file can fail the reader in any way
        return f"cannot be read back ({type(exc).__name__}: {exc})"
    return None if count > 0 else "no triangles"


def check_written_mesh(path: str | os.PathLike[str], n_triangles: int) -> str | None:
    """Whether a mesh file just written holds all ``n_triangles`` triangles: the header
    walk of :func:`check_mesh_file` for binary PLY and STL, OBJ's face lines (and its
    final newline), else the file read back (meshio for VTK/VTU, Open3D for the others)
    and its triangles counted.

    Returns
    -------
    reason : None if complete, else why not (one line).
    """
    p = Path(path)
    ext = p.suffix.lower()
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    binary_ply = ext == ".ply" and b"binary_little_endian" in head.split(b"end_header")[0]
    binary_stl = ext == ".stl" and not head[:5].lower().startswith(b"solid")
    if ext == ".obj":
        try:
            count, reason = _obj_faces(p)
        except OSError as exc:
            return f"cannot read ({exc.strerror or exc})"
        if reason is not None:
            return reason
    elif binary_ply or binary_stl:
        reason = check_mesh_file(p)
        if reason is not None:
            return reason
        count = _ply_faces(head) if binary_ply else struct.unpack_from("<I", head, 80)[0]
    else:
        try:
            count = _read_triangle_count(p, ext)
        except Exception as exc:  # a cut file can fail the reader in any way
            return f"cannot be read back ({type(exc).__name__}: {exc})"
    if count != n_triangles:
        return f"holds {count:,} of {n_triangles:,} triangles"
    return None


def _obj_faces(p: Path) -> tuple[int, str | None]:
    """The ``f`` lines of an OBJ file, and why it is not complete (None if it is): a cut
    file loses its last lines (fewer faces) or ends inside one (no final newline)."""
    raw = p.read_bytes()
    if not raw.endswith(b"\n"):
        return 0, "OBJ does not end with a newline (cut inside a line)"
    return raw.count(b"\nf ") + raw.startswith(b"f "), None


def _ply_faces(head: bytes) -> int:
    for line in head.split(b"end_header")[0].decode("ascii", errors="replace").splitlines():
        w = line.split()
        if len(w) == 3 and w[0] == "element" and w[1] == "face":
            return int(w[2])
    return 0


def _gltf_triangles(p: Path) -> int:
    """Triangles of a glTF/GLB as Open3D writes it (one mesh, buffers embedded as data
    URIs); a cut file fails its JSON, its GLB length or its buffers' lengths. Open3D's
    own reader cannot read back the GLB it writes."""
    import base64
    import json

    raw = p.read_bytes()
    if raw[:4] == b"glTF":
        (total,) = struct.unpack_from("<I", raw, 8)
        if total != len(raw):
            raise ValueError(f"GLB header says {total:,} bytes, the file has {len(raw):,}")
        (length,) = struct.unpack_from("<I", raw, 12)
        doc = json.loads(raw[20 : 20 + length])
    else:
        doc = json.loads(raw)
    for buf in doc.get("buffers", []):
        uri = buf.get("uri", "")
        if uri.startswith("data:") and len(base64.b64decode(uri.split(",", 1)[1])) != buf["byteLength"]:
            raise ValueError("an embedded buffer is shorter than its byteLength")
    accessors = doc["accessors"]
    return sum(accessors[prim["indices"]]["count"] // 3 for m in doc["meshes"] for prim in m["primitives"])


def _read_triangle_count(p: Path, ext: str) -> int:
    if ext in (".gltf", ".glb"):
        return _gltf_triangles(p)
    if ext in (".vtk", ".vtu"):
        import meshio

        mesh = meshio.read(os.fspath(p))
        return int(sum(len(c.data) for c in mesh.cells if c.type == "triangle"))
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return len(o3d.io.read_triangle_mesh(os.fspath(p)).triangles)  # type: ignore[arg-type]


def check_png_file(path: str | os.PathLike[str]) -> str | None:
    """Whether ``path`` is a PNG file that ends in its IEND chunk (a cut file does not)."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head = fh.read(8)
            fh.seek(max(size - 12, 0))
            tail = fh.read(12)
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    if head != b"\x89PNG\r\n\x1a\n":
        return "no PNG signature"
    if tail[4:8] != b"IEND":
        return "no IEND chunk at the end"
    return None


def check_zip_file(path: str | os.PathLike[str]) -> str | None:
    """Whether ``path`` is a complete zip archive (a torch checkpoint is one): the
    central directory at its end is read and every member's CRC checked."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (OSError, zipfile.BadZipFile) as exc:
        return f"not a complete zip archive ({exc})"
    return None if bad is None else f"member {bad} is damaged"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def stale_temp_files(target: str | os.PathLike[str]) -> list[Path]:
    """Temporary files a dead run of :func:`o3d_fluidsurf.formats.atomic.atomic_output` left for ``target``.

    The atomic writer stages ``dir/name.ext`` as ``dir/.name.tmp<pid>-<8 hex>.ext``; a
    killed run leaves such files behind. Listed: those whose PID is no live process, and
    the names of earlier versions without a PID (``.name.tmpXXXXXXXX.ext``, and the nested
    ``..name.tmpXXXXXXXX.tmpYYYYYYYY.ext`` they could leave). A live process's temporaries
    are never listed.
    """
    t = Path(target)
    rx = re.compile(
        r"\.{1,2}"
        + re.escape(t.stem)
        + r"\.tmp(?:(?P<pid>\d+)-[0-9a-f]{8}|[A-Za-z0-9_]{8})(?:\.tmp[A-Za-z0-9_-]+)*"
        + re.escape(t.suffix)
    )
    try:
        names = os.listdir(t.parent)
    except OSError:
        return []
    stale = []
    for n in names:
        m = rx.fullmatch(n)
        if m is not None and (m["pid"] is None or not _pid_alive(int(m["pid"]))):
            stale.append(t.parent / n)
    return sorted(stale)


def remove_stale_temp_files(targets: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Remove :func:`stale_temp_files` of every target; returns the files removed."""
    removed = []
    for target in targets:
        for tmp in stale_temp_files(target):
            try:
                tmp.unlink()
            except FileNotFoundError:  # another run removed it first
                continue
            removed.append(tmp)
    return removed


def outputs_complete(paths: Sequence[Path]) -> str | None:
    """None when every output exists and passes its check, else the first problem."""
    for out in paths:
        if not out.exists():
            return f"{out} missing"
        reason = check_vdb_file(out) if out.suffix.lower() == ".vdb" else check_mesh_file(out)
        if reason is not None:
            return f"{out}: {reason}"
    return None
