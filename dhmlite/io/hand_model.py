"""DeepHandMesh's ``hand_model/`` folder, read and written exactly as its loader parses it.

Files (all lengths in centimetres on disk; loaded into millimetres, as DeepHandMesh's own
loader multiplies by 10):

- ``hand.obj``: ``v x y z``, ``vt u v`` and ``f a/at b/bt c/ct`` lines (1-based).
- ``skeleton.txt``: ``name id parent_id`` per line (parent -1 for the root); ``#`` comments.
- ``skinning_weight.txt``: ``vertex_idx joint_name weight joint_name weight ...``.
- ``local_pose.txt``, ``global_pose.txt``, ``global_pose_inv.txt``: ``joint_name`` then 16
  numbers, a 4x4 matrix in row-major order (joint-to-parent, joint-to-world at rest, and
  its inverse).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.io.atomic import atomic_dir
from dhmlite.rig.hand import HandModel

CM_TO_MM = 10.0
FILES = ("hand.obj", "skeleton.txt", "skinning_weight.txt", "local_pose.txt",
         "global_pose.txt", "global_pose_inv.txt")  # fmt: skip


def _lines(path: Path):
    """Yield ``(line_number, tokens)`` for the non-empty, non-comment lines of ``path``."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found (a DeepHandMesh hand_model/ folder needs it)", path) from None
    except UnicodeDecodeError:
        raise InputError("not a text file", path) from None
    for i, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            yield i, line.split()


def _float(tok: str, path: Path, lineno: int) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise InputError(f"line {lineno}: {tok!r} is not a number", path) from None
    if not np.isfinite(v):
        raise InputError(f"line {lineno}: non-finite value {tok!r}", path)
    return v


def read_obj(path: str | os.PathLike):
    """Read DeepHandMesh's ``hand.obj``: returns ``verts (V,3)`` (file units), ``faces (F,3)``,
    ``uv (T,2)`` or None, ``face_uv (F,3)`` or None. Face indices become 0-based."""
    path = Path(path)
    verts, uv, faces, face_uv = [], [], [], []
    for lineno, tok in _lines(path):
        kind = tok[0]
        if kind == "v":
            if len(tok) < 4:
                raise InputError(f"line {lineno}: a 'v' line needs 3 coordinates, got {len(tok) - 1}", path)
            verts.append([_float(t, path, lineno) for t in tok[1:4]])
        elif kind == "vt":
            if len(tok) < 3:
                raise InputError(f"line {lineno}: a 'vt' line needs 2 coordinates", path)
            uv.append([_float(t, path, lineno) for t in tok[1:3]])
        elif kind == "f":
            if len(tok) != 4:
                raise InputError(
                    f"line {lineno}: expected a triangle 'f a/at b/bt c/ct', got {len(tok) - 1} corners", path
                )
            fv, ft = [], []
            for corner in tok[1:]:
                parts = corner.split("/")
                try:
                    fv.append(int(parts[0]) - 1)
                    if len(parts) > 1 and parts[1]:
                        ft.append(int(parts[1]) - 1)
                except ValueError:
                    raise InputError(f"line {lineno}: bad face corner {corner!r}", path) from None
            faces.append(fv)
            if len(ft) == 3:
                face_uv.append(ft)
        # other records (vn, o, g, s, usemtl, mtllib) are ignored, as DeepHandMesh does
    if not verts:
        raise InputError("no vertices ('v' lines) found", path)
    if not faces:
        raise InputError("no faces ('f' lines) found: the file is truncated or not a mesh", path)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(verts):
        raise InputError(
            f"face indices reach vertex {faces.max() + 1} but there are only {len(verts)} vertices "
            "(the file is truncated?)",
            path,
        )
    uv_arr = np.asarray(uv, dtype=np.float64) if uv else None
    fuv = None
    if face_uv:
        if len(face_uv) != len(faces):
            raise InputError("some faces have texture indices and some do not", path)
        fuv = np.asarray(face_uv, dtype=np.int64)
        if uv_arr is None or fuv.max() >= len(uv_arr) or fuv.min() < 0:
            raise InputError("face texture indices point past the 'vt' lines", path)
    return verts, faces, uv_arr, fuv


def write_obj(path, verts, faces, uv=None, face_uv=None) -> None:
    """Write an OBJ in DeepHandMesh's line format (``f a/at b/bt c/ct`` when uv is given)."""
    with open(path, "w", encoding="utf-8") as f:
        for v in np.asarray(verts, dtype=np.float64).tolist():  # tolist: Python floats, exact repr
            f.write(f"v {v[0]!r} {v[1]!r} {v[2]!r}\n")
        if uv is not None:
            for t in np.asarray(uv, dtype=np.float64).tolist():
                f.write(f"vt {t[0]!r} {t[1]!r}\n")
        if uv is not None and face_uv is not None:
            for a, b in zip(faces + 1, face_uv + 1, strict=True):
                f.write(f"f {a[0]}/{b[0]} {a[1]}/{b[1]} {a[2]}/{b[2]}\n")
        else:
            for a in faces + 1:
                f.write(f"f {a[0]} {a[1]} {a[2]}\n")


def read_skeleton(path: str | os.PathLike):
    """Read ``skeleton.txt``: returns ``names (J,)`` and ``parents (J,)`` ordered by id."""
    path = Path(path)
    rows = []
    for lineno, tok in _lines(path):
        if len(tok) != 3:
            raise InputError(f"line {lineno}: expected 'name id parent_id', got {' '.join(tok)!r}", path)
        try:
            rows.append((tok[0], int(tok[1]), int(tok[2]), lineno))
        except ValueError:
            raise InputError(f"line {lineno}: id and parent_id must be integers", path) from None
    if not rows:
        raise InputError("no joints found", path)
    rows.sort(key=lambda r: r[1])
    ids = [r[1] for r in rows]
    if ids != list(range(len(rows))):
        raise InputError(f"joint ids must be 0..{len(rows) - 1} without gaps, got {ids}", path)
    names = [r[0] for r in rows]
    if len(set(names)) != len(names):
        raise InputError("joint names are not unique", path)
    parents = []
    for name, jid, parent, lineno in rows:
        if parent == -1:
            parents.append(-1)
        elif not 0 <= parent < len(rows) or parent == jid:
            raise InputError(f"line {lineno}: joint {name!r} names unknown parent id {parent}", path)
        else:
            parents.append(parent)
    parents = np.asarray(parents, dtype=np.int64)
    if (parents < 0).sum() != 1:
        raise InputError(f"expected exactly one root (parent -1), got {(parents < 0).sum()}", path)
    return names, parents


def read_matrices(path: str | os.PathLike, names) -> np.ndarray:
    """Read a ``*_pose.txt`` file: one ``joint_name m00 m01 ... m33`` line per joint."""
    path = Path(path)
    index = {n: i for i, n in enumerate(names)}
    out = np.full((len(names), 4, 4), np.nan)
    for lineno, tok in _lines(path):
        if len(tok) != 17:
            raise InputError(f"line {lineno}: expected a joint name and 16 numbers, got {len(tok)} fields", path)
        if tok[0] not in index:
            raise InputError(f"line {lineno}: unknown joint {tok[0]!r} (not in skeleton.txt)", path)
        out[index[tok[0]]] = np.array([_float(t, path, lineno) for t in tok[1:]]).reshape(4, 4)
    missing = [n for n, m in zip(names, out, strict=True) if np.isnan(m).any()]
    if missing:
        raise InputError(f"no matrix for joint(s) {', '.join(missing)}", path)
    return out


def read_weights(path: str | os.PathLike, names, n_verts: int, tol: float = 1e-3) -> np.ndarray:
    """Read ``skinning_weight.txt`` into a dense ``(V, J)`` array; rows must sum to 1."""
    path = Path(path)
    index = {n: i for i, n in enumerate(names)}
    w = np.zeros((n_verts, len(names)))
    seen = np.zeros(n_verts, dtype=bool)
    for lineno, tok in _lines(path):
        if len(tok) < 3 or len(tok) % 2 != 1:
            raise InputError(f"line {lineno}: expected 'vertex_idx joint_name weight ...'", path)
        try:
            v = int(tok[0])
        except ValueError:
            raise InputError(f"line {lineno}: vertex index {tok[0]!r} is not an integer", path) from None
        if not 0 <= v < n_verts:
            raise InputError(f"line {lineno}: vertex index {v} outside 0..{n_verts - 1}", path)
        for name, val in zip(tok[1::2], tok[2::2], strict=True):
            if name not in index:
                raise InputError(f"line {lineno}: unknown joint {name!r} (not in skeleton.txt)", path)
            x = _float(val, path, lineno)
            if x < 0:
                raise InputError(f"line {lineno}: negative weight {x}", path)
            w[v, index[name]] += x
        seen[v] = True
    if not seen.all():
        first = int(np.flatnonzero(~seen)[0])
        raise InputError(f"{(~seen).sum()} vertices have no weights (first: vertex {first})", path)
    sums = w.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1.0) > tol)
    if len(bad):
        raise InputError(
            f"weights of {len(bad)} vertices do not sum to 1 (vertex {bad[0]} sums to {sums[bad[0]]:.6g})",
            path,
        )
    return w


def load_hand_model(
    folder: str | os.PathLike, check_poses: bool = True, n_joints: int | None = None
) -> HandModel:
    """Load a DeepHandMesh ``hand_model/`` folder (cm on disk) into a :class:`HandModel` (mm).

    ``bind`` comes from ``global_pose.txt``. With ``check_poses`` the three pose files must
    agree (global = parent's global @ local; global_inv = global^-1) to 1e-3 relative.
    ``n_joints``: the joint count the caller needs (22 for DeepHandMesh's skeleton).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("not a folder (expected a DeepHandMesh hand_model/ folder)", folder)
    verts, faces, uv, face_uv = read_obj(folder / "hand.obj")
    names, parents = read_skeleton(folder / "skeleton.txt")
    if n_joints is not None and len(names) != n_joints:
        raise InputError(
            f"has {len(names)} joints, expected {n_joints} (DeepHandMesh's skeleton)", folder / "skeleton.txt"
        )
    weights = read_weights(folder / "skinning_weight.txt", names, len(verts))
    bind = _scale_translation(read_matrices(folder / "global_pose.txt", names), CM_TO_MM)
    if check_poses:
        local = _scale_translation(read_matrices(folder / "local_pose.txt", names), CM_TO_MM)
        inv = _scale_translation(read_matrices(folder / "global_pose_inv.txt", names), CM_TO_MM)
        tol = 1e-3 * max(1.0, np.abs(bind[:, :3, 3]).max())
        recon = local.copy()
        child = parents >= 0
        recon[child] = bind[parents[child]] @ local[child]
        err = np.abs(recon - bind).max(axis=(1, 2))
        if (err > tol).any():
            j = int(np.argmax(err))
            raise InputError(
                f"global_pose.txt and local_pose.txt disagree at joint {names[j]!r} "
                f"(parent's global @ local is off by {err[j]:.3g})",
                folder,
            )
        inv_err = np.abs(inv @ bind - np.eye(4)).max()
        if inv_err > tol:
            raise InputError(
                f"global_pose_inv.txt is not the inverse of global_pose.txt (off by {inv_err:.3g})",
                folder,
            )
    hand = HandModel(verts * CM_TO_MM, faces, names, parents, bind, weights, uv, face_uv,
                     meta={"source": str(folder)})  # fmt: skip
    return hand.validate(str(folder))


def _scale_translation(m: np.ndarray, s: float) -> np.ndarray:
    m = np.array(m, dtype=np.float64)
    m[..., :3, 3] *= s
    return m


def save_hand_model(hand: HandModel, folder: str | os.PathLike, weight_eps: float = 0.0) -> None:
    """Write ``hand`` as a DeepHandMesh ``hand_model/`` folder (cm), atomically (the folder
    appears whole or not at all). Weights below ``weight_eps`` are left out of the file
    (0 keeps every non-zero weight, so the round trip is exact)."""
    hand.validate("hand model to save")
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_obj(tmp / "hand.obj", hand.verts / CM_TO_MM, hand.faces, hand.uv, hand.face_uv)
        with open(tmp / "skeleton.txt", "w", encoding="utf-8") as f:
            f.write("# name id parent_id\n")
            for i, (n, p) in enumerate(zip(hand.joint_names, hand.parents, strict=True)):
                f.write(f"{n} {i} {int(p)}\n")
        with open(tmp / "skinning_weight.txt", "w", encoding="utf-8") as f:
            for v, row in enumerate(hand.weights):
                nz = np.flatnonzero(row > weight_eps)
                f.write(f"{v} " + " ".join(f"{hand.joint_names[j]} {float(row[j])!r}" for j in nz) + "\n")
        bind_cm = _scale_translation(hand.bind, 1.0 / CM_TO_MM)
        local_cm = _scale_translation(hand.local_bind(), 1.0 / CM_TO_MM)
        inv_cm = np.linalg.inv(bind_cm)
        for fname, mats in (("local_pose.txt", local_cm), ("global_pose.txt", bind_cm),
                            ("global_pose_inv.txt", inv_cm)):  # fmt: skip
            with open(tmp / fname, "w", encoding="utf-8") as f:
                for n, m in zip(hand.joint_names, mats, strict=True):
                    f.write(n + " " + " ".join(repr(float(x)) for x in m.reshape(-1)) + "\n")
