"""The in-process sequence pipeline (issue 23, part 3): frame i+1 read while frame i
reconstructs and frame i−1 is written, one frame per stage, the sequential path's files."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import o3d_fluidsurf as fs
import o3d_fluidsurf.sequence.pipeline as pipeline_mod
from o3d_fluidsurf.cli import main
from o3d_fluidsurf.errors import InputTypeError
from o3d_fluidsurf.formats.vdb_read import read_vdb, read_vdb_grid
from o3d_fluidsurf.sequence.run import reconstruct_sequence
from tests.conftest import ball_particles

ROOT = Path(__file__).resolve().parents[1]
SEQ = ROOT / "tests" / "data" / "sequence_dam_break_2431_particles"
DX = 0.1  # coarse: a frame of the 2,431-particle dam break takes about half a second


# ------------------------------------------------------------ the schedule, with fake stages
class _Recorder:
    """Fake stages that log (stage, frame, start/end) and can wait for another stage's event."""

    def __init__(self, waits: dict[tuple[str, int], tuple[str, int]] | None = None) -> None:
        self.log: list[tuple[str, int, str]] = []
        self.lock = threading.Condition()
        self.waits = waits or {}

    def _event(self, stage: str, k: int, what: str) -> None:
        with self.lock:
            self.log.append((stage, k, what))
            self.lock.notify_all()

    def _stage(self, stage: str, k: int) -> None:
        self._event(stage, k, "start")
        want = self.waits.get((stage, k))
        if want is not None:  # e.g. the write of frame 0 waits for the read of frame 2 to start
            with self.lock:
                ok = self.lock.wait_for(lambda: (*want, "start") in self.log, timeout=10)
            assert ok, f"{stage} of frame {k} waited in vain for {want}"
        self._event(stage, k, "end")

    def read(self, task):
        self._stage("read", task.frame.index)
        return pipeline_mod.FrameData(np.zeros((5, 3)), None, 0.0)

    def reconstruct(self, task, data, threads, *, quiet=True):
        self._stage("reconstruct", task.frame.index)
        return _FakeSurface()

    def write(self, task, data, surface):
        self._stage("write", task.frame.index)
        if task.frame.index == 2:
            raise OSError(28, "No space left on device", "/nowhere/s_2.vdb")
        return []


class _FakeSurface:
    stats: dict = {}


def _tasks(n: int):
    from o3d_fluidsurf.sequence.frames import Frame
    from o3d_fluidsurf.sequence.stages import FrameTask, ModelRef

    return [
        FrameTask(
            Frame(k, k, str(k), np.zeros((5, 3))),
            0.1,
            fs.ReconstructionParams(),
            ModelRef("shipped"),
            "cpu",
            1,
            None,
            None,
            (),
            False,
        )  # fmt: skip
        for k in range(n)
    ]


def _patch(monkeypatch: pytest.MonkeyPatch, rec: _Recorder) -> None:
    monkeypatch.setattr(pipeline_mod, "read_stage", rec.read)
    monkeypatch.setattr(pipeline_mod, "reconstruct_stage", rec.reconstruct)
    monkeypatch.setattr(pipeline_mod, "write_stage", rec.write)


def test_the_stages_overlap(monkeypatch):
    """Frame k−1's write waits for frame k+1's read and frame k's reconstruction to start:
    a schedule that ran them one after the other would time out here."""
    waits = {}
    for k in range(4):
        waits[("write", k)] = ("read", k + 2)
        waits[("reconstruct", k + 1)] = ("write", k)
    rec = _Recorder({w: v for w, v in waits.items() if v[1] < 6})
    _patch(monkeypatch, rec)
    results = list(pipeline_mod.pipelined_results(_tasks(6), lambda t: 1))
    assert [r.index for r in results] == list(range(6))
    assert [r.status for r in results] == ["done", "done", "failed", "done", "done", "done"]
    assert "No space left" in results[2].message


def test_at_most_one_frame_in_each_stage(monkeypatch):
    """Between a frame's read starting and its write ending, at most two other frames are
    alive: the bound on memory."""
    rec = _Recorder()
    _patch(monkeypatch, rec)
    results = list(pipeline_mod.pipelined_results(_tasks(7), lambda t: 1))
    assert len(results) == 7
    alive: set[int] = set()
    most = 0
    per_stage: dict[str, set[int]] = {"read": set(), "reconstruct": set(), "write": set()}
    for stage, k, what in rec.log:
        if what == "start":
            per_stage[stage].add(k)
            assert len(per_stage[stage]) == 1, rec.log
            if stage == "read":
                alive.add(k)
        else:
            per_stage[stage].discard(k)
            if stage == "write":
                alive.discard(k)
        most = max(most, len(alive))
    assert most <= 3
    # a frame's read never starts before the frame two before it has left the reconstruct stage
    order = rec.log
    for k in range(2, 7):
        assert order.index(("read", k, "start")) > order.index(("reconstruct", k - 2, "end"))


def test_a_failed_read_or_reconstruction_is_that_frame_only(monkeypatch):
    rec = _Recorder()

    def read(task):
        if task.frame.index == 1:
            raise ValueError("unreadable")
        return rec.read(task)

    def reconstruct(task, data, threads, *, quiet=True):
        if task.frame.index == 3:
            raise RuntimeError("the network broke")
        return rec.reconstruct(task, data, threads)

    _patch(monkeypatch, rec)
    monkeypatch.setattr(pipeline_mod, "read_stage", read)
    monkeypatch.setattr(pipeline_mod, "reconstruct_stage", reconstruct)
    results = list(pipeline_mod.pipelined_results(_tasks(5), lambda t: 1))
    assert [r.status for r in results] == ["done", "failed", "failed", "failed", "done"]
    assert "unreadable" in results[1].message and "the network broke" in results[3].message


def test_closing_early_starts_no_further_stage(monkeypatch):
    rec = _Recorder()
    _patch(monkeypatch, rec)
    results = pipeline_mod.pipelined_results(_tasks(8), lambda t: 1)
    assert next(results).index == 0
    results.close()
    time.sleep(0.3)
    started = {k for s, k, w in rec.log if w == "start"}
    assert max(started) <= 2, rec.log  # frame 0 written, 1 reconstructing, 2 reading: nothing after


def test_the_reconstruct_threads_input_warnings_are_dropped_others_kept():
    import warnings

    from o3d_fluidsurf.errors import InputWarning

    shown: list[str] = []
    before = warnings.showwarning
    warnings.showwarning = lambda m, c, *a, **k: shown.append(f"{c.__name__}: {m}")
    try:
        quiet = threading.Thread(target=lambda: warnings.showwarning("dropped", InputWarning, "f.py", 1))
        with pipeline_mod._quiet_input_warnings(quiet):
            warnings.showwarning("here", InputWarning, "f.py", 1)
            warnings.showwarning("kept", UserWarning, "f.py", 1)
            quiet.start()
            quiet.join()
            other = threading.Thread(target=lambda: warnings.showwarning("there", InputWarning, "f.py", 1))
            other.start()
            other.join()
        restored = warnings.showwarning
    finally:
        warnings.showwarning = before
    assert shown == ["InputWarning: here", "UserWarning: kept", "InputWarning: there"]
    assert restored is not before and restored.__name__ == "<lambda>"


# --------------------------------------------------------------- real frames: the same files
def _grids(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    ls = read_vdb(path)
    out = {"surface": (np.asarray(ls.grid.keys), np.asarray(ls.grid.data))}
    for name in ("vel", "density"):
        try:
            ijk, values, _h = read_vdb_grid(path, name)
        except Exception:
            continue
        out[name] = (ijk, values)
    return out


def test_pipelined_equals_sequential(tmp_path, random_model):
    """VDB grids (level set and attribute grids) and mesh vertices, faces and vertex
    attributes: the same with and without the pipeline, bit for bit."""
    import open3d as o3d

    runs = {}
    for pipelined in (True, False):
        out = tmp_path / ("pipe" if pipelined else "seq")
        results = list(
            reconstruct_sequence(
                [SEQ / f"fluid_{k}.bgeo" for k in range(1, 6)],
                DX,
                model=random_model,
                threads=1,
                vdb=out / "s_{}.vdb",
                mesh=out / "m_{}.ply",
                attributes=("velocity",),
                mesh_options=fs.MeshOptions(normals=True),
                keep_surfaces=False,
                pipelined=pipelined,
            )
        )
        assert [r.status for r in results] == ["done"] * 5
        runs[pipelined] = out
    for k in range(5):
        a, b = _grids(runs[True] / f"s_{k}.vdb"), _grids(runs[False] / f"s_{k}.vdb")
        assert sorted(a) == sorted(b) and "vel" in a
        for name in a:
            for x, y in zip(a[name], b[name]):
                assert x.tobytes() == y.tobytes(), (k, name)
        ma = o3d.io.read_triangle_mesh(str(runs[True] / f"m_{k}.ply"))
        mb = o3d.io.read_triangle_mesh(str(runs[False] / f"m_{k}.ply"))
        assert len(ma.triangles) > 100
        np.testing.assert_array_equal(np.asarray(ma.vertices), np.asarray(mb.vertices))
        np.testing.assert_array_equal(np.asarray(ma.triangles), np.asarray(mb.triangles))
        assert (runs[True] / f"m_{k}.ply").read_bytes() == (runs[False] / f"m_{k}.ply").read_bytes()


def test_pipelined_keeps_skipped_and_failed_frames_in_order(tmp_path, capsys, random_model):
    src = tmp_path / "in"
    src.mkdir()
    for k in range(1, 6):
        (src / f"fluid_{k}.bgeo").write_bytes((SEQ / f"fluid_{k}.bgeo").read_bytes())
    raw = (src / "fluid_4.bgeo").read_bytes()
    (src / "fluid_4.bgeo").write_bytes(raw[: len(raw) // 2])
    out = tmp_path / "out"
    args = ["sequence", str(src / "fluid_{}.bgeo"), "-o", str(out / "s_{}.vdb"), "--voxel-size", str(DX),
            "--no-progress", "--threads", "1"]  # fmt: skip
    assert main([*args, "-e", "2"]) == 0
    capsys.readouterr()
    (out / "s_1.vdb").unlink()
    assert main(args) == 1
    text = capsys.readouterr().out
    got = re.findall(r"^frame (\d+): (\S+)", text, re.MULTILINE)
    assert got == [("1", "2,431"), ("2", "skipped,"), ("3", "2,431"), ("4", "FAILED"), ("5", "2,431")], text
    assert sorted(p.name for p in out.iterdir()) == ["s_1.vdb", "s_2.vdb", "s_3.vdb", "s_5.vdb"]


def test_arrays_through_the_pipeline(random_model):
    a = ball_particles(800, 0.3, seed=1)
    b = ball_particles(900, 0.25, centre=(0.1, 0, 0), seed=2)
    got = list(reconstruct_sequence([a, b], 0.06, model=random_model, threads=1))
    ref = list(reconstruct_sequence([a, b], 0.06, model=random_model, threads=1, pipelined=False))
    for r, s in zip(got, ref):
        assert r.status == s.status == "done" and r.particles == s.particles
        np.testing.assert_array_equal(r.surface.to_dense()[0], s.surface.to_dense()[0])
    with pytest.raises(InputTypeError, match="pipelined"):
        reconstruct_sequence([a], 0.06, pipelined="yes")  # type: ignore[arg-type]


def test_a_signal_inside_an_import_interrupts_the_run_not_the_frame(monkeypatch):
    """SIGTERM while the first frame's write imports open3d came out of pybind11 as
    ``ImportError: initialization failed`` (its cause our Interrupted): every frame then
    "failed" and the run exited 1. Both paths now end the run as interrupted."""
    import signal

    from o3d_fluidsurf.errors import Interrupted
    from o3d_fluidsurf.sequence import executors

    def write(task, data, surface):
        try:
            raise Interrupted(signal.SIGTERM)
        except Interrupted as inner:
            raise ImportError("initialization failed") from inner

    rec = _Recorder()
    _patch(monkeypatch, rec)
    monkeypatch.setattr(pipeline_mod, "write_stage", write)
    with pytest.raises(Interrupted) as got:
        list(pipeline_mod.pipelined_results(_tasks(3), lambda t: 1))
    assert got.value.signum == signal.SIGTERM
    monkeypatch.setattr(executors, "read_stage", rec.read)
    monkeypatch.setattr(executors, "reconstruct_stage", rec.reconstruct)
    monkeypatch.setattr(executors, "write_stage", write)
    with pytest.raises(Interrupted):
        executors.process_frame(_tasks(1)[0])
    # an ImportError of its own is a failed frame
    monkeypatch.setattr(executors, "write_stage", lambda *a: (_ for _ in ()).throw(ImportError("no module x")))
    assert executors.process_frame(_tasks(1)[0]).status == "failed"
