"""Spray data and training (issue #25): the plane and cloud kinds, their union-of-spheres target,
16-channel samples (m_c and rho_R1.5 of the 8 staggers), and a training smoke test."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from o3d_fluidsurf.engine.features import stagger_features
from o3d_fluidsurf.engine.neighbors import particle_density
from o3d_fluidsurf.model.network import FluidSDFNet
from o3d_fluidsurf.model.one_pass import FEATURE_DENSITY, FEATURE_MC, HEAD_ONE_PASS, OnePassSDFNet
from training import sparse as SP
from training._pkg import load_checkpoint, save_checkpoint
from training.dataset import BLOCK_CELLS, _samples_from_body_one_pass, generate, load_spec, load_split

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "data_specs" / "tiny_spray.yaml"


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("spray")
    generate(TINY, root, jobs=1, progress=False)
    return root


def _brute_sdf(centres: np.ndarray, x: np.ndarray, n: int = 40000) -> np.ndarray:
    """|φ| of the union of unit balls by brute force: the distance to boundary samples in no other ball
    (the spheres' samples and, densely, every intersection circle: a small exposed patch between
    three balls may hold no sphere sample but is bounded by its rim)."""
    i = np.arange(n) + 0.5
    polar, az = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    unit = np.stack([np.cos(az) * np.sin(polar), np.sin(az) * np.sin(polar), np.cos(polar)], -1)
    parts = [c + unit for c in centres]
    ang = np.linspace(0.0, 2.0 * np.pi, 20000, endpoint=False)
    for a in range(len(centres)):
        for b in range(a + 1, len(centres)):
            u = centres[b] - centres[a]
            d = float(np.linalg.norm(u))
            if d >= 2.0:
                continue
            u /= d
            e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(u, e1)
            rim = math.sqrt(1.0 - 0.25 * d * d)
            parts.append(centres[a] + 0.5 * d * u + rim * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2))
    bnd = np.concatenate(parts)
    bnd = bnd[cKDTree(centres).query(bnd)[0] >= 1 - 1e-9]
    return cKDTree(bnd).query(x)[0]


def test_union_target_on_the_axis_between_overlapping_balls_is_the_brute_force_distance():
    # a droplet's particles are 0.7–1.1Δx apart: on the segment between two overlapping balls
    # the nearest boundary point is on the rim (any point of it: the direction is degenerate
    # there) or, where a third ball covers the rim, a corner; brute force decides
    rng = np.random.default_rng(3)
    pts, body = SP.sample_sparse(rng, "cloud", (1.0, 2.0), (3, 6), droplets=(1, 1), droplet_size=(8, 8))
    assert pts.shape[0] == 8
    pairs = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.linalg.norm(pts[i] - pts[j]) < 2.0]
    assert len(pairs) >= 7
    t = np.linspace(0.05, 0.95, 7)
    x = np.concatenate([pts[i] + t[:, None] * (pts[j] - pts[i]) for i, j in pairs])
    phi = body.sdf(x)
    brute = _brute_sdf(pts, x)
    cover = 2.0 * math.sqrt(4 * math.pi / 40000)
    assert (phi < 0).all()
    assert np.all(np.abs(phi) <= brute + 1e-9) and np.all(brute <= np.abs(phi) + cover)
    # the two-ball case exactly: the neck of balls 1.5 apart is sqrt(1 − 0.75²) deep at its centre
    two = SP.SphereUnion([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]], 1.0)
    assert two.sdf(np.array([[0.75, 0.0, 0.0]]))[0] == pytest.approx(-math.sqrt(1 - 0.75**2))
    assert two.sdf(np.array([[0.3, 0.0, 0.0]]))[0] == pytest.approx(-math.sqrt(0.45**2 + 1 - 0.75**2))


def test_planes_and_clouds_have_their_spacings():
    rng = np.random.default_rng(4)
    for _ in range(10):
        pts, _body = SP.sample_sparse(rng, "plane", (2.0, 3.0), (3, 6), plane_size=(3, 5), jitter=0.1)
        assert 9 <= pts.shape[0] <= 25 and round(math.sqrt(pts.shape[0])) ** 2 == pts.shape[0]
        centred = pts - pts.mean(axis=0)
        assert np.linalg.svd(centred, compute_uv=False)[2] < 0.2 * math.sqrt(pts.shape[0])  # flat
        d = cKDTree(pts).query(pts, k=2)[0][:, 1]
        assert d.min() >= 0.8 * 2.0 - 1e-9 and d.max() <= 1.2 * 3.0 + 1e-9
    for _ in range(10):
        pts, body = SP.sample_sparse(
            rng, "cloud", (2.0, 4.0), (3, 6), droplets=(3, 5), droplet_size=(1, 20), droplet_spacing=(0.7, 1.1)
        )
        assert 3 <= pts.shape[0] <= 100
        d = cKDTree(pts).query(pts, k=2)[0][:, 1]
        assert d.min() >= 0.7 - 1e-9  # within a droplet; droplets are ≥ 2Δx apart
        assert isinstance(body, SP.SphereUnion) and body.radius == 1.0


def test_spray_samples_are_the_engines_16_channels():
    rng = np.random.default_rng(5)
    pts, body = SP.sample_sparse(rng, "cloud", (1.0, 5.0), (3, 6), droplets=(4, 4))
    spec = load_spec(TINY)
    assert spec.features == (FEATURE_MC, FEATURE_DENSITY)
    got = _samples_from_body_one_pass(spec, rng, pts, body, None, 5)
    assert got is not None
    feats, targets, centres = got
    assert feats.shape == (len(centres), 16, 10, 10, 10) and targets.shape == (len(centres), 216)
    whole = stagger_features(pts, 1.0 / particle_density(pts), density=True)
    np.testing.assert_array_equal(feats, whole.gather_channels(centres - BLOCK_CELLS // 2, BLOCK_CELLS))
    assert feats[:, 8:].max() > 0.3  # the density channel is there


def test_spec_features_are_checked(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY.read_text().replace("features: [m_c, rho_R1.5]", "features: [m_c, count]"))
    with pytest.raises(ValueError, match="features must be one of"):
        load_spec(bad)
    flat = tmp_path / "flat.yaml"
    flat.write_text(TINY.read_text().replace("one_pass: true", "one_pass: false"))
    with pytest.raises(ValueError, match="need a one-pass spec"):
        load_spec(flat)


def test_widened_init_starts_from_the_8_input_model_exactly():
    from training.train import widened_state

    torch.manual_seed(0)
    small = OnePassSDFNet(8, (4, 8, 8, 16), (16, 8))
    wide = OnePassSDFNet(16, (4, 8, 8, 16), (16, 8), (FEATURE_MC, FEATURE_DENSITY))
    wide.load_state_dict(widened_state(small, wide))
    x = torch.rand(4, 16, 8, 8, 8)
    torch.testing.assert_close(wide(x), small(x[:, :8]), atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="widens"):
        widened_state(FluidSDFNet((4, 8, 8, 16), (16, 8)), wide)


def test_spray_training_smoke_loss_goes_down(tiny_data, tmp_path):
    from training.train import train

    torch.manual_seed(0)
    init = save_checkpoint(OnePassSDFNet(8, (4, 8, 8, 16), (16, 8)), tmp_path / "init.pt")
    spec = load_spec(TINY)
    x, _ = load_split(tiny_data, spec, "train", 16)
    assert x.shape == (128, 16, 10, 10, 10)
    path = train(
        str(TINY),
        data_root=str(tiny_data),
        out=str(tmp_path / "run"),
        epochs=40,
        batch=32,
        lr=3e-3,
        channels=(4, 8, 8, 16),
        hidden=(16, 8),
        generate_missing=False,
        progress=False,
        max_steps=100,
        inputs=16,
        threads=1,
        init=str(init),
    )
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert hist[-1]["train_data"] < 0.5 * hist[0]["train_data"]
    model, meta = load_checkpoint(path, HEAD_ONE_PASS)
    assert isinstance(model, OnePassSDFNet) and model.inputs == 16
    assert model.features == (FEATURE_MC, FEATURE_DENSITY) and meta["features"] == [FEATURE_MC, FEATURE_DENSITY]
    assert model.conv0.weight[:, 8:].abs().max() > 0  # the density channels were trained
