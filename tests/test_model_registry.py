"""Model selection (issue #16): shipped names, paths, modules and the errors for bad ones."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import o3d_fluidsurf as fs
from o3d_fluidsurf.cli import main
from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.model import registry
from o3d_fluidsurf.model.checkpoints import default_model_path, load_model, save_checkpoint
from o3d_fluidsurf.model.network import FluidSDFNet
from o3d_fluidsurf.model.one_pass import OnePassSDFNet, head_of

DATA = Path(__file__).parent / "data"
VTK_125 = DATA / "free_particles_125_particles.vtk"


def _shipped_present() -> bool:
    return all((registry.weights_dir() / e.file).is_file() for e in registry.MODELS.values())


needs_weights = pytest.mark.skipif(not _shipped_present(), reason="shipped weights not present")


# ------------------------------------------------------------------ the table itself
def test_registry_is_consistent():
    assert registry.DEFAULT in registry.MODELS
    assert "v1" in registry.MODELS, "today's model stays available as v1"
    for alias in ("reference", "fast"):
        assert registry.ALIASES[alias] in registry.MODELS
    for name, e in registry.MODELS.items():
        assert e.name == name and e.file.endswith(".pt") and "/" not in e.file
        assert len(e.sha256) == 64 and e.description
    assert set(registry.names()) >= {"v1", "reference", "fast", "default"}


@needs_weights
def test_every_shipped_file_matches_its_entry():
    for e in registry.MODELS.values():
        path = registry.weights_dir() / e.file
        assert hashlib.sha256(path.read_bytes()).hexdigest() == e.sha256, e.name
        net, meta = fs.load_checkpoint(path, None)
        assert tuple(net.channels) == e.channels and tuple(net.hidden) == e.hidden, e.name
        assert meta.get("head", "stagger") == e.head == head_of(net), e.name
        assert path.stat().st_size < 5 * 1024**2


@needs_weights
def test_shipped_one_pass_members_load_by_their_head():
    """The one-pass members (issue #24) are found by name; a caller of the staggered head
    gets one ModelError naming both heads, the engine (any head) gets the network."""
    one_pass = [e for e in registry.MODELS.values() if e.head != "stagger"]
    assert {e.name for e in one_pass} >= {"onepass-reference", "onepass-half"}
    assert registry.MODELS[registry.DEFAULT].head == "stagger"
    for e in one_pass:
        net = load_model(e.name, None)
        assert isinstance(net, OnePassSDFNet) and head_of(net) == e.head and not net.training
        with pytest.raises(ModelError, match="stagger") as err:
            load_model(e.name)
        assert e.head in str(err.value)


def test_registry_imports_no_torch():
    """The CLI lists the names in --help: the registry must not pull in torch."""
    import subprocess
    import sys

    code = "import sys, o3d_fluidsurf.model.registry as r; r.choices_text(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


# ------------------------------------------------------------------ resolving names
@needs_weights
@pytest.mark.parametrize("name", ["v1", "reference", "fast", "default", None])
def test_names_load_the_registered_file(name):
    net = load_model(name)
    target = registry.entry("default" if name is None else name)
    assert isinstance(net, FluidSDFNet) and not net.training
    ref, _ = fs.load_checkpoint(registry.weights_dir() / target.file)
    for a, b in zip(net.state_dict().values(), ref.state_dict().values()):
        assert torch.equal(a, b)


@needs_weights
def test_default_path_is_the_default_member():
    assert default_model_path() == registry.weights_dir() / registry.MODELS[registry.DEFAULT].file


@needs_weights
def test_shipped_loads_are_independent_copies():
    a, b = load_model("v1"), load_model("v1")
    assert a is not b
    with torch.no_grad():
        next(a.parameters()).add_(1.0)
    assert not torch.equal(next(a.parameters()), next(load_model("v1").parameters()))


def test_module_and_path_pass_through(tmp_path, random_model):
    assert load_model(random_model) is random_model
    path = save_checkpoint(random_model, tmp_path / "mine.pt")
    for given in (path, str(path)):
        net = load_model(given)
        assert torch.equal(next(net.parameters()), next(random_model.parameters()))


# ------------------------------------------------------------------ bad input
def _assert_names_choices(msg: str) -> None:
    for n in ("v1", "reference", "fast"):
        assert n in msg, msg
    assert "\n" not in msg


def test_unknown_name_names_the_choices():
    with pytest.raises(ModelError) as err:
        load_model("fastest")
    assert "'fastest'" in str(err.value)
    _assert_names_choices(str(err.value))


def test_missing_file_names_the_choices(tmp_path):
    with pytest.raises(ModelError) as err:
        load_model(tmp_path / "none.pt")
    assert "none.pt" in str(err.value)
    _assert_names_choices(str(err.value))


def test_corrupt_file_names_the_choices(tmp_path):
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"\x80\x04 not a torch file at all" * 10)
    with pytest.raises(ModelError) as err:
        load_model(bad)
    assert "corrupt.pt" in str(err.value)
    _assert_names_choices(str(err.value))


def test_truncated_checkpoint_is_refused(tmp_path, random_model):
    path = save_checkpoint(random_model, tmp_path / "cut.pt")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ModelError):
        load_model(path)


def test_foreign_file_names_the_choices(tmp_path):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(3)}}, foreign)  # a torch file, not ours
    with pytest.raises(ModelError) as err:
        load_model(foreign)
    assert "not an o3d_fluidsurf model file" in str(err.value)
    _assert_names_choices(str(err.value))


def test_wrong_type_is_a_model_error():
    with pytest.raises(ModelError) as err:
        load_model(3)  # type: ignore[arg-type]
    _assert_names_choices(str(err.value))


def test_altered_shipped_file_is_refused(tmp_path, monkeypatch, random_model):
    """A shipped file that does not match its sha256 (a damaged install) is refused, not used."""
    save_checkpoint(random_model, tmp_path / registry.MODELS["v1"].file)
    monkeypatch.setattr(registry, "weights_dir", lambda: tmp_path)
    with pytest.raises(ModelError, match="sha256"):
        load_model("v1")


def test_missing_shipped_file(tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "weights_dir", lambda: tmp_path)
    with pytest.raises(ModelError, match="missing"):
        load_model(None)


# ------------------------------------------------------------------ reconstruct and sequence
@needs_weights
def test_reconstruct_by_name_equals_by_module():
    pts = np.random.default_rng(0).uniform(0.0, 0.1, (60, 3))
    a = fs.reconstruct(pts, 0.02, model="fast", progress=False)
    b = fs.reconstruct(pts, 0.02, model=load_model(registry.ALIASES["fast"]), progress=False)
    assert np.array_equal(a.grid.data, b.grid.data)


def test_reconstruct_unknown_name():
    with pytest.raises(ModelError, match="unknown model"):
        fs.reconstruct(np.zeros((3, 3)), 0.02, model="nope")


def test_sequence_refuses_bad_models_before_any_frame(tmp_path):
    frames = [np.zeros((4, 3)), np.ones((4, 3))]
    out = tmp_path / "o_{}.vdb"
    for bad in ("nope", tmp_path / "none.pt"):
        with pytest.raises(ModelError):
            list(fs.reconstruct_sequence(frames, 0.05, model=bad, vdb=str(out)))
    foreign = tmp_path / "foreign.pt"
    torch.save([1, 2, 3], foreign)
    with pytest.raises(ModelError, match="not an o3d_fluidsurf model file"):
        list(fs.reconstruct_sequence(frames, 0.05, model=foreign, vdb=str(out)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["foreign.pt"]


@needs_weights
def test_sequence_model_ref_resolves_names():
    from o3d_fluidsurf.sequence.executors import ModelRef

    ref = ModelRef.of("reference")
    target = registry.weights_dir() / registry.entry("reference").file
    assert ref.path == os.path.abspath(target)
    assert isinstance(ref.load(), FluidSDFNet)


# ------------------------------------------------------------------ command line
@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("O3D_FLUIDSURF_DEBUG", raising=False)
    return tmp_path


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_cli_help_lists_the_names(capsys):
    assert main(["reconstruct", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    for n in registry.names():
        assert n in out
    assert "NAME|PATH" in out


@pytest.mark.parametrize("cmd", ["reconstruct", "sequence"])
def test_cli_unknown_name_is_one_line_exit_2_nothing_written(in_tmp, capsys, cmd):
    if cmd == "reconstruct":
        argv = ["reconstruct", str(VTK_125), "--model", "fastest", "--no-progress", "--mesh", "o.ply"]
    else:
        import shutil

        for k in (1, 2):
            shutil.copy(VTK_125, in_tmp / f"p_{k}.vtk")
        argv = ["sequence", "p_{}.vtk", "-o", "out_{}.vdb", "--model", "fastest", "--no-progress"]
    before = sorted(os.listdir(in_tmp))
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert "fastest" in line
    _assert_names_choices(line)
    assert sorted(os.listdir(in_tmp)) == before


@pytest.mark.parametrize("kind", ["missing", "corrupt", "foreign"])
def test_cli_bad_model_file_is_one_line_exit_2(in_tmp, capsys, kind):
    path = in_tmp / "m.pt"
    if kind == "corrupt":
        path.write_bytes(b"garbage" * 20)
    elif kind == "foreign":
        torch.save({"hello": 1}, path)
    before = sorted(os.listdir(in_tmp))
    assert main(["reconstruct", str(VTK_125), "--model", str(path), "--no-progress", "--mesh", "o.ply"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "m.pt" in line
    _assert_names_choices(line)
    assert sorted(os.listdir(in_tmp)) == before


@needs_weights
def test_cli_reconstruct_by_name(in_tmp, capsys):
    assert main(["reconstruct", str(VTK_125), "-o", "o.vdb", "--model", "fast", "--threads", "1", "--no-progress"]) == 0
    assert (in_tmp / "o.vdb").stat().st_size > 0
