"""The shipped model on small analytic shapes (regression gates; the full figures are
in training/MODEL_CARD.md, from ``python -m training.evaluate``)."""

from __future__ import annotations

import numpy as np
import pytest

import o3d_fluidsurf as fs

DX = 0.05


@pytest.fixture(scope="module")
def model(shipped_model_path):
    return fs.load_model(shipped_model_path)


def test_shipped_model_metadata(shipped_model_path):
    net, meta = fs.load_checkpoint(shipped_model_path)
    assert meta["spec"] and len(meta["spec_sha256"]) == 64 and meta["epochs"] >= 1
    assert shipped_model_path.stat().st_size < 5 * 1024**2
    assert list(net.channels) == meta["channels"]


def test_sphere_is_closed_and_on_the_true_surface(model):
    from training.sampling import sample_particles
    from training.shapes import Sphere

    shape = Sphere(np.array([0.011, -0.007, 0.003]), 0.4)  # 8 cells
    pts = sample_particles(shape, DX, 2.0, np.random.default_rng(123))
    mesh = fs.reconstruct(pts, DX, model=model).to_mesh()
    assert mesh.is_watertight() and mesh.is_edge_manifold() and mesh.is_vertex_manifold()
    d = shape.sdf(np.asarray(mesh.vertices)) / DX
    assert abs(d.mean()) < 0.25 and d.std() < 0.2, (d.mean(), d.std())


def test_isolated_particles_merge_only_when_close(model):
    def components(gap):
        mesh = fs.reconstruct(np.array([[0.0, 0.0, 0.0], [gap * DX, 0.0, 0.0]]), DX, model=model).to_mesh()
        labels, _, _ = mesh.cluster_connected_triangles()
        return len(set(np.asarray(labels).tolist())), mesh

    one, mesh = components(1.5)
    assert one == 1 and mesh.is_watertight()
    assert components(6.0)[0] == 2
