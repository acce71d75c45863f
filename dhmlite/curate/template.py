"""A rigged template from a rest-pose scan of the user's own hand and its 21 keypoints, for
users who have no DeepHandMesh template.

:func:`build_template` (arrays in, a :class:`dhmlite.rig.hand.HandModel` out):

1. clean the scan (:func:`dhmlite.curate.clean.clean_mesh`), keep its largest component,
   cut a forearm off ``wrist_cut`` mm proximal of the wrist keypoint (along the wrist ->
   middle MCP axis), and close every hole (the cut included) so the surface is watertight;
2. subdivide a coarse mesh (Loop, pymeshlab) and remesh isotropically (pymeshlab) to about
   ``target_verts`` vertices, the edge length set from the area and corrected once;
3. the 22-joint skeleton: the 21 keypoints plus ``b_r_thumb0`` on the segment from the
   wrist to the thumb CMC (``thumb0_fraction`` of the way), as DeepHandMesh has it;
4. bind frames in the convention of docs/contracts.md with the studio's
   :func:`dhmlite.rig.skeleton.bind_frames`: x towards the child, y palmar (the palm
   normal ``(index1 - wrist) x (pinky1 - wrist)`` of a right hand, orthogonalised; the
   thumb's pad faces palmar and towards the fingers, as the studio's template has it),
   z = x cross y;
5. skinning weights from the studio's bone-heat code
   (:func:`dhmlite.rig.skinning.compute_weights`, at most 4 influences).

:func:`build_template_files` reads the inputs (keypoints from a keypoint file or from the
joints of a skinned glTF), converts metres/centimetres to mm with a warning, and writes the
DeepHandMesh ``hand_model/`` folder atomically.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dhmlite.checks import check_finite, check_shape
from dhmlite.curate.clean import (
    CleanSettings,
    boundary_loops,
    clean_mesh,
    component_diagonals,
    face_areas,
)
from dhmlite.curate.gltf import load_skinned_gltf
from dhmlite.errors import InputError
from dhmlite.io import load_keypoints, load_mesh, save_hand_model
from dhmlite.io.units import UNIT_SCALE, guess_units
from dhmlite.rig.hand import JOINT_NAMES, KEYPOINT_TO_JOINT, N_JOINTS, PARENTS, HandModel
from dhmlite.rig.skeleton import bind_frames, frame_child
from dhmlite.rig.skinning import compute_weights

_J = {n: i for i, n in enumerate(JOINT_NAMES)}


@dataclass(frozen=True)
class TemplateSettings:
    """Settings of :func:`build_template` (mm; defaults in brackets).

    Attributes:
        target_verts: vertex count to remesh to [12500, DeepHandMesh's template has 12553].
        wrist_cut: cut the scan this far proximal of the wrist keypoint; None keeps it all [15].
        thumb0_fraction: where ``b_r_thumb0`` sits from the wrist to the thumb CMC [0.5].
        max_influences: skinning weights per vertex [4].
        thumb_pad: how far the thumb's flexion side turns from palmar towards the fingers,
            degrees [33, the studio's template: (0.55, 0, -0.835)].
        clean: settings of the cleaning step [no statistical outlier removal and no spike
            repair: a rest scan is cleaned once and looked at (`curate clean` it first where
            it has spikes), and on a coarse artist's mesh the outlier filter takes sparse
            regions for outliers and the spike repair takes fingertips for spikes (on the
            godot hand the remesh then strayed 6.8 mm from the artist's surface)]; holes of
            any size are closed afterwards.
    """

    target_verts: int = 12500
    wrist_cut: float | None = 15.0
    thumb0_fraction: float = 0.5
    max_influences: int = 4
    thumb_pad: float = 33.4
    clean: CleanSettings = field(default_factory=lambda: CleanSettings(sor_std_ratio=0.0, spike_sigmas=0.0))


def skeleton_from_keypoints(keypoints, thumb0_fraction: float = 0.5) -> np.ndarray:
    """``(21, 3)`` keypoints (DeepHandMesh order) -> ``(22, 3)`` joints (:data:`JOINT_NAMES`
    order) with ``b_r_thumb0 = wrist + f (thumb CMC - wrist)``."""
    kp = np.asarray(keypoints, dtype=np.float64)
    check_shape(kp, (21, 3), "keypoints")
    check_finite(kp, "keypoints")
    joints = np.zeros((N_JOINTS, 3))
    joints[list(KEYPOINT_TO_JOINT)] = kp
    joints[_J["b_r_thumb0"]] = joints[0] + thumb0_fraction * (joints[_J["b_r_thumb1"]] - joints[0])
    return joints


def palmar_directions(joints, thumb_pad_deg: float = 33.4) -> np.ndarray:
    """``(22, 3)`` the side each joint flexes towards, for a right hand: the palm normal on
    the palmar side, ``(index1 - wrist) x (pinky1 - wrist)``; for the thumb, that normal
    turned by ``thumb_pad_deg`` towards the little finger (the thumb's pad faces the
    fingers). Joints whose bone is nearly parallel to it keep a usable plane through
    :func:`bind_from_joints`."""
    p = np.asarray(joints, dtype=np.float64)
    w, i1, p1 = p[0], p[_J["b_r_index1"]], p[_J["b_r_pinky1"]]
    n = np.cross(i1 - w, p1 - w)
    n /= np.linalg.norm(n)
    ulnar = p1 - i1
    ulnar -= (ulnar @ n) * n
    ulnar /= np.linalg.norm(ulnar)
    a = np.radians(thumb_pad_deg)
    out = np.tile(n, (N_JOINTS, 1))
    thumb = [_J[f"b_r_thumb{k}"] for k in ("0", "1", "2", "3", "_null")]
    out[thumb] = np.cos(a) * n + np.sin(a) * ulnar
    return out


def bind_from_joints(joints, palmar) -> np.ndarray:
    """``(22, 4, 4)`` bind poses (docs/contracts.md) from joints and palmar directions;
    where a bone nearly parallels its palmar direction (a finger curled by ~90 degrees at
    rest) the parent's flexion axis is used to define the plane instead."""
    joints = np.asarray(joints, dtype=np.float64)
    palmar = np.array(palmar, dtype=np.float64)
    child = frame_child(np.asarray(PARENTS))
    for j in range(N_JOINTS):  # 22 joints, parents before children: once per template
        c = child[j]
        if c < 0:
            continue
        x = joints[j] - joints[c]
        x /= np.linalg.norm(x)
        if abs(x @ palmar[j]) > 0.95 and PARENTS[j] >= 0:
            zp = bind_frames(joints, np.asarray(PARENTS), palmar)[PARENTS[j], :3, 2]
            palmar[j] = np.cross(zp, x)
    return bind_frames(joints, np.asarray(PARENTS), palmar)


def _cut_below_wrist(verts, faces, joints, offset):
    """Remove the surface more than ``offset`` mm proximal of the wrist (along wrist ->
    middle MCP); returns the kept faces' mesh and whether anything was cut."""
    axis = joints[_J["b_r_middle1"]] - joints[0]
    axis /= np.linalg.norm(axis)
    t = (verts - joints[0]) @ axis
    keep = (t[faces] >= -offset).any(1)
    if keep.all():
        return verts, faces, False
    f = faces[keep]
    used = np.zeros(len(verts), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[f], True


def _meshset(verts, faces):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=verts, face_matrix=np.asarray(faces, np.int32)))
    return ms


def _watertight_surface(verts, faces):
    """Largest component, every hole closed, manifold; (verts, faces) or InputError."""
    labels, diag = component_diagonals(verts, faces)
    faces = faces[labels == int(np.argmax(diag))]
    ms = _meshset(verts, faces)
    ms.meshing_remove_unreferenced_vertices()
    loops, _ = boundary_loops(*_arrays(ms))
    if loops:
        ms.meshing_close_holes(maxholesize=max(len(lp) for lp in loops) + 1, selfintersection=False)
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    return _arrays(ms)


def _arrays(ms):
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


def remesh_to_count(verts, faces, target_verts: int, tries: int = 3):
    """Isotropic explicit remeshing (pymeshlab) to about ``target_verts`` vertices.

    The edge length starts from the area (``V ~ 2A / (sqrt(3) L^2)`` for equilateral
    triangles) and is corrected by ``sqrt(V / target)`` after each try. A mesh much coarser
    than the target is Loop-subdivided first, so the remesh follows a smooth surface."""
    import pymeshlab

    area = face_areas(verts, faces).sum()
    L = float(np.sqrt(2 * area / (np.sqrt(3) * target_verts)))
    edge = float(np.median(np.linalg.norm(verts[faces[:, 0]] - verts[faces[:, 1]], axis=1)))
    base = _meshset(verts, faces)
    subdiv = 0
    while edge / 2**subdiv > 2.5 * L and subdiv < 4:
        subdiv += 1
    if subdiv:
        base.meshing_surface_subdivision_loop(iterations=subdiv, threshold=pymeshlab.PercentageValue(0))
    v0, f0 = _arrays(base)
    best = None
    for _ in range(tries):
        ms = _meshset(v0, f0)
        # selectedonly given: pymeshlab keeps a filter parameter's value from an earlier call
        # in the process (after the cleaning bench's selected-only remesh this one remeshed
        # part of the hand: 6,106 vertices instead of 12,500)
        ms.meshing_isotropic_explicit_remeshing(iterations=8, targetlen=pymeshlab.PureValue(L), featuredeg=180,
                                                checksurfdist=False, selectedonly=False)  # fmt: skip
        v, f = _arrays(ms)
        if best is None or abs(len(v) - target_verts) < abs(len(best[0]) - target_verts):
            best = (v, f)
        if abs(len(v) - target_verts) < 0.03 * target_verts:
            break
        L *= float(np.sqrt(len(v) / target_verts))
    return best[0], best[1], subdiv


def is_watertight(verts, faces) -> bool:
    """One closed, edge-manifold, consistently wound component (trimesh's tests)."""
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=False)
    return bool(m.is_watertight and m.is_winding_consistent and len(m.split(only_watertight=False)) == 1)


def build_template(verts, faces, keypoints, settings: TemplateSettings | None = None,
                   where: str = "scan") -> HandModel:
    """A rigged template from a rest-pose scan (see the module docstring).

    Args:
        verts: ``(V, 3)`` mm, the rest-pose scan. faces: ``(F, 3)``.
        keypoints: ``(21, 3)`` mm, its keypoints in DeepHandMesh order (right hand).
        settings: :class:`TemplateSettings`.

    Returns:
        a validated :class:`HandModel` (DeepHandMesh's 22 joints, ``meta`` holding counts).
    """
    import trimesh

    s = settings or TemplateSettings()
    joints = skeleton_from_keypoints(keypoints, s.thumb0_fraction)
    lo, hi = np.min(verts, 0), np.max(verts, 0)
    margin = 0.25 * np.linalg.norm(hi - lo)
    if ((joints < lo - margin) | (joints > hi + margin)).any():
        raise InputError("the keypoints lie outside the scan (different units or frames?)", "keypoints")
    v, f, report = clean_mesh(verts, faces, s.clean, where=where)
    cut = False
    if s.wrist_cut is not None:
        v, f, cut = _cut_below_wrist(v, f, joints, float(s.wrist_cut))
    v, f = _watertight_surface(v, f)
    v, f, subdiv = remesh_to_count(v, f, s.target_verts)
    v, f = _watertight_surface(v, f)
    mesh = trimesh.Trimesh(v, f, process=False)
    if mesh.volume < 0:  # inside out: wind the faces the other way
        f = f[:, ::-1].copy()
    if not is_watertight(v, f):
        raise InputError("could not make the scan watertight (too large or tangled openings)", where)
    import igl

    probe = joints[[0, _J["b_r_middle1"], _J["b_r_index2"]]]
    inside = np.asarray(igl.winding_number(v, f, probe)) > 0.5
    if not inside.any():
        warnings.warn(f"{where}: the wrist, middle MCP and index PIP joints all lie outside the "
                      "surface; check that keypoints and scan share a frame", stacklevel=2)  # fmt: skip
    bind = bind_from_joints(joints, palmar_directions(joints, s.thumb_pad))
    weights = compute_weights(v, f, joints, np.asarray(PARENTS), max_influences=s.max_influences)
    meta = {"source": where, "clean": report, "wrist_cut": bool(cut), "loop_subdivisions": subdiv}
    return HandModel(v, f, list(JOINT_NAMES), np.asarray(PARENTS), bind, weights, meta=meta).validate("template")


def read_template_inputs(scan, keypoints):
    """Read a scan and its keypoints (a keypoint file or a skinned glTF), in mm.

    Metres or centimetres (guessed from the hand's size) are converted with a warning.
    Returns ``(verts, faces, keypoints (21, 3))``.
    """
    scan, keypoints = Path(scan), Path(keypoints)
    if scan.suffix.lower() in (".gltf", ".glb"):
        sk = load_skinned_gltf(scan) if _has_skin(scan) else None
        verts, faces = (sk.verts, sk.faces) if sk is not None else load_mesh(scan)
    else:
        verts, faces = load_mesh(scan)
    units = guess_units(verts)
    if units != "mm":
        warnings.warn(f"{scan}: looks like {units}; converted to mm (x{UNIT_SCALE[units]:g})", stacklevel=2)
        verts = verts * UNIT_SCALE[units]
    if keypoints.suffix.lower() in (".gltf", ".glb"):
        kp = load_skinned_gltf(keypoints).keypoints()
        ku = guess_units(kp)
        if ku != "mm":
            warnings.warn(f"{keypoints}: joints look like {ku}; converted to mm (x{UNIT_SCALE[ku]:g})",
                          stacklevel=2)  # fmt: skip
            kp = kp * UNIT_SCALE[ku]
    else:
        kp, valid = load_keypoints(keypoints)
        if not valid.all():
            raise InputError(f"a template needs all 21 keypoints; {int((~valid).sum())} are invalid", keypoints)
    return verts, faces, kp


def _has_skin(path: Path) -> bool:
    import pygltflib

    try:
        return bool(pygltflib.GLTF2().load(str(path)).skins)
    except Exception:
        return False


def build_template_files(scan: str | os.PathLike, keypoints: str | os.PathLike, out: str | os.PathLike,
                         settings: TemplateSettings | None = None, force: bool = False,
                         quiet: bool = True) -> dict:
    """Read the inputs, build the template, write ``out`` as a DeepHandMesh ``hand_model/``
    folder (atomically). An existing ``out`` is kept unless ``force``."""
    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists (use --force to replace it)", out)
    steps = ["read", "clean, remesh, rig, skin", "write"]
    from tqdm import tqdm

    with tqdm(total=len(steps), desc="template", disable=quiet) as bar:
        verts, faces, kp = read_template_inputs(scan, keypoints)
        bar.update(1)
        hand = build_template(verts, faces, kp, settings, where=str(scan))
        bar.update(1)
        save_hand_model(hand, out)
        bar.update(1)
    return {"verts": hand.n_verts, "faces": len(hand.faces), "joints": hand.n_joints,
            "watertight": is_watertight(hand.verts, hand.faces), "meta": hand.meta}  # fmt: skip
