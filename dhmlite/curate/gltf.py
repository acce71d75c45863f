"""Skinned glTF hands (OpenXR / WebXR joint sets): mesh, skin weights and joint positions,
and the mapping of their joints to DeepHandMesh's 21 keypoints.

Read with pygltflib (the accessors decoded with NumPy), so vertex order and skin weights
stay aligned. Positions stay in the file's units (glTF is in metres).

Mapping (../shared/data/real/README.md): wrist -> ``b_r_wrist``; thumb
metacarpal/proximal/distal/tip -> ``b_r_thumb1/2/3/_null`` (the thumb metacarpal joint is
the CMC); finger proximal/intermediate/distal/tip -> ``1/2/3/_null`` (proximal is the MCP;
the finger metacarpals and the palm joint have no DeepHandMesh keypoint).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.rig.hand import JOINT_NAMES, KEYPOINT_NAMES

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_DIGIT_ALIASES = {"thumb": "thumb", "index": "index", "middle": "middle", "ring": "ring",
                  "little": "pinky", "pinky": "pinky"}  # fmt: skip
_FINGER_LEVELS = {"proximal": "1", "intermediate": "2", "distal": "3", "tip": "_null"}
_THUMB_LEVELS = {"metacarpal": "1", "proximal": "2", "distal": "3", "tip": "_null"}


def dhm_joint_for(name: str) -> str | None:
    """The DeepHandMesh joint an OpenXR (``Index_Proximal_R``) or WebXR
    (``index-finger-phalanx-proximal``) joint name maps to; None for joints without one
    (finger metacarpals, the palm)."""
    tokens = [t for t in re.split(r"[^a-z]+", name.lower()) if t and t not in ("r", "l", "right", "left", "finger", "phalanx", "joint")]
    if "wrist" in tokens:
        return "b_r_wrist"
    digit = next((_DIGIT_ALIASES[t] for t in tokens if t in _DIGIT_ALIASES), None)
    if digit is None:
        return None
    levels = _THUMB_LEVELS if digit == "thumb" else _FINGER_LEVELS
    level = next((levels[t] for t in tokens if t in levels), None)
    return None if level is None else f"b_r_{digit}{level}"


@dataclass
class SkinnedMesh:
    """A skinned glTF mesh: ``verts (V, 3)``, ``faces (F, 3)``, ``joint_names`` (J),
    ``joint_positions (J, 3)`` at bind (from the inverse bind matrices), ``weights (V, J)``;
    lengths in the file's units."""

    verts: np.ndarray
    faces: np.ndarray
    joint_names: list[str]
    joint_positions: np.ndarray
    weights: np.ndarray

    def keypoints(self) -> np.ndarray:
        """``(21, 3)`` the joints as DeepHandMesh keypoints (:data:`KEYPOINT_NAMES` order)."""
        found = {}
        for name, p in zip(self.joint_names, self.joint_positions, strict=True):
            j = dhm_joint_for(name)
            if j is not None and j not in found:
                found[j] = p
        missing = [k for k in KEYPOINT_NAMES if k not in found]
        if missing:
            raise InputError(f"the skin has no joint for keypoint(s) {missing} "
                             f"(joints: {self.joint_names})", "glTF skin")  # fmt: skip
        return np.stack([found[k] for k in KEYPOINT_NAMES])

    def dhm_weights(self) -> np.ndarray:
        """``(V, 22)`` the artist's weights carried onto DeepHandMesh's joints by the bone
        each joint moves: an OpenXR/WebXR joint's weight goes to the DeepHandMesh joint at
        the same place (its bone starts there); metacarpals, the palm and the wrist go to
        ``b_r_wrist``."""
        out = np.zeros((len(self.verts), len(JOINT_NAMES)))
        for k, name in enumerate(self.joint_names):
            j = dhm_joint_for(name) or "b_r_wrist"
            out[:, JOINT_NAMES.index(j)] += self.weights[:, k]
        s = out.sum(1, keepdims=True)
        return out / np.where(s > 0, s, 1.0)


def _accessor(gl, blobs, index: int) -> np.ndarray:
    acc = gl.accessors[index]
    view = gl.bufferViews[acc.bufferView]
    data = blobs[view.buffer]
    dtype = np.dtype(_COMPONENT[acc.componentType])
    width = _WIDTH[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    stride = view.byteStride or dtype.itemsize * width
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(data, dtype=np.uint8, offset=start),
        shape=(acc.count, dtype.itemsize * width), strides=(stride, 1),
    )  # fmt: skip
    arr = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, width)
    if acc.normalized and dtype.kind in "iu":
        arr = arr.astype(np.float64) / np.iinfo(dtype).max
    return arr


def load_skinned_gltf(path: str | os.PathLike) -> SkinnedMesh:
    """Read the first skinned mesh of a ``.gltf``/``.glb`` (all its triangle primitives)."""
    import pygltflib

    path = Path(path)
    if not path.exists():
        raise InputError("glTF file not found", path)
    try:
        gl = pygltflib.GLTF2().load(str(path))
    except Exception as e:  # pygltflib raises many types for broken files
        raise InputError(f"could not be read as glTF ({type(e).__name__}: {e})", path) from None
    if not gl.skins:
        raise InputError("has no skin (a rigged hand's joints are needed as keypoints)", path)
    blobs = []
    for b in gl.buffers:
        if b.uri is None:
            blobs.append(gl.binary_blob())
        elif b.uri.startswith("data:"):
            blobs.append(gl.decode_data_uri(b.uri))
        else:
            blobs.append((path.parent / b.uri).read_bytes())
    node = next((n for n in gl.nodes if n.mesh is not None and n.skin is not None), None)
    if node is None:
        raise InputError("has no skinned mesh node", path)
    skin = gl.skins[node.skin]
    names = [gl.nodes[j].name or f"joint{j}" for j in skin.joints]
    ibm = _accessor(gl, blobs, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    joint_pos = np.linalg.inv(ibm.astype(np.float64))[:, :3, 3]
    verts, faces, weights = [], [], []
    offset = 0
    for prim in gl.meshes[node.mesh].primitives:
        if prim.mode not in (None, 4):
            continue
        a = prim.attributes
        v = _accessor(gl, blobs, a.POSITION).astype(np.float64)
        f = (_accessor(gl, blobs, prim.indices).reshape(-1, 3).astype(np.int64) if prim.indices is not None
             else np.arange(len(v)).reshape(-1, 3))  # fmt: skip
        w = np.zeros((len(v), len(names)))
        if a.JOINTS_0 is not None and a.WEIGHTS_0 is not None:
            ji = _accessor(gl, blobs, a.JOINTS_0).astype(np.int64)
            wi = _accessor(gl, blobs, a.WEIGHTS_0).astype(np.float64)
            np.add.at(w, (np.repeat(np.arange(len(v)), ji.shape[1]), ji.ravel()), wi.ravel())
        verts.append(v)
        faces.append(f + offset)
        weights.append(w)
        offset += len(v)
    if not verts:
        raise InputError("its skinned mesh has no triangles", path)
    w = np.concatenate(weights)
    s = w.sum(1, keepdims=True)
    return SkinnedMesh(np.concatenate(verts), np.concatenate(faces), names, joint_pos,
                       w / np.where(s > 0, s, 1.0))  # fmt: skip
