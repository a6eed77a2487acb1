"""Fuzz every particle reader (issue 18): mutated PLY, XYZ, NPZ, VTK, VTU, JSON, BGEO, gzip-BGEO.

Each mutated file must give a FluidSurfError or valid positions ((N, 3) float64,
finite) within seconds: no other exception, no hang, no memory blow-up. The reads run
in a worker process under an address-space limit (RLIMIT_AS) and a timeout; the worker
prints one line per file. The default run tries a few dozen mutations; the slow one
(``-m slow``) several hundred.
"""

from __future__ import annotations

import gzip
import json
import os
import random
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
MEMORY_LIMIT = 6 * 1024**3  # bytes of address space for the worker (Open3D alone maps ~1.5 GiB)
SECONDS_PER_FILE = 5.0

_WORKER = r"""
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[1]), int(sys.argv[1])))
import numpy as np
from o3d_fluidsurf.errors import FluidSurfError
from o3d_fluidsurf.formats.particle_files import read_particle_data, read_particles
for path in sys.argv[2:]:
    print("START", path, flush=True)
    for fn in (read_particles, read_particle_data):
        try:
            out = fn(path)
            pos = out if isinstance(out, np.ndarray) else out.positions
            ok = pos.ndim == 2 and pos.shape[1] == 3 and pos.shape[0] > 0 and pos.dtype == np.float64
            ok = ok and bool(np.isfinite(pos).all())
            print("OK" if ok else "BAD invalid positions", fn.__name__, path, flush=True)
        except FluidSurfError as exc:
            print("ERR", fn.__name__, path, flush=True)
        except BaseException as exc:
            print("BAD", fn.__name__, path, type(exc).__name__, str(exc)[:200].replace(chr(10), " "), flush=True)
"""


def _seeds(d: Path) -> dict[str, bytes]:
    """One small valid file per format, as bytes."""
    import meshio
    import open3d as o3d

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (40, 3))
    seeds: dict[str, bytes] = {}
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(str(d / "s.ply"), pcd, write_ascii=False)
    seeds[".ply"] = (d / "s.ply").read_bytes()
    o3d.io.write_point_cloud(str(d / "a.ply"), pcd, write_ascii=True)
    seeds["ascii.ply"] = (d / "a.ply").read_bytes()
    seeds[".xyz"] = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts).encode()
    seeds["bin.xyz"] = pts.astype("<f4").tobytes()
    np.savez(d / "s.npz", positions=pts, velocity=pts * 2)
    seeds[".npz"] = (d / "s.npz").read_bytes()
    np.save(d / "s.npy", pts)
    seeds[".npy"] = (d / "s.npy").read_bytes()
    seeds[".vtk"] = (DATA / "free_particles_125_particles.vtk").read_bytes()
    seeds[".vtu"] = (DATA / "fluid_250_particles.vtu").read_bytes()
    meshio.write(str(d / "a.vtk"), meshio.Mesh(pts, [("vertex", np.arange(40)[:, None])]), binary=False)
    seeds["ascii.vtk"] = (d / "a.vtk").read_bytes()
    seeds[".json"] = json.dumps(pts.tolist()).encode()
    bgeo = (DATA / "dam_break_frame_9_6859_particles.bgeo").read_bytes()
    seeds[".bgeo"] = bgeo
    seeds[".bgeo.gz"] = gzip.compress(bgeo)
    return seeds


def _ext(name: str) -> str:
    return ".bgeo.gz" if name.endswith(".bgeo.gz") else os.path.splitext(name)[1] or name


def _mutations(data: bytes, rng: random.Random, n: int) -> list[bytes]:
    out: list[bytes] = []
    for i in range(n):
        kind = i % 5
        b = bytearray(data)
        if kind == 0:  # truncation
            b = b[: rng.randrange(1, max(2, len(b)))]
        elif kind == 1:  # flipped bytes
            for _ in range(rng.randint(1, 8)):
                pos = rng.randrange(len(b))
                b[pos] ^= 1 << rng.randrange(8)
        elif kind == 2:  # huge counts: a number in the first 2 KiB becomes enormous
            head = bytes(b[:2048])
            nums = list(re.finditer(rb"\d+", head))
            if nums:
                m = rng.choice(nums)
                big = rng.choice([b"999999999999", b"2147483647", b"4294967295", b"-1", b"0"])
                b = bytearray(head[: m.start()] + big + head[m.end() :] + bytes(b[2048:]))
            else:
                pos = rng.randrange(max(1, len(b) - 4))
                b[pos : pos + 4] = b"\xff\xff\xff\x7f"
        elif kind == 3:  # NaN / inf values
            text = bytes(b)
            nums = list(re.finditer(rb"\d+\.\d+", text[:100000]))
            if nums and rng.random() < 0.7:
                m = rng.choice(nums)
                b = bytearray(text[: m.start()] + rng.choice([b"nan", b"inf", b"-inf", b"1e999"]) + text[m.end() :])
            else:  # binary float32 / float64 NaN or inf somewhere in the body
                pos = rng.randrange(len(b) // 2, max(len(b) // 2 + 1, len(b) - 8))
                b[pos : pos + 8] = rng.choice([np.float64(np.nan).tobytes(), np.float32(np.inf).tobytes() * 2])
        else:  # a block of random bytes
            pos = rng.randrange(len(b))
            b[pos : pos + 64] = bytes(rng.randrange(256) for _ in range(64))
        out.append(bytes(b))
    return out


def _fuzz(tmp_path: Path, per_format: int, seed: int) -> None:
    rng = random.Random(seed)
    files: list[Path] = []
    for name, data in _seeds(tmp_path).items():
        for k, blob in enumerate(_mutations(data, rng, per_format)):
            ext = _ext(name)
            p = tmp_path / f"m_{name.replace('.', '_')}_{k}{ext}"
            if ext == ".bgeo.gz" and k % 2:  # mutate the gzip stream, or the BGEO inside it
                blob = gzip.compress(_mutations(gzip.decompress(data), rng, 1)[0])
            p.write_bytes(blob)
            files.append(p)
    # in chunks, so that a hang is pinned to its file and costs one chunk
    for s in range(0, len(files), 40):
        chunk = files[s : s + 40]
        cmd = [sys.executable, "-c", _WORKER, str(MEMORY_LIMIT), *map(str, chunk)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=20 + SECONDS_PER_FILE * len(chunk))
            out, err, code = proc.stdout, proc.stderr, proc.returncode
        except subprocess.TimeoutExpired as exc:
            out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
            started = [line for line in out.splitlines() if line.startswith("START")]
            pytest.fail(f"reader hung on {started[-1] if started else '?'}")
        bad = [line for line in out.splitlines() if line.startswith("BAD")]
        assert not bad, "\n".join(bad)
        assert code == 0, f"worker died ({code}): {err[-2000:]}"
        done = [line for line in out.splitlines() if line.startswith(("OK", "ERR"))]
        assert len(done) == 2 * len(chunk), out[-2000:]


def test_fuzz_particle_readers_short(tmp_path):
    _fuzz(tmp_path, per_format=4, seed=18)  # 4 × 14 seeds = 56 files, ~20 s


@pytest.mark.slow
def test_fuzz_particle_readers_full(tmp_path):
    for seed in range(5):
        d = tmp_path / str(seed)
        d.mkdir()
        _fuzz(d, per_format=20, seed=1000 + seed)
