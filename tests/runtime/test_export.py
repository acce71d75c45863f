"""Exports read back by independent readers: onnxruntime runs the ONNX graph, torch.jit
loads the TorchScript, trimesh reads OBJ/PLY/GLB, and pygltflib reads the glTF whose skin
is then posed here with a from-scratch glTF LBS (node TRS hierarchy, inverse bind
matrices, JOINTS_0/WEIGHTS_0) and compared with the decoder's LBS."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dhmlite.errors import InputError
from dhmlite.model.decoder import decode
from dhmlite.rig.kinematics import quaternion_to_matrix
from dhmlite.runtime import export as ex
from dhmlite.runtime.fast import FastDecoder, random_quaternions


@pytest.mark.parametrize("graph", ["fast", "decoder"])
def test_onnx_matches_torch_in_onnxruntime(small_decoder, tmp_path, gen, graph):
    ort = pytest.importorskip("onnxruntime")
    path = tmp_path / "hand.onnx"
    info = ex.export_onnx(small_decoder, path, graph=graph)
    assert info["max_diff_mm"] < 1e-3
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["quaternions", "root"]
    for B in (1, 4):
        q = random_quaternions(B, 22, 1.0, gen)
        root = torch.randn(B, 3, generator=gen) * 20
        got = sess.run(None, {"quaternions": q.numpy(), "root": root.numpy()})[0]
        with torch.no_grad():
            ref = small_decoder(q, root).numpy()
        assert got.shape == (B, small_decoder.n_verts, 3)
        assert np.abs(got - ref).max() < 1e-3


@pytest.mark.parametrize("graph,skinning", [("fast", "lbs"), ("decoder", "lbs"), ("fast", "dqs")])
def test_onnx_of_a_relative_pose_input_decoder(small_hand, tmp_path, gen, graph, skinning):
    """Also the default's kind of decoder (DQS, normal offsets) on the fast graph."""
    ort = pytest.importorskip("onnxruntime")
    from dhmlite.model.decoder import Decoder

    extra = {"skinning": "dqs", "offsets": "normal"} if skinning == "dqs" else {}
    dec = Decoder(small_hand, init_scale=0.05, pose_input="relative", pose_scale=10.0, **extra).eval()
    path = tmp_path / "hand.onnx"
    assert ex.export_onnx(dec, path, graph=graph)["max_diff_mm"] < 1e-3
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    q = random_quaternions(3, 22, 1.0, gen)
    root = torch.randn(3, 3, generator=gen) * 20
    got = sess.run(None, {"quaternions": q.numpy(), "root": root.numpy()})[0]
    with torch.no_grad():
        ref = dec(q, root).numpy()
        assert dec.pose_corrective(q).abs().max() > 0.5  # the corrective is really there
    assert np.abs(got - ref).max() < 1e-3


def test_keypoints_onnx_matches_the_solver_and_decoder(small_decoder, tmp_path, gen):
    ort = pytest.importorskip("onnxruntime")
    from dhmlite.pose.solver import PoseSolver
    from tests.runtime.conftest import keypoints_of

    kp = keypoints_of(small_decoder, random_quaternions(5, 22, 0.6, gen)).float()
    info = ex.export_keypoints_onnx(small_decoder, tmp_path / "kp.onnx", kp)  # batch 5, fixed
    assert info["path"], info.get("reason")
    sess = ort.InferenceSession(str(tmp_path / "kp.onnx"), providers=["CPUExecutionProvider"])
    q = random_quaternions(5, 22, 0.9, gen)
    kp5 = keypoints_of(small_decoder, q, torch.randn(5, 3, generator=gen) * 30).float()
    kp5 = kp5 @ quaternion_to_matrix(torch.randn(4, generator=gen)).T  # any wrist orientation
    got = sess.run(None, {"keypoints": kp5.numpy()})[0]
    pose = PoseSolver(small_decoder.hand())(kp5, small_decoder.bone_lengths)
    with torch.no_grad():
        ref = small_decoder(pose.quaternions, pose.root).numpy()
    assert np.abs(got - ref).max() < 1e-3


def test_torchscript_round_trip(small_decoder, tmp_path, gen):
    path = tmp_path / "hand.pt"
    ex.export_torchscript(small_decoder, path)
    loaded = torch.jit.load(str(path))
    q = random_quaternions(3, 22, 1.0, gen)
    root = torch.randn(3, 3, generator=gen)
    with torch.no_grad():
        assert (loaded(q, root) - small_decoder(q, root)).abs().max() < 1e-3


@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_posed_meshes_read_back(small_decoder, tmp_path, gen, fmt):
    import trimesh

    fast = FastDecoder.from_decoder(small_decoder)
    verts = fast(random_quaternions(2, 22, 1.0, gen))
    paths = ex.export_posed_meshes(verts, fast.faces, tmp_path, fmt, ["a", "b"])
    for p, v in zip(paths, verts, strict=True):
        m = trimesh.load(p, process=False, force="mesh")
        assert np.abs(np.asarray(m.vertices) - v.numpy()).max() < 1e-3
        assert np.array_equal(np.asarray(m.faces), fast.faces.numpy())


def test_top_influences_truncates_and_renormalises():
    w = np.array([[0.1, 0.4, 0.2, 0.05, 0.25], [1.0, 0, 0, 0, 0]])
    j, k = ex.top_influences(w, 4)
    assert j[0].tolist() == [1, 4, 2, 0]
    assert np.allclose(k[0], np.array([0.4, 0.25, 0.2, 0.1]) / 0.95, atol=1e-7)
    assert j[1].tolist() == [0, 0, 0, 0] and k[1].tolist() == [1, 0, 0, 0]
    assert np.abs(k.sum(1) - 1).max() < 1e-7


# ------------------------------------------------------------------ an independent glTF reader
_NP = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}
_N = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _read_accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    n = _N[acc.type]
    dtype = np.dtype(_NP[acc.componentType])
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    assert start % dtype.itemsize == 0  # aligned, as the spec requires
    assert view.byteStride in (None, 0, n * dtype.itemsize)
    a = np.frombuffer(blob, dtype=dtype, count=acc.count * n, offset=start)
    return a.reshape(acc.count, n) if n > 1 else a


def _trs(translation, rotation_xyzw) -> np.ndarray:
    x, y, z, w = rotation_xyzw
    M = np.eye(4)
    M[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    M[:3, 3] = translation
    return M


def _gltf_lbs(path, frame: int | None = None):
    """Read ``path`` with pygltflib and skin it: (posed positions (V, 3) in file units,
    the document, the node world matrices)."""
    pygltflib = pytest.importorskip("pygltflib")
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob() if str(path).endswith(".glb") else g.get_data_from_buffer_uri(g.buffers[0].uri)
    prim = g.meshes[0].primitives[0]
    pos = _read_accessor(g, blob, prim.attributes.POSITION).astype(np.float64)
    joints = _read_accessor(g, blob, prim.attributes.JOINTS_0).astype(np.int64)
    weights = _read_accessor(g, blob, prim.attributes.WEIGHTS_0).astype(np.float64)
    skin = g.skins[0]
    ibm = _read_accessor(g, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    trs = {i: (np.array(n.translation or [0, 0, 0.0]), np.array(n.rotation or [0, 0, 0, 1.0]))
           for i, n in enumerate(g.nodes)}  # fmt: skip
    if frame is not None:  # the animation's keyframe ``frame``
        anim = g.animations[0]
        for ch in anim.channels:
            s = anim.samplers[ch.sampler]
            val = _read_accessor(g, blob, s.output)[frame]
            t, r = trs[ch.target.node]
            trs[ch.target.node] = (val, r) if ch.target.path == "translation" else (t, val)
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}
    world = {}

    def w(i):
        if i not in world:
            local = _trs(*trs[i])
            world[i] = local if i not in parent else w(parent[i]) @ local
        return world[i]

    mats = np.stack([w(j) @ ibm[k] for k, j in enumerate(skin.joints)])  # (J, 4, 4)
    hom = np.concatenate([pos, np.ones((len(pos), 1))], 1)
    posed = np.zeros_like(pos)
    for k in range(4):
        posed += weights[:, k : k + 1] * np.einsum("vij,vj->vi", mats[joints[:, k]], hom)[:, :3]
    return posed, g, np.stack([w(j) for j in skin.joints])


@pytest.mark.parametrize("suffix, pose_input", [(".glb", "absolute"), (".gltf", "absolute"), (".glb", "relative")])
def test_gltf_skin_posed_by_an_independent_reader_matches_the_decoder_lbs(small_hand, tmp_path, gen, suffix,
                                                                          pose_input):
    from dhmlite.model.decoder import Decoder

    small_decoder = Decoder(small_hand, init_scale=0.05, pose_input=pose_input, pose_scale=10.0).eval()
    fast = FastDecoder.from_decoder(small_decoder)
    hand = fast.hand()
    q = random_quaternions(3, 22, 1.0, gen)
    root = torch.randn(3, 3, generator=gen) * 20 + small_decoder.bind[0, :3, 3]
    path = tmp_path / f"hand{suffix}"
    ex.export_gltf(hand, path, poses=q, root=root)

    # rest: world matrices of the joint nodes = bind (metres), skinning is the identity
    rest, g, world = _gltf_lbs(path)
    assert g.asset.version == "2.0"
    scaled = hand.bind.copy()
    scaled[:, :3, 3] *= 1e-3
    assert np.abs(world - scaled).max() < 1e-6
    # the rest mesh is the decoder's own mesh at the rest pose (the pose corrective there
    # included); with the relative pose input that corrective is zero: template + identity
    q_rest = torch.zeros(1, 22, 4)
    q_rest[..., 0] = 1
    with torch.no_grad():
        id_rest = small_decoder(q_rest)[0]
        at_rest = small_decoder.pose_corrective(q_rest).abs().max()
    assert np.abs(rest * 1e3 - id_rest.numpy()).max() < 1e-3
    if pose_input == "relative":
        plain = small_decoder.identity_corrective().detach() + small_decoder.template
        assert np.abs(rest * 1e3 - plain.numpy()).max() < 1e-3
    else:
        assert at_rest > 0.1  # the absolute input has a pose corrective at rest: the check means something

    # posed by each animation frame == the decoder's own skinning of the rest mesh
    R = quaternion_to_matrix(q)
    d = small_decoder
    with torch.no_grad():
        ref = decode(id_rest, R, d.bind, d.bind_inv, d.bind_local, d._parents_np, d._levels, d.weights, root)
    for f in range(3):
        posed, _, _ = _gltf_lbs(path, frame=f)
        err = np.abs(posed * 1e3 - ref[f].numpy()).max()
        assert err < 1e-3, (f, err)


def test_gltf_document_follows_the_spec(small_decoder, tmp_path):
    fast = FastDecoder.from_decoder(small_decoder)
    path = tmp_path / "hand.gltf"
    ex.export_gltf(fast.hand(), path)
    doc = json.loads(path.read_text())
    prim = doc["meshes"][0]["primitives"][0]
    acc = doc["accessors"]
    pos = acc[prim["attributes"]["POSITION"]]
    assert "min" in pos and "max" in pos and pos["count"] == fast.n_verts
    assert acc[prim["attributes"]["WEIGHTS_0"]]["componentType"] == 5126
    assert acc[prim["attributes"]["JOINTS_0"]]["componentType"] in (5121, 5123)
    for v in doc["bufferViews"]:
        assert v["byteOffset"] % 4 == 0
    skin = doc["skins"][0]
    assert len(skin["joints"]) == 22 and acc[skin["inverseBindMatrices"]]["type"] == "MAT4"
    mesh_node = next(n for n in doc["nodes"] if "mesh" in n)
    assert "translation" not in mesh_node and "matrix" not in mesh_node  # a skinned mesh's node
    # each joint is reachable once from the scene, with the bind hierarchy
    kids = [c for n in doc["nodes"] for c in n.get("children", [])]
    assert sorted(kids + [skin["skeleton"]]) == list(range(22))


def test_gltf_loads_in_trimesh(small_decoder, tmp_path):
    import trimesh

    fast = FastDecoder.from_decoder(small_decoder)
    path = tmp_path / "hand.glb"
    ex.export_gltf(fast.hand(), path)
    scene = trimesh.load(path, process=False)
    geom = list(scene.geometry.values())
    assert len(geom) == 1
    assert np.abs(np.asarray(geom[0].vertices) * 1e3 - fast.hand().verts).max() < 1e-3
    assert len(geom[0].faces) == len(fast.faces)


def test_gltf_bad_inputs(small_decoder, tmp_path):
    hand = FastDecoder.from_decoder(small_decoder).hand()
    with pytest.raises(InputError, match="gltf"):
        ex.export_gltf(hand, tmp_path / "hand.fbx")
    with pytest.raises(InputError, match="poses"):
        ex.export_gltf(hand, tmp_path / "hand.glb", poses=np.zeros((2, 21, 4)))
    sheared = hand.copy()
    sheared.bind[3, :3, :3] *= 1.5
    with pytest.raises(InputError, match="rotations"):
        ex.export_gltf(sheared, tmp_path / "hand.glb")
    assert not (tmp_path / "hand.glb").exists()
