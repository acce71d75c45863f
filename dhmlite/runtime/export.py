"""Exporters: ONNX and TorchScript of the decoder, posed meshes (OBJ/PLY), and glTF 2.0 of
the personalised rest mesh with its skin, so engines (Unity, Unreal, Godot, three.js) load
and animate the hand.

- :func:`export_onnx`: ``quaternions (B, 22, 4), root (B, 3) -> verts (B, V, 3)`` mm, the
  whole decoder (both correctives, FK, LBS) as one graph with a dynamic batch; checked
  against torch with onnxruntime when it is installed. :func:`export_keypoints_onnx` tries
  the same from ``keypoints (B, 21, 3)`` (pose solve included) and says why when it can't.
- :func:`export_torchscript`: the decoder traced, same signature.
- :func:`export_posed_meshes`: one mesh file per pose.
- :func:`export_gltf`: ``.gltf`` (JSON, buffer embedded) or ``.glb``: the rest mesh
  (template + identity corrective; the pose corrective is not expressible as a glTF skin),
  one node per joint with the bind hierarchy (node transform = the joint's bind transform
  relative to its parent), inverse bind matrices, ``JOINTS_0``/``WEIGHTS_0`` with the 4
  largest influences renormalised, and optionally an animation of a pose sequence.
  glTF's units are metres: positions are scaled by ``scale`` (default 0.001, mm -> m).

Every file is written atomically (:mod:`dhmlite.io.atomic`).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import struct
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError
from dhmlite.io.atomic import atomic_open, atomic_path
from dhmlite.io.meshes import save_mesh
from dhmlite.rig.hand import KEYPOINT_TO_JOINT
from dhmlite.rig.kinematics import forward_kinematics, matrix_to_quaternion, quaternion_to_matrix
from dhmlite.runtime.fast import random_quaternions

GRAPHS = ("fast", "decoder")
FORMATS = ("onnx", "torchscript", "obj", "ply", "gltf")
ONNX_TOLERANCE_MM = 1e-3


class _DecoderGraph(nn.Module):
    """``(quaternions (B, J, 4), root (B, 3)) -> verts (B, V, 3)``: the traceable signature.

    ``graph="fast"``: the baked fast path (:meth:`FastDecoder.decode_functional`: identity
    corrective folded into the rest mesh, FK on skinning transforms, component-major LBS;
    half the weights, several times faster in onnxruntime); ``"decoder"``: the Decoder's
    own forward (both MLPs)."""

    def __init__(self, decoder, graph: str = "fast"):
        super().__init__()
        if graph not in GRAPHS:
            raise InputError(f"expected one of {GRAPHS}, got {graph!r}", "graph")
        self.graph = graph
        if graph == "fast":
            from dhmlite.runtime.fast import FastDecoder

            self.decoder = FastDecoder.from_decoder(decoder)
        else:
            self.decoder = decoder

    def forward(self, quaternions: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
        if self.graph == "fast":
            return self.decoder.decode_functional(quaternions, root)
        return self.decoder(quaternions, root)


def _example_inputs(decoder, batch: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    q = random_quaternions(batch, decoder.n_joints, 0.8, gen).to(decoder.template.dtype)
    root = decoder.bind[0, :3, 3].expand(batch, 3) + torch.randn(batch, 3, generator=gen) * 20
    return q.to(decoder.template.device), root.to(decoder.template.dtype)


def check_onnx(path: str | os.PathLike, decoder, batches=(1, 5), threads: int = 0) -> float:
    """Max absolute difference (mm) between an ONNX decoder run by onnxruntime and the
    torch decoder on random poses at each of ``batches``."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    worst = 0.0
    for i, b in enumerate(batches):
        q, root = _example_inputs(decoder, b, seed=100 + i)
        got = sess.run(None, {"quaternions": q.cpu().numpy(), "root": root.cpu().numpy()})[0]
        with torch.no_grad():
            ref = decoder(q, root).cpu().numpy()
        worst = max(worst, float(np.abs(got - ref).max()))
    return worst


def export_onnx(decoder, path: str | os.PathLike, *, opset: int = 17, check: bool = True,
                tolerance: float = ONNX_TOLERANCE_MM, graph: str = "fast") -> dict:
    """Write the decoder as ONNX: inputs ``quaternions (B, 22, 4)`` float32 (w, x, y, z),
    ``root (B, 3)`` float32 mm; output ``verts (B, V, 3)`` float32 mm; B dynamic.
    ``graph``: ``"fast"`` (the baked fast path, default) or ``"decoder"`` (see
    :class:`_DecoderGraph`); either is checked against the torch Decoder itself.

    With ``check`` (and onnxruntime installed) the file is run against torch and refused
    (not written) if the vertices differ by ``tolerance`` mm or more. Returns
    ``{"path", "max_diff_mm", "bytes"}`` (``max_diff_mm`` None when not checked).
    """
    decoder = decoder.eval()
    path = Path(path)
    q, root = _example_inputs(decoder, 2)
    with atomic_path(path) as tmp:
        with torch.no_grad(), _quiet_tracing():
            torch.onnx.export(
                _DecoderGraph(decoder, graph), (q, root), str(tmp), input_names=["quaternions", "root"],
                output_names=["verts"], opset_version=opset, dynamo=False,
                dynamic_axes={"quaternions": {0: "batch"}, "root": {0: "batch"}, "verts": {0: "batch"}},
            )  # fmt: skip
        diff = None
        if check:
            try:
                diff = check_onnx(tmp, decoder)
            except ImportError:
                diff = None
            if diff is not None and not diff < tolerance:
                raise InputError(f"the ONNX graph differs from torch by {diff:.3g} mm (>= {tolerance} mm); "
                                 "not written", path)  # fmt: skip
        size = tmp.stat().st_size
    return {"path": str(path), "max_diff_mm": diff, "bytes": size}


class _KeypointGraph(nn.Module):
    def __init__(self, solver, decoder, graph: str = "fast"):
        super().__init__()
        self.solver, self.decoder = solver, _DecoderGraph(decoder, graph)
        self.register_buffer("bone_lengths", decoder.bone_lengths.detach().clone())

    def forward(self, keypoints: torch.Tensor) -> torch.Tensor:
        pose = self.solver(keypoints, self.bone_lengths)
        return self.decoder(pose.quaternions, pose.root)


def export_keypoints_onnx(decoder, path: str | os.PathLike, keypoints: torch.Tensor, *,
                          opset: int = 17, tolerance: float = ONNX_TOLERANCE_MM) -> dict:
    """Try to export ``keypoints (B, 21, 3) -> verts (B, V, 3)`` (pose solve included).

    ``keypoints``: example frames, also used for the check against torch; their count is
    the graph's batch size, fixed (the pose solver builds tensors from the batch size,
    which the tracer records as constants): export with one frame for a live loop.
    The solver's forward path (:meth:`~dhmlite.pose.solver.PoseSolver._solve`) has no SVD
    (its palm fit is Horn's, :func:`~dhmlite.pose.solver.horn_outer`), so it traces as it
    is; the check compares onnxruntime with the solver + the torch Decoder itself.
    Returns ``{"path", "max_diff_mm", "bytes"}``, or ``{"path": None, "reason"}`` when the
    pose solver does not export (e.g. an op ONNX lacks) or does not match torch.
    """
    kp = torch.as_tensor(keypoints, dtype=torch.float32)
    path = Path(path)
    try:
        from dhmlite.pose.solver import PoseSolver

        graph = _KeypointGraph(PoseSolver(decoder.hand()), decoder.eval())
        with atomic_path(path) as tmp:
            with torch.no_grad(), _quiet_tracing(), _silenced_stdout():
                torch.onnx.export(graph, (kp,), str(tmp), input_names=["keypoints"], output_names=["verts"],
                                  opset_version=opset, dynamo=False)  # fmt: skip
            import onnxruntime as ort

            sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
            got = sess.run(None, {"keypoints": kp.numpy()})[0]
            with torch.no_grad():
                ref = _KeypointGraph(PoseSolver(decoder.hand()), decoder, "decoder")(kp).numpy()
            diff = float(np.abs(got - ref).max())
            if not diff < tolerance:
                raise _NotExported(f"onnxruntime differs from torch by {diff:.3g} mm")
            size = tmp.stat().st_size
    except _NotExported as e:
        return {"path": None, "reason": str(e)}
    except Exception as e:  # the exporter and onnxruntime raise many types
        return {"path": None, "reason": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
    return {"path": str(path), "max_diff_mm": diff, "bytes": size}


class _NotExported(Exception):
    pass


@contextlib.contextmanager
def _silenced_stdout():
    """Send file descriptor 1 to /dev/null meanwhile (the ONNX exporter prints the whole
    graph from C++ when it fails)."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class _quiet_tracing:
    """Silence the tracer's warnings about Python values baked into the graph (the tree
    and the shapes are constants of a decoder, so that is what we want)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore")

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def export_torchscript(decoder, path: str | os.PathLike, check: bool = True) -> dict:
    """Write the decoder traced to TorchScript (``torch.jit.load(path)(quaternions (B, 22,
    4), root (B, 3)) -> (B, V, 3)``); checked against the decoder after loading it back.
    Returns ``{"path", "max_diff_mm", "bytes"}``."""
    decoder = decoder.eval()
    path = Path(path)
    q, root = _example_inputs(decoder, 2)
    with torch.no_grad(), _quiet_tracing():
        traced = torch.jit.trace(_DecoderGraph(decoder, "decoder"), (q, root), check_trace=False)
    with atomic_path(path) as tmp:
        traced.save(str(tmp))
        diff = None
        if check:
            loaded = torch.jit.load(str(tmp))
            q3, r3 = _example_inputs(decoder, 3, seed=7)
            with torch.no_grad():
                diff = float((loaded(q3, r3) - decoder(q3, r3)).abs().max())
            if not diff < ONNX_TOLERANCE_MM:
                raise InputError(f"the traced decoder differs by {diff:.3g} mm; not written", path)
        size = tmp.stat().st_size
    return {"path": str(path), "max_diff_mm": diff, "bytes": size}


def export_posed_meshes(verts, faces, folder: str | os.PathLike, fmt: str = "ply",
                        names=None) -> list[str]:
    """Write ``verts (T, V, 3)`` mm as ``folder/<name>.<fmt>`` (``fmt``: ``ply`` or ``obj``),
    one file per pose (``names``: T strings, default ``000000``...). Returns the paths."""
    if fmt not in ("ply", "obj"):
        raise InputError(f"expected 'ply' or 'obj', got {fmt!r}", "format")
    verts = verts.detach().cpu().numpy() if torch.is_tensor(verts) else np.asarray(verts)
    check_shape(verts, ("T", "V", 3), "verts")
    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    names = [f"{i:06d}" for i in range(len(verts))] if names is None else [str(n) for n in names]
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, v in zip(names, verts, strict=True):
        p = folder / f"{name}.{fmt}"
        save_mesh(p, v, faces)
        paths.append(str(p))
    return paths


# ---------------------------------------------------------------------------- glTF
_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def top_influences(weights: np.ndarray, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """``weights (V, J)`` -> the ``k`` largest per vertex: ``joints (V, k)`` int, ``weights
    (V, k)`` float32 renormalised to sum to 1 (unused slots: joint 0, weight 0)."""
    w = np.asarray(weights, dtype=np.float64)
    k_eff = min(k, w.shape[1])
    idx = np.argsort(-w, axis=1, kind="stable")[:, :k_eff]
    top = np.take_along_axis(w, idx, axis=1)
    top = np.where(top > 0, top, 0.0)
    top = top / np.maximum(top.sum(1, keepdims=True), 1e-12)
    idx = np.where(top > 0, idx, 0)
    if k_eff < k:
        idx = np.pad(idx, ((0, 0), (0, k - k_eff)))
        top = np.pad(top, ((0, 0), (0, k - k_eff)))
    # float32 rounding can leave the sum a few ulps off 1; put the residue on the largest
    top = top.astype(np.float32)
    top[:, 0] += np.float32(1.0) - top.sum(1, dtype=np.float32)
    return idx, top


def _rotation_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotations -> ``(..., 4)`` quaternions (x, y, z, w), w >= 0."""
    q = matrix_to_quaternion(torch.as_tensor(R, dtype=torch.float64)).numpy()  # w, x, y, z
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.zeros_like(verts)
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    for c in range(3):
        np.add.at(n, faces[:, c], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


class _Buffer:
    """One binary buffer with 4-byte aligned views, and the accessors that read them."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None,
            minmax: bool = False) -> int:
        array = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": array.nbytes}
        if target is not None:
            view["target"] = target
        self.data += array.tobytes()
        self.views.append(view)
        count = array.shape[0]
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": int(count),
               "type": kind}  # fmt: skip
        if minmax:
            flat = array.reshape(count, -1)
            acc["min"] = flat.min(0).tolist()
            acc["max"] = flat.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1


def gltf_document(hand, *, scale: float = 1e-3, poses=None, root=None, fps: float = 30.0,
                  name: str = "dhmlite_hand") -> tuple[dict, bytes]:
    """The glTF 2.0 document (JSON dict) and its binary buffer for a rigged hand.

    Args:
        hand: a :class:`~dhmlite.rig.hand.HandModel` (e.g. ``FastDecoder.hand()``: the
            personalised rest mesh), mm. Its bind frames must be rotations (+ translation).
        scale: mm -> file units (glTF's are metres: 0.001).
        poses: optional ``(T, J, 4)`` local rotations as quaternions (w, x, y, z) in
            DESIGN.md's convention (posed_local_j = bind_local_j @ R_j), written as one
            animation (a rotation channel per joint, ``fps`` frames per second).
        root: optional ``(T, 3)`` mm, the wrist's world position per frame (animation).

    The joint nodes' rest transforms are the bind transforms relative to the parent (the
    root's: its bind), as translation + rotation; the skin's inverse bind matrices are
    the inverses of the world bind transforms (in file units).
    """
    verts = np.asarray(hand.verts, dtype=np.float64)
    faces = np.asarray(hand.faces, dtype=np.int64)
    bind = np.asarray(hand.bind, dtype=np.float64)
    parents = np.asarray(hand.parents)
    J = len(parents)
    check_finite(verts, "hand: verts")
    local = hand.local_bind()
    R_local = local[:, :3, :3]
    ortho = np.abs(R_local @ np.swapaxes(R_local, 1, 2) - np.eye(3)).max()
    if ortho > 1e-4 or (np.linalg.det(R_local) < 0).any():
        raise InputError(f"bind frames must be proper rotations for a glTF skin (deviation {ortho:.2g})",
                         "hand: bind")  # fmt: skip

    buf = _Buffer()
    pos = (verts * scale).astype(np.float32)
    a_pos = buf.add(pos, _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)
    a_nrm = buf.add(_vertex_normals(verts, faces).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)
    joints, weights = top_influences(hand.weights, 4)
    jtype, jdtype = (_UBYTE, np.uint8) if J < 256 else (_USHORT, np.uint16)
    a_j = buf.add(joints.astype(jdtype), jtype, "VEC4", _ARRAY_BUFFER)
    a_w = buf.add(weights, _FLOAT, "VEC4", _ARRAY_BUFFER)
    attributes = {"POSITION": a_pos, "NORMAL": a_nrm, "JOINTS_0": a_j, "WEIGHTS_0": a_w}
    if hand.uv is not None and hand.face_uv is not None and len(hand.uv) == len(verts) \
            and np.array_equal(hand.face_uv, faces):
        uv = np.asarray(hand.uv, dtype=np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs downwards
        attributes["TEXCOORD_0"] = buf.add(uv, _FLOAT, "VEC2", _ARRAY_BUFFER)
    itype, idtype = (_USHORT, np.uint16) if len(verts) < 65536 else (_UINT, np.uint32)
    a_idx = buf.add(faces.reshape(-1).astype(idtype), itype, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    world = bind.copy()
    world[:, :3, 3] *= scale
    ibm = np.linalg.inv(world)
    a_ibm = buf.add(np.ascontiguousarray(np.swapaxes(ibm, 1, 2)).astype(np.float32), _FLOAT, "MAT4")

    quat = _rotation_to_quat_xyzw(R_local)
    nodes = []
    for j in range(J):
        node = {"name": hand.joint_names[j], "translation": (local[j, :3, 3] * scale).tolist(),
                "rotation": quat[j].tolist()}  # fmt: skip
        kids = [int(c) for c in np.flatnonzero(parents == j)]
        if kids:
            node["children"] = kids
        nodes.append(node)
    root_joint = int(np.flatnonzero(parents < 0)[0])
    mesh_node = len(nodes)
    nodes.append({"name": name, "mesh": 0, "skin": 0})
    doc = {
        "asset": {"version": "2.0", "generator": "dhmlite (DeepHandMesh-Lite) export"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [mesh_node, root_joint]}],
        "nodes": nodes,
        "meshes": [{"name": name, "primitives": [{"attributes": attributes, "indices": a_idx,
                                                   "material": 0, "mode": 4}]}],
        "materials": [{"name": "skin", "pbrMetallicRoughness": {
            "baseColorFactor": [0.87, 0.68, 0.58, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.6}}],
        "skins": [{"name": f"{name}_skin", "inverseBindMatrices": a_ibm,
                   "joints": list(range(J)), "skeleton": root_joint}],
    }  # fmt: skip

    if poses is not None:
        q = np.asarray(poses.detach().cpu() if torch.is_tensor(poses) else poses, dtype=np.float64)
        check_shape(q, ("T", J, 4), "poses")
        check_finite(q, "poses")
        from dhmlite.rig.kinematics import quaternion_to_matrix

        R = quaternion_to_matrix(torch.as_tensor(q)).numpy()  # (T, J, 3, 3)
        rot = _rotation_to_quat_xyzw(R_local[None] @ R)  # node rotation = bind_local_rot @ R
        T = len(q)
        times = (np.arange(T) / float(fps)).astype(np.float32)
        a_t = buf.add(times, _FLOAT, "SCALAR", minmax=True)
        samplers, channels = [], []
        for j in range(J):
            a_r = buf.add(rot[:, j].astype(np.float32), _FLOAT, "VEC4")
            samplers.append({"input": a_t, "output": a_r, "interpolation": "LINEAR"})
            channels.append({"sampler": j, "target": {"node": j, "path": "rotation"}})
        if root is not None:
            r = np.asarray(root.detach().cpu() if torch.is_tensor(root) else root, dtype=np.float64)
            check_shape(r, (T, 3), "root")
            check_finite(r, "root")
            a_r = buf.add((r * scale).astype(np.float32), _FLOAT, "VEC3")
            samplers.append({"input": a_t, "output": a_r, "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": root_joint, "path": "translation"}})
        doc["animations"] = [{"name": "poses", "samplers": samplers, "channels": channels}]

    while len(buf.data) % 4:
        buf.data.append(0)
    doc["buffers"] = [{"byteLength": len(buf.data)}]
    doc["bufferViews"] = buf.views
    doc["accessors"] = buf.accessors
    return doc, bytes(buf.data)


def mirror_skin(hand, poses=None, root=None):
    """A right hand's skin and animation carried to the left: reflection ``M`` through
    x = 0 (what :func:`dhmlite.pose.solver.mirror_points` does to keypoints).

    ``hand`` (HandModel, mm) -> verts ``M v``, faces with their winding flipped (outside
    stays out), bind ``M B M`` (still rotations); ``poses (T, J, 4)`` local rotations
    (w, x, y, z) -> those of ``M R M``, ``(w, x, -y, -z)``; ``root (T, 3)`` -> ``M root``.
    Skinned, the mirrored skin gives the mirror image of the right hand's posed mesh.
    Returns ``(hand, poses, root)`` (None stays None).
    """
    import dataclasses

    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    faces = np.asarray(hand.faces)[:, ::-1].copy()
    face_uv = None if hand.face_uv is None else np.asarray(hand.face_uv)[:, ::-1].copy()
    out = dataclasses.replace(hand, verts=np.asarray(hand.verts) * M.diagonal()[:3], faces=faces,
                              bind=M @ np.asarray(hand.bind) @ M, face_uv=face_uv)  # fmt: skip
    if poses is not None:
        poses = torch.as_tensor(poses) * torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=torch.as_tensor(poses).dtype)
    if root is not None:
        root = torch.as_tensor(root) * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.as_tensor(root).dtype)
    return out, poses, root


def export_gltf(hand, path: str | os.PathLike, **kwargs) -> dict:
    """Write :func:`gltf_document` as ``.gltf`` (buffer embedded as a data URI) or ``.glb``
    (binary), chosen by ``path``'s suffix. Returns ``{"path", "bytes", "verts", "joints"}``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gltf", ".glb"):
        raise InputError(f"expected a .gltf or .glb path, got {path.suffix!r}", path)
    doc, data = gltf_document(hand, **kwargs)
    if suffix == ".gltf":
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
        with atomic_open(path, "w", encoding="utf-8") as f:
            json.dump(doc, f, separators=(",", ":"))
    else:
        js = json.dumps(doc, separators=(",", ":")).encode()
        js += b" " * (-len(js) % 4)
        total = 12 + 8 + len(js) + 8 + len(data)
        with atomic_open(path, "wb") as f:
            f.write(struct.pack("<4sII", b"glTF", 2, total))
            f.write(struct.pack("<I4s", len(js), b"JSON") + js)
            f.write(struct.pack("<I4s", len(data), b"BIN\0") + data)
    return {"path": str(path), "bytes": path.stat().st_size, "verts": len(hand.verts),
            "joints": len(hand.joint_names)}


def example_keypoints(decoder) -> torch.Tensor:
    """A few plausible keypoint frames for the decoder's skeleton (for tracing/checking)."""
    q = random_quaternions(64, decoder.n_joints, 0.4, torch.Generator().manual_seed(3))
    G = forward_kinematics(quaternion_to_matrix(q), decoder.bind, decoder.parents)
    return G[:, list(KEYPOINT_TO_JOINT), :3, 3].float()
