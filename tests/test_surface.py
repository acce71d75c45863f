"""``dhmlite.surface``: the symmetric surface distance against closed forms (concentric
spheres, a plane shifted along its normal) and against a slow, obvious reference
(trimesh's closest point on every triangle, the nearest kept: brute force)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from dhmlite.errors import InputError
from dhmlite.surface import (
    BIG_QUERY,
    nearest_within,
    sample_surface,
    surface_distance,
    surface_distances,
)


def _sphere(radius):
    m = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_concentric_spheres_are_the_radii_apart():
    v, f = _sphere(40.0)
    d = surface_distance(v, f, 1.1 * v, f, n=4000)
    # true spheres: 4 mm; a flat facet of the subdivided icosahedron lies within 0.02 mm of its sphere
    assert d == pytest.approx(4.0, abs=0.03)
    assert surface_distance(v, f, v, f, n=4000) < 1e-4  # a surface from itself


def test_plane_shifted_along_its_normal():
    """Two 200 mm squares 3 mm apart, offset along the normal only: every point of either
    is 3 mm from the other (each point's foot lies inside the other square)."""
    g = np.linspace(-100, 100, 21)
    x, y = np.meshgrid(g, g)
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    k = np.arange(20 * 21).reshape(20, 21)[:, :20].ravel()
    f = np.concatenate([np.stack([k, k + 1, k + 22], 1), np.stack([k, k + 22, k + 21], 1)])
    assert surface_distance(v, f, v + [0, 0, 3.0], f, n=2000) == pytest.approx(3.0, abs=1e-4)


def _brute_distance(points, verts, faces):
    """Each point's distance to its nearest triangle, every triangle tried
    (``trimesh.triangles.closest_point`` on all point x triangle pairs)."""
    tri = np.asarray(verts, np.float64)[faces]
    P, T = len(points), len(tri)
    pairs = np.repeat(points, T, 0), np.tile(tri, (P, 1, 1))
    foot = trimesh.triangles.closest_point(pairs[1], pairs[0])
    return np.linalg.norm(foot - pairs[0], axis=1).reshape(P, T).min(1)


def _reference(va, fa, vb, fb, n, seed):
    """The definition, slowly: the same samples, brute-force distances."""
    pa, _ = sample_surface(va, fa, n, seed)
    pb, _ = sample_surface(vb, fb, n, seed + 1)
    return 0.5 * (_brute_distance(pa, vb, fb).mean() + _brute_distance(pb, va, fa).mean())


def test_against_trimesh_closest_point():
    box = trimesh.creation.box((30.0, 20.0, 12.0))
    blob = trimesh.creation.icosphere(subdivisions=2, radius=13.0)
    rng = np.random.default_rng(0)
    bv = np.asarray(blob.vertices) * [1.2, 0.8, 0.6] + rng.normal(0, 0.5, blob.vertices.shape) + [2.0, -1.0, 0.5]
    got = surface_distance(bv, blob.faces, box.vertices, box.faces, n=300, seed=3)
    want = _reference(bv, np.asarray(blob.faces), np.asarray(box.vertices), np.asarray(box.faces), 300, 3)
    assert got == pytest.approx(want, rel=1e-5)
    assert got > 0.5  # not a trivial case


def test_batched_frames_and_candidates_match_single_pairs():
    v, f = _sphere(10.0)
    truth = np.stack([v, v + [1.0, 0, 0]])
    cands = {"same": truth.copy(), "bigger": np.stack([1.2 * v, 1.2 * v + [1.0, 0, 0]])}
    out = surface_distances(cands, f, truth, f, n=500, seed=0)
    assert set(out) == {"same", "bigger"} and out["bigger"].shape == (2,)
    for name, c in cands.items():
        for i in range(2):
            assert out[name][i] == pytest.approx(surface_distance(c[i], f, truth[i], f, n=500, seed=0), rel=1e-9)
    assert out["bigger"] == pytest.approx([2.0, 2.0], abs=0.02) and out["same"].max() < 1e-4


def test_bad_input():
    v, f = _sphere(10.0)
    with pytest.raises(InputError, match="candidates"):
        surface_distances({"a": v[None].repeat(2, 0)}, f, v[None], f)
    with pytest.raises(InputError, match="n"):
        surface_distance(v, f, v, f, n=0)


@pytest.mark.parametrize("n", [300, BIG_QUERY + 1])  # one thread, and every core
def test_nearest_within_matches_the_unbounded_query_within_its_bound(n):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    data = rng.uniform(-50, 50, (5000, 3))
    points = rng.uniform(-60, 60, (n, 3))
    tree = cKDTree(data)
    d_ref, i_ref = tree.query(points)
    d, i = nearest_within(tree, points, 5.0)
    near = d_ref < 5.0
    assert 0.2 < near.mean() < 0.8  # both kinds of point are tested
    np.testing.assert_array_equal(d[near], d_ref[near])
    np.testing.assert_array_equal(i[near], i_ref[near])
    assert np.isinf(d[~near]).all() and (i[~near] == 0).all()
    # what the callers do with them: capped at the bound, the same as capping the true distance
    np.testing.assert_array_equal(np.minimum(d, 5.0), np.minimum(d_ref, 5.0))
