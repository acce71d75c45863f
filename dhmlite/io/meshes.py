"""Scans and meshes through trimesh (PLY, OBJ, OFF, STL, GLB).

``load_mesh`` keeps the file's vertex order (``process=False``): scans, truth meshes and
posed outputs are compared vertex by vertex.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.io.atomic import atomic_path

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb", ".gltf")


def load_mesh(path: str | os.PathLike, process: bool = False):
    """Load a triangle mesh: ``(verts (V, 3) float64, faces (F, 3) int64)``.

    Raises :class:`InputError` naming the file when it is missing, does not parse, holds
    no triangles, or holds NaN. A scene (GLB) is flattened into one mesh.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise InputError("mesh file not found", path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"unknown mesh format {path.suffix!r} (use {', '.join(MESH_SUFFIXES)})", path)
    try:
        mesh = trimesh.load(path, process=process, force="mesh")
    except Exception as e:  # trimesh raises many types for broken files
        raise InputError(f"could not be read as a mesh ({type(e).__name__}: {e})", path) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError("holds no triangles (empty or not a triangle mesh)", path)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if not np.isfinite(verts).all():
        raise InputError("vertex coordinates hold NaN or inf", path)
    if faces.max() >= len(verts):
        raise InputError("face indices point past the vertex list (truncated file?)", path)
    return verts, faces


def save_mesh(path: str | os.PathLike, verts, faces, vertex_colors=None) -> None:
    """Write a mesh in the format named by ``path``'s suffix, atomically, vertex order kept."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"unknown mesh format {path.suffix!r} (use {', '.join(MESH_SUFFIXES)})", path)
    mesh = trimesh.Trimesh(
        np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64),
        vertex_colors=vertex_colors, process=False,
    )  # fmt: skip
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=path.suffix.lower().lstrip("."))
