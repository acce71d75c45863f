"""Scan/mesh IO through trimesh: every format round-trips with vertex order kept."""

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.io import load_mesh, save_mesh


@pytest.fixture
def mesh():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(m.vertices))  # a vertex order no writer would choose
    inv = np.argsort(perm)
    return np.asarray(m.vertices)[perm], inv[np.asarray(m.faces)]


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".stl", ".glb"])
def test_round_trip(tmp_path, mesh, suffix):
    verts, faces = mesh
    save_mesh(tmp_path / f"m{suffix}", verts, faces)
    v2, f2 = load_mesh(tmp_path / f"m{suffix}")
    if suffix == ".stl":  # STL stores triangle soups: compare the triangles' corners
        np.testing.assert_allclose(v2[f2], verts[faces], atol=1e-4)
        return
    tol = 1e-5 if suffix in (".glb",) else 1e-6  # GLB stores float32
    np.testing.assert_allclose(v2, verts, rtol=tol, atol=tol * 30)
    np.testing.assert_array_equal(f2, faces)


def test_truncated_ply(tmp_path, mesh):
    save_mesh(tmp_path / "m.ply", *mesh)
    data = (tmp_path / "m.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut\.ply"):
        load_mesh(tmp_path / "cut.ply")


def test_empty_and_missing(tmp_path):
    (tmp_path / "e.obj").write_text("# nothing\n")
    with pytest.raises(InputError, match=r"e\.obj"):
        load_mesh(tmp_path / "e.obj")
    with pytest.raises(InputError, match="not found"):
        load_mesh(tmp_path / "none.ply")
