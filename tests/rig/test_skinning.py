import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.rig.skinning import compute_weights, keep_largest, point_segment_distance


def tube(length=40.0, radius=5.0, rings=41, n=24):
    """An open tube along x whose rings are staggered, so every triangle is acute."""
    x = np.linspace(0, length, rings)
    k = np.arange(n)
    ang = 2 * np.pi * (k[None] + 0.5 * (np.arange(rings)[:, None] % 2)) / n
    v = np.stack([np.broadcast_to(x[:, None], ang.shape), radius * np.cos(ang), radius * np.sin(ang)], -1).reshape(-1, 3)
    f = []
    for r in range(rings - 1):  # slow, obvious construction of a test mesh
        for i in range(n):
            a, b = r * n + i, r * n + (i + 1) % n
            c, d = (r + 1) * n + i, (r + 1) * n + (i + 1) % n
            if r % 2 == 0:
                f += [(a, b, c), (b, d, c)]
            else:
                f += [(a, b, d), (a, d, c)]
    return v, np.array(f)


def reference_weights(v, f, joints, parents):
    """Bone heat by a dense solve, the cotangent Laplacian and Voronoi areas assembled by a
    loop over triangles (Meyer et al. 2003, acute triangles)."""
    V = len(v)
    L = np.zeros((V, V))
    area = np.zeros(V)
    for tri in f:
        for k in range(3):
            i, j, o = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            u, w = v[i] - v[o], v[j] - v[o]
            cot = u @ w / np.linalg.norm(np.cross(u, w))
            L[i, j] += 0.5 * cot
            L[j, i] += 0.5 * cot
            area[i] += np.sum((v[i] - v[j]) ** 2) * cot / 8
            area[j] += np.sum((v[i] - v[j]) ** 2) * cot / 8
    L -= np.diag(L.sum(1))
    child = [c for c in range(len(parents)) if parents[c] >= 0]
    d = np.full((V, len(parents)), np.inf)
    for c in child:
        a, b = joints[parents[c]], joints[c]
        t = np.clip((v - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        d[:, parents[c]] = np.minimum(d[:, parents[c]], np.linalg.norm(v - a - t[:, None] * (b - a), axis=1))
    dmin = d.min(1)
    P = (d <= dmin[:, None] * 1.01 + 1e-9).astype(float)
    P /= P.sum(1, keepdims=True)
    MH = np.diag(area / dmin**2)
    W = np.linalg.solve(-L + MH, MH @ P)
    return W / W.sum(1, keepdims=True)


def test_bone_heat_matches_a_dense_reference():
    v, f = tube()
    joints = np.array([[0.0, 0, 0], [20.0, 0, 0], [40.0, 0, 0]])
    parents = np.array([-1, 0, 1])
    w = compute_weights(v, f, joints, parents, max_influences=3, heat=1.0)
    ref = reference_weights(v, f, joints, parents)
    assert np.abs(w - ref).max() < 1e-6
    # a smooth transition, symmetric about the joint, half and half at it
    x = v[:, 0]
    mid = np.abs(x - 20) < 1e-9
    assert np.allclose(w[mid, 0], 0.5, atol=0.02)
    prof = np.array([w[np.isclose(x, xi), 0].mean() for xi in np.unique(x)])
    assert np.all(np.diff(prof) <= 1e-9)  # monotone along the tube
    assert prof[0] > 0.95 and prof[-1] < 0.05
    assert np.all(w[:, 2] == 0)  # the tip joint owns no bone


def test_keep_largest():
    w = np.array([[0.1, 0.2, 0.3, 0.4, 0.0], [0.5, 0.5, 0.0, 0.0, 0.0]])
    k = keep_largest(w, 2)
    assert np.allclose(k, [[0, 0, 3 / 7, 4 / 7, 0], [0.5, 0.5, 0, 0, 0]])


def test_point_segment_distance_closed_form():
    d = point_segment_distance(np.array([[0.0, 3, 0], [-4.0, 3, 0], [12, 0, 0]]),
                               np.array([[0.0, 0, 0]]), np.array([[10.0, 0, 0]]))
    assert np.allclose(d[:, 0], [3, 5, 2])


def test_compute_weights_rejects_bad_input():
    v, f = tube(rings=5, n=8)
    joints = np.array([[0.0, 0, 0], [20.0, 0, 0]])
    with pytest.raises(InputError, match="faces"):
        compute_weights(v, f + 1000, joints, [-1, 0])
    with pytest.raises(InputError, match="parents"):
        compute_weights(v, f, joints, [-1, 0, 1])
    with pytest.raises(InputError, match="max_influences"):
        compute_weights(v, f, joints, [-1, 0], max_influences=0)
