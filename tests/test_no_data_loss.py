"""No silent data loss (issue 26): full disks, signals, concurrent runs, absurd voxel sizes
and a fuzz of the command line each end in one clear line and leave nothing half-written.

A full disk is a real tmpfs of a few hundred kB, mounted by the test (root and a kernel
that allows it, as on our machines); without one, those tests fall back to a per-file
size limit (``RLIMIT_FSIZE``) in a subprocess, which fails the writes the same way.
"""

from __future__ import annotations

import contextlib
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from o3d_fluidsurf.cli import main
from o3d_fluidsurf.formats.checks import check_mesh_file, check_vdb_file, stale_temp_files
from o3d_fluidsurf.formats.extensions import MESH_EXTENSIONS
from tests.conftest import ball_particles

ROOT = Path(__file__).resolve().parents[1]
SEQ = ROOT / "tests" / "data" / "sequence_dam_break_2431_particles"
FRAME = SEQ / "fluid_1.bgeo"
DX = "0.1"  # coarse: a frame of the 2,431-particle dam break takes about half a second
PAGE = 4096


# ------------------------------------------------------------------ small file systems
def _can_mount() -> bool:
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    d = tempfile.mkdtemp()
    try:
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", d], capture_output=True).returncode == 0
        if ok:
            subprocess.run(["umount", d], check=True)
        return ok
    finally:
        os.rmdir(d)


CAN_MOUNT = _can_mount()
needs_mount = pytest.mark.skipif(not CAN_MOUNT, reason="cannot mount a tmpfs here (needs root)")


@contextlib.contextmanager
def small_fs(size: int, *, read_only: bool = False) -> Iterator[Path]:
    """A fresh tmpfs of ``size`` bytes (whole pages), unmounted afterwards."""
    d = Path(tempfile.mkdtemp(prefix="o3dfs-full-"))
    opts = f"size={max(PAGE, size // PAGE * PAGE)}" + (",ro" if read_only else "")
    subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(d)], check=True)
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)
        shutil.rmtree(d, ignore_errors=True)


def _resize(d: Path, size: int) -> None:
    subprocess.run(["mount", "-o", f"remount,size={size // PAGE * PAGE}", str(d)], check=True)


def _one_line(err: str) -> str:
    """The one error line of ``err`` (warning lines before it are allowed)."""
    # the progress bar's frames end in \r and are erased on a terminal
    lines = [
        ln
        for ln in re.split(r"[\r\n]", err)
        if ln.strip() and not ln.startswith(("o3d-fluidsurf: warning: ", "reconstruct:", "frames:"))
    ]
    assert len(lines) == 1, err
    assert lines[0].startswith("o3d-fluidsurf: error: ") and "Traceback" not in err and "unexpected" not in err, err
    return lines[0]


def _complete(p: Path) -> bool:
    return (check_vdb_file(p) if p.suffix == ".vdb" else check_mesh_file(p)) is None


def _temporaries(d: Path) -> list[str]:
    return sorted(n for n in os.listdir(d) if ".tmp" in n)


def _cli(args: list[str], **kw: object) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "o3d_fluidsurf", *args], capture_output=True, text=True, env=env, cwd=ROOT, **kw
    )  # type: ignore[call-overload]


# ----------------------------------------------------------------------- disk full
@pytest.fixture(scope="module")
def output_sizes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    """Bytes of the VDB and of every mesh format for FRAME at DX."""
    d = tmp_path_factory.mktemp("sizes")
    sizes = {}
    for ext in MESH_EXTENSIONS:
        assert main(["reconstruct", str(FRAME), "-o", str(d / "f.vdb"), "--mesh", str(d / f"f{ext}"),
                     "--voxel-size", DX, "--no-progress"]) == 0  # fmt: skip
        sizes[ext] = (d / f"f{ext}").stat().st_size
    sizes[".vdb"] = (d / "f.vdb").stat().st_size
    return sizes


@needs_mount
@pytest.mark.parametrize("ext", MESH_EXTENSIONS)
def test_disk_full_for_every_mesh_format(
    ext: str, output_sizes: dict[str, int], capsys: pytest.CaptureFixture[str]
) -> None:
    """The VDB fits, the mesh does not: exit 4, one line naming the mesh, nothing left but what was there."""
    capsys.readouterr()
    with small_fs(output_sizes[".vdb"] + PAGE * 4 + output_sizes[ext] // 2) as d:
        (d / "earlier.txt").write_text("complete\n")
        mesh = d / f"f{ext}"
        rc = main(["reconstruct", str(FRAME), "-o", str(d / "f.vdb"), "--mesh", str(mesh), "--voxel-size", DX,
                   "--no-progress"])  # fmt: skip
        err = capsys.readouterr().err
        assert rc == 4, err
        line = _one_line(err)
        assert str(mesh) in line and ("no space left" in line or "file size limit" in line), line
        assert sorted(os.listdir(d)) == ["earlier.txt"]
        assert (d / "earlier.txt").read_text() == "complete\n"


@needs_mount
def test_disk_full_for_the_vdb(output_sizes: dict[str, int], capsys: pytest.CaptureFixture[str]) -> None:
    with small_fs(output_sizes[".vdb"] // 2) as d:
        rc = main(["reconstruct", str(FRAME), "-o", str(d / "f.vdb"), "--voxel-size", DX, "--no-progress"])
        line = _one_line(capsys.readouterr().err)
        assert rc == 4 and f"no space left writing {d / 'f.vdb'}" in line and "needed ~" in line, line
        assert os.listdir(d) == []


@pytest.mark.skipif(CAN_MOUNT, reason="the tmpfs tests above cover it")
def test_file_size_limit_in_a_subprocess(tmp_path: Path) -> None:
    """Without a tmpfs: a file-size limit fails the writes like a full disk (exit 4, one line, no file)."""
    import resource

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    for args in (["--mesh", str(tmp_path / "f.ply")], ["--mesh", str(tmp_path / "f.obj")], []):
        r = _cli(["reconstruct", str(FRAME), "-o", str(tmp_path / "f.vdb"), "--voxel-size", "0.05", "--no-progress",
                  *args], preexec_fn=limit, timeout=300)  # fmt: skip
        assert r.returncode == 4, r.stderr
        _one_line(r.stderr)
        assert [p for p in os.listdir(tmp_path) if not p.startswith("f.")] == []
        assert _temporaries(tmp_path) == []


@needs_mount
def test_sequence_disk_full_counts_the_frames_and_a_rerun_redoes_them(
    tmp_path: Path, output_sizes: dict[str, int], capsys: pytest.CaptureFixture[str]
) -> None:
    frames = [1, 2, 3, 4, 5, 6]
    src = tmp_path / "in"
    src.mkdir()
    for k in frames:
        shutil.copy(SEQ / f"fluid_{k}.bgeo", src / f"fluid_{k}.bgeo")
    per_frame = output_sizes[".vdb"] + output_sizes[".ply"]
    with small_fs(int(2.5 * per_frame)) as d:
        args = ["sequence", str(src / "fluid_{}.bgeo"), "-o", str(d / "s_{}.vdb"), "--mesh", str(d / "m_{}.ply"),
                "--voxel-size", DX, "--no-progress", "--threads", "1"]  # fmt: skip
        assert main(args) == 4
        out = capsys.readouterr()
        m = re.search(r"(\d+) done, 0 skipped \(outputs existed\), (\d+) failed", out.out)
        assert m and int(m.group(2)) >= 1 and int(m.group(1)) + int(m.group(2)) == 6, out.out
        assert "no space left writing" in out.err
        assert _temporaries(d) == [] and all(_complete(p) for p in d.iterdir())
        _resize(d, 8 * per_frame + (1 << 20))
        assert main(args) == 0
        again = capsys.readouterr().out
        assert f"{m.group(2)} done, {m.group(1)} skipped" in again, again
        assert sorted(os.listdir(d)) == sorted([f"s_{k}.vdb" for k in frames] + [f"m_{k}.ply" for k in frames])
        assert all(_complete(p) for p in d.iterdir())


@needs_mount
def test_read_only_folder_is_refused_before_the_work(capsys: pytest.CaptureFixture[str]) -> None:
    with small_fs(1 << 20, read_only=True) as d:
        t0 = time.perf_counter()
        rc = main(["reconstruct", str(FRAME), "-o", str(d / "f.vdb"), "--voxel-size", DX, "--no-progress"])
        line = _one_line(capsys.readouterr().err)
        assert rc == 4 and f"cannot write {d / 'f.vdb'}" in line and "not writable" in line
        assert time.perf_counter() - t0 < 1.0


# ------------------------------------------------------------------ concurrent runs
def test_a_second_sequence_on_the_same_folder_is_refused(tmp_path: Path) -> None:
    """Run B finds A's lock: exit 5 and one line naming A's PID; A finishes every frame, none corrupt."""
    out = tmp_path / "out"
    args = ["sequence", str(SEQ / "fluid_{}.bgeo"), "-o", str(out / "s_{}.vdb"), "--mesh", str(out / "m_{}.ply"),
            "--start", "1", "--end", "4", "--voxel-size", DX, "--no-progress", "--threads", "1"]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    a = subprocess.Popen([sys.executable, "-m", "o3d_fluidsurf", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (out / ".o3d-fluidsurf.lock").exists():
            assert a.poll() is None, a.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        b = _cli(args, timeout=120)
        assert b.returncode == 5, b.stderr
        line = _one_line(b.stderr)
        assert f"(pid {a.pid})" in line and str(out) in line
        a_out, a_err = a.communicate(timeout=300)
    finally:
        if a.poll() is None:
            a.kill()
            a.wait()
    assert a.returncode == 0, a_err
    assert sorted(os.listdir(out)) == sorted([f"s_{k}.vdb" for k in range(1, 5)] + [f"m_{k}.ply" for k in range(1, 5)])
    assert all(_complete(p) for p in out.iterdir())


# --------------------------------------------------------------------------- signals
def _interrupt_at(args: list[str], sig: int, delay: float) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-m", "o3d_fluidsurf", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)  # fmt: skip
    time.sleep(delay)
    p.send_signal(sig)
    out, err = p.communicate(timeout=120)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def _check_after_signal(d: Path, r: subprocess.CompletedProcess[str], sig: int, rerun: list[str]) -> None:
    if sig == signal.SIGKILL:
        assert r.returncode == -signal.SIGKILL or r.returncode == 0
        assert _cli(rerun, timeout=300).returncode == 0  # the next run removes what the killed one left
        assert _temporaries(d) == []
    elif r.returncode != 0:  # not finished before the signal
        assert r.returncode == 128 + sig, r.stderr
        line = _one_line(r.stderr)
        assert ("interrupted" if sig == signal.SIGINT else "terminated") in line
        assert _temporaries(d) == []
    assert all(_complete(p) for p in d.iterdir() if not p.name.startswith("."))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=["TERM", "INT", "KILL"])
def test_signals_during_reconstruct_leave_nothing_partial(tmp_path: Path, sig: int) -> None:
    rng = random.Random(sig)
    for k in range(2):
        d = tmp_path / f"run{k}"
        d.mkdir()
        args = ["reconstruct", str(FRAME), "-o", str(d / "f.vdb"), "--mesh", str(d / "f.ply"), "--voxel-size", "0.05",
                "--no-progress", "--threads", "1"]  # fmt: skip
        r = _interrupt_at(args, sig, rng.uniform(1.0, 6.0))
        _check_after_signal(d, r, sig, args)


def test_signal_during_a_sequence_removes_its_temporaries(tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = ["sequence", str(SEQ / "fluid_{}.bgeo"), "-o", str(out / "s_{}.vdb"), "--mesh", str(out / "m_{}.ply"),
            "--start", "1", "--end", "6", "--voxel-size", DX, "--no-progress", "--jobs", "2"]  # fmt: skip
    r = _interrupt_at(args, signal.SIGTERM, 6.0)
    _check_after_signal(out, r, signal.SIGTERM, args)
    time.sleep(0.5)
    assert _temporaries(out) == []


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError, IndexError):
                stat = Path(f"/proc/{entry}/stat").read_text()
                if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(entry))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
@pytest.mark.parametrize("where", [["--jobs", "2"], pytest.param(["--dask-local", "2"], marks=pytest.mark.slow)])
def test_kill_9_of_the_parent_ends_its_workers(tmp_path: Path, where: list[str]) -> None:
    out = tmp_path / "out"
    args = ["sequence", str(SEQ / "fluid_{}.bgeo"), "-o", str(out / "s_{}.vdb"), "--voxel-size", "0.03",
            "--no-progress", *where]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-m", "o3d_fluidsurf", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)  # fmt: skip
    try:
        assert p.stdout is not None
        for line in p.stdout:
            if line.startswith("running on"):
                break
        deadline = time.monotonic() + 60
        workers: list[int] = []
        while len(workers) < 2 and time.monotonic() < deadline:
            workers = [
                k for k in _children(p.pid) if "python" in Path(f"/proc/{k}/cmdline").read_text(errors="replace")
            ]
            time.sleep(0.1)
        assert len(workers) >= 2, workers
        time.sleep(1.0)  # into the frames
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "orphaned workers are still alive 10 s after their parent"
    finally:
        with contextlib.suppress(ProcessLookupError):
            p.kill()
    # and the next run removes what they left
    assert _cli([*args[:-2], "--jobs", "1"] if where[0] == "--jobs" else args, timeout=600).returncode == 0
    assert stale_temp_files(out / "s_1.vdb") == [] and _temporaries(out) == []


# ------------------------------------------------------------------------ voxel sizes
@pytest.mark.parametrize("dx", ["1e-25", "1e-100", "1e-300", "1e300", "1e6", "1e30"])
def test_absurd_voxel_sizes_get_one_line_before_any_work(
    tmp_path: Path, dx: str, capsys: pytest.CaptureFixture[str]
) -> None:
    t0 = time.perf_counter()
    rc = main(["reconstruct", str(FRAME), "-o", str(tmp_path / "f.vdb"), "--voxel-size", dx, "--no-progress"])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "--voxel-size" in line and str(FRAME) in line, line
    assert time.perf_counter() - t0 < 1.0
    assert os.listdir(tmp_path) == []


def test_sequence_refuses_an_absurd_voxel_size_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["sequence", str(SEQ / "fluid_{}.bgeo"), "-o", str(tmp_path / "s_{}.vdb"), "--voxel-size", "1e-30",
            "--no-progress"]  # fmt: skip
    assert main(args) == 2
    assert "--voxel-size" in _one_line(capsys.readouterr().err)


# --------------------------------------------------------------------------- messages
def test_messages_name_the_file_and_escape_bytes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\x00\x07\xff\x1b[31m\nend_header\n\x00\x01")
    assert main(["reconstruct", str(bad), "-o", str(tmp_path / "f.vdb"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert all(c.isprintable() for c in line) and "\x1b" not in line
    one = tmp_path / "one.npy"
    np.save(one, np.zeros((1, 3)))
    assert main(["reconstruct", str(one), "-o", str(tmp_path / "g.vdb"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(one) in line and "--voxel-size" in line and "suggest_voxel_size" not in line


def test_cuda_without_a_gpu_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    rc = main(["reconstruct", str(FRAME), "-o", str(tmp_path / "f.vdb"), "--device", "cuda", "--no-progress"])
    assert rc == 2 and "cuda" in _one_line(capsys.readouterr().err)
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------- fuzz
#: Per option: values that should work, then values that must be refused.
_VALUES = {
    "--voxel-size": (["0.05", "0.08", "0.1", "0.2"], ["0", "-1", "nan", "inf", "1e-30", "1e30", "abc", "", "5"]),
    "--iso": (["0", "0.01", "-0.02", "-1e-3"], ["1e9", "nan", "x"]),
    "--smooth-iters": (["0", "1", "3"], ["-1", "2.5", "x"]),
    "--decimate": (["10", "100", "100000"], ["0", "-5", "q"]),
    "--threads": (["1", "2"], ["0", "-1", "x"]),
    "--model": (["v1", "fast"], ["nope", "/no/such/model.pt"]),
    "--device": (["auto", "cpu"], ["gpu"]),
    "--smooth": (["field", "taubin", "laplacian"], ["x", ""]),
}
_FLAGS = ["--normals", "--check-mesh", "--no-progress", "--smooth-vdb"]
_BOXES = (
    [["-9", "-9", "-9", "9", "9", "9"], ["-0.2", "-0.2", "-0.2", "0.3", "0.3", "0.3"]],
    [["1", "1", "1", "0", "0", "0"], ["nan", "0", "0", "1", "1", "1"], ["0.2", "0.2", "0.2", "0.21", "0.21", "0.21"]],
)


def _fuzz_case(rng: random.Random, d: Path, source: Path) -> list[str]:
    bad = rng.random() < 0.5  # half the cases carry one refused value or more
    args = ["reconstruct", str(source), "-o", str(d / "f.vdb")]
    if rng.random() < 0.7:
        exts = [*MESH_EXTENSIONS] + ([".xyz", ""] if bad else [])
        args += ["--mesh", str(d / f"f{rng.choice(exts)}")]
    for opt, (good, refused) in _VALUES.items():
        if rng.random() < 0.35:
            args += [opt, rng.choice(refused if bad and rng.random() < 0.4 else good)]
    args += [f for f in _FLAGS if rng.random() < 0.3]
    for name in ("--particle-aabb", "--mesh-aabb"):
        if rng.random() < 0.15:
            lo_hi = rng.choice(_BOXES[1] if bad and rng.random() < 0.5 else _BOXES[0])
            args += [f"{name}-min", *lo_hi[:3]] + ([f"{name}-max", *lo_hi[3:]] if not bad or rng.random() < 0.8 else [])
    return args


def _fuzz(n: int, seed: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "ball.npy"
    np.save(source, ball_particles(400, 0.3))
    rng = random.Random(seed)
    codes: dict[int, int] = {}
    for k in range(n):
        d = tmp_path / f"c{k}"
        d.mkdir()
        args = _fuzz_case(rng, d, source)
        rc = main(args)
        err = capsys.readouterr().err
        codes[rc] = codes.get(rc, 0) + 1
        assert rc in (0, 2, 3), (args, rc, err)
        assert "Traceback" not in err and "unexpected" not in err, (args, err)
        assert _temporaries(d) == [], args
        if rc == 2:
            _one_line(err)
            assert os.listdir(d) == [], args
        else:
            assert all(_complete(p) for p in d.iterdir()), args
    assert codes.get(0, 0) + codes.get(3, 0) > n // 10 and codes.get(2, 0) > n // 10, codes


def test_fuzz_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Random option values: exit 0 (or 3, a failed --check-mesh) with complete files, or 2 with one line."""
    _fuzz(80, 26, tmp_path, capsys)


@pytest.mark.slow
def test_fuzz_the_command_line_500(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _fuzz(500, 2026, tmp_path, capsys)


# ------------------------------------------------------------------ acceptance (slow)
@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=["TERM", "INT", "KILL"])
def test_signals_at_20_moments_of_a_1m_reconstruct(tmp_path: Path, sig: int) -> None:
    """The acceptance: 20 random moments of a 1 M-particle reconstruct with VDB and mesh."""
    from pipelines.benchmarks.scenes import dam_break_scene

    points, dx = dam_break_scene(1_000_000)
    source = tmp_path / "million.npy"
    np.save(source, points)
    rng = random.Random(1000 + sig)
    for k in range(20):
        d = tmp_path / f"run{k}"
        d.mkdir()
        args = ["reconstruct", str(source), "-o", str(d / "f.vdb"), "--mesh", str(d / "f.ply"), "--voxel-size",
                str(dx), "--no-progress"]  # fmt: skip
        r = _interrupt_at(args, sig, rng.uniform(0.5, 25.0))
        _check_after_signal(d, r, sig, args)


def _signals_during_a_sequence(tmp_path: Path, sig: int, moments: list[float], where: list[str], end: int) -> None:
    """``sig`` at each of ``moments`` (s after the start) of a sequence of frames 1–``end``,
    then a rerun: it resumes (the killed run's complete frames skipped), and then every
    output is there, complete and valid, and no temporary is left."""
    expected = sorted([f"s_{k}.vdb" for k in range(1, end + 1)] + [f"m_{k}.ply" for k in range(1, end + 1)])
    for k, moment in enumerate(moments):
        out = tmp_path / f"run{k}"
        args = ["sequence", str(SEQ / "fluid_{}.bgeo"), "-o", str(out / "s_{}.vdb"), "--mesh", str(out / "m_{}.ply"),
                "-e", str(end), "--voxel-size", "0.05", "--no-progress", *where]  # fmt: skip
        r = _interrupt_at(args, sig, moment)
        out.mkdir(exist_ok=True)
        _check_after_signal(out, r, sig, args)
        rerun = _cli(args, timeout=300)
        assert rerun.returncode == 0, rerun.stderr
        assert sorted(os.listdir(out)) == expected, (moment, os.listdir(out))
        assert all(_complete(out / n) for n in expected)


#: ``--jobs 2`` (worker processes, each frame whole) and the default in-process pipeline.
EXECUTORS = [pytest.param(["--jobs", "2"], id="jobs2"), pytest.param([], id="pipelined")]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["TERM", "KILL"])
def test_signals_at_a_few_moments_of_a_pipelined_sequence(tmp_path: Path, sig: int) -> None:
    """The default run's variant of the 20 moments below: two moments of a pipelined
    sequence of 6 frames (start-up ~3 s, then ~1 s a frame here)."""
    rng = random.Random(3000 + sig)
    _signals_during_a_sequence(tmp_path, sig, [rng.uniform(2.0, 9.0) for _ in range(2)], ["--threads", "1"], 6)


@pytest.mark.slow
@pytest.mark.parametrize("where", EXECUTORS)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=["TERM", "INT", "KILL"])
def test_signals_at_20_moments_of_a_sequence(tmp_path: Path, sig: int, where: list[str]) -> None:
    rng = random.Random(2000 + sig)
    _signals_during_a_sequence(tmp_path, sig, [rng.uniform(0.5, 20.0) for _ in range(20)], where, 26)


@pytest.mark.parametrize(
    "setup",
    [
        "from o3d_fluidsurf.sequence.watchdog import dask_setup; dask_setup(None)",
        "import os; from o3d_fluidsurf.sequence import executors; executors._worker_init(1, os.getppid())",
    ],
    ids=["dask-preload", "process-worker"],
)
def test_worker_warnings_are_one_line_each(setup: str) -> None:
    """A worker's Python warnings read as the command line's: one escaped line, no file or source line;
    the voxel-size warnings its parent gave are not repeated."""
    code = (
        f"{setup}\nimport warnings\nfrom o3d_fluidsurf.errors import InputWarning\n"
        "warnings.warn('two\\nlines\\x1b[31m', RuntimeWarning)\nwarnings.warn('said by the parent', InputWarning)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr == "o3d-fluidsurf: warning: two lines\\x1b[31m\n", r.stderr


def test_a_worker_whose_parent_died_while_it_started_exits_at_once() -> None:
    """The parent's PID is handed down: a worker re-parented before its set-up still sees the death."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    code = f"from o3d_fluidsurf.sequence.watchdog import die_with_parent; die_with_parent({dead.pid}); import time; time.sleep(30)"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=60)
    assert r.returncode == 128 + signal.SIGKILL and time.monotonic() - t0 < 20


def test_a_signal_inside_a_compiled_call_still_reads_as_the_signal() -> None:
    """numba's dispatcher turns an exception raised by the signal handler during its call into a
    SystemError whose cause is ours: the command line still says 'terminated' and exits 143."""
    import importlib

    from o3d_fluidsurf.errors import Interrupted

    cli_main = importlib.import_module("o3d_fluidsurf.cli.main")  # the package exports main(), the function

    try:
        try:
            raise Interrupted(signal.SIGTERM)
        except Interrupted as inner:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") from inner
    except SystemError as exc:
        assert cli_main._interrupting_signal(exc) == signal.SIGTERM
    assert cli_main._interrupting_signal(SystemError("of its own")) is None
