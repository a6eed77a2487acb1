"""Houdini's classic binary geometry (BGEO V5), gzipped or not: our own reader."""

from __future__ import annotations

import gzip
import struct
import zlib
from pathlib import Path

import numpy as np

from o3d_fluidsurf.errors import ParticleFileError, first_line

_BGEO_FLOAT, _BGEO_INT, _BGEO_STRING, _BGEO_INDEX, _BGEO_VECTOR = 0, 1, 2, 4, 5


def read_bgeo(path: Path) -> np.ndarray:
    return _parse_bgeo(path, with_attributes=False)[0]


def read_bgeo_data(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    return _parse_bgeo(path, with_attributes=True)


def _parse_bgeo(path: Path, *, with_attributes: bool) -> tuple[np.ndarray, dict[str, np.ndarray]]:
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

    Point attributes (``with_attributes``), as SPlisHSPlasH's Partio export and
    Houdini write them: float (type 0) and vector (type 5) → float words, ``(N,)`` for
    size 1 else ``(N, size)``; int (type 1) → big-endian int32 words; indexed string
    (type 4) → one int32 index per point into the definition's string table, returned
    as the strings. E.g. ``dam_break_frame_9_6859_particles.bgeo`` holds ``id`` (int),
    ``density`` (float) and ``velocity`` (vector of 3).

    Why our own reader: the only BGEO reader in a maintained Python package here is
    ``pysplashsurf.bgeo.readbgeo_to_meshio`` (pysplashsurf 0.14.1, pure Python, copied
    from blender-sequence-loader; splashsurf's Rust BGEO parser is not exposed). On the
    SPlisHSPlasH frames both give bit-identical positions and attributes
    (tests/test_formats.py checks two of them on every run) in about the same time,
    gzip decompression dominating both (``docs/performance.md``, "Measurements behind the code", "BGEO reader"). Ours also reads
    uncompressed files (theirs opens every file with ``gzip.open``) and indexed-string
    attributes (theirs raises), and reports truncation with the path and byte counts;
    and pysplashsurf is no dependency of this package.
    """
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as exc:
            raise ParticleFileError(f"{path}: corrupt gzip stream ({first_line(exc)})") from None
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
    # (name, first word, size, type, string table) of each point attribute
    layout: list[tuple[str, int, int, int, list[str]]] = []
    try:
        for _ in range(n_point_attr):
            (name_len,) = struct.unpack_from(">H", raw, offset)
            name = raw[offset + 2 : offset + 2 + name_len].decode("utf-8", errors="replace")
            offset += 2 + name_len
            size, kind = struct.unpack_from(">Hi", raw, offset)
            offset += 6
            strings: list[str] = []
            if kind in (_BGEO_FLOAT, _BGEO_INT, _BGEO_VECTOR):
                offset += 4 * size
            elif kind == _BGEO_INDEX:
                (n_strings,) = struct.unpack_from(">i", raw, offset)
                offset += 4
                for _ in range(n_strings):
                    (slen,) = struct.unpack_from(">H", raw, offset)
                    strings.append(raw[offset + 2 : offset + 2 + slen].decode("utf-8", errors="replace"))
                    offset += 2 + slen
            else:
                raise ParticleFileError(f"{path}: BGEO point attribute {name!r} has unsupported type {kind}")
            if offset > len(raw):
                raise struct.error("past the end")
            layout.append((name, words, size, kind, strings))
            words += size
    except struct.error:
        raise ParticleFileError(f"{path}: truncated BGEO attribute definitions") from None
    need = offset + 4 * words * n_points
    if need > len(raw):
        raise ParticleFileError(
            f"{path}: truncated BGEO file ({len(raw):,} bytes, {need:,} needed for {n_points:,} points)"
        )
    table = np.frombuffer(raw, dtype=">f4", count=words * n_points, offset=offset).reshape(n_points, words)
    positions = table[:, :3].astype(np.float64)
    attrs: dict[str, np.ndarray] = {}
    if not with_attributes:
        return positions, attrs
    for name, first, size, kind, strings in layout:
        block = np.ascontiguousarray(table[:, first : first + size])
        if kind == _BGEO_INT or kind == _BGEO_INDEX:
            values = block.view(">i4").astype(np.int64)
        else:
            values = block.astype(np.float64)
        if kind == _BGEO_INDEX:
            if values.size and (values.min() < 0 or values.max() >= len(strings)):
                raise ParticleFileError(
                    f"{path}: BGEO string attribute {name!r} indexes past its {len(strings)} strings"
                )
            values = np.asarray(strings if strings else [""], dtype=str)[values]
        if name in attrs:
            raise ParticleFileError(f"{path}: BGEO point attribute {name!r} is defined twice")
        attrs[name] = values[:, 0] if size == 1 else values
    return positions, attrs
