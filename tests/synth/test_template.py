import numpy as np
import trimesh

from dhmlite.io import load_hand_model, save_hand_model
from dhmlite.rig.hand import JOINT_NAMES

from .conftest import edge_pairs


def test_template_is_one_watertight_hand(template):
    m = trimesh.Trimesh(template.verts, template.faces, process=False)
    assert m.is_watertight
    assert m.is_winding_consistent
    assert m.volume > 0  # outward normals
    assert len(m.split(only_watertight=False)) == 1
    assert 12000 <= template.n_verts <= 13000
    ext = template.verts.max(0) - template.verts.min(0)
    assert 180 < ext[1] < 215 and 90 < ext[0] < 160  # a hand with a thumb spread, mm
    # ends at the wrist: nothing beyond the cut plane
    assert template.verts[:, 1].min() > -8


def test_template_weights_are_valid_and_smooth(template):
    w = template.weights
    assert (w >= 0).all()
    assert np.allclose(w.sum(1), 1.0)
    assert ((w > 0).sum(1) <= 4).all()
    tips = [j for j, n in enumerate(JOINT_NAMES) if n.endswith("_null")]
    assert np.all(w[:, tips] == 0)
    # smooth: across any edge (about 2 mm) a weight changes by far less than 1
    e = edge_pairs(template.faces)
    jump = np.abs(w[e[:, 0]] - w[e[:, 1]]).max(1)
    assert np.percentile(jump, 99) < 0.2 and jump.max() < 0.4
    # each phalanx is mostly driven by its own joint: the vertex nearest a bone's middle
    p = template.joint_positions
    for j, c in ((6, 7), (11, 12), (19, 20), (3, 4)):
        mid = 0.5 * (p[j] + p[c])
        v = np.argmin(np.linalg.norm(template.verts - mid, axis=1))
        assert w[v].argmax() == j and w[v, j] > 0.9, JOINT_NAMES[j]


def test_template_round_trips_the_dhm_layout(template, tmp_path):
    save_hand_model(template, tmp_path / "hand_model")
    back = load_hand_model(tmp_path / "hand_model")
    assert np.allclose(back.verts, template.verts, atol=1e-9)
    assert np.allclose(back.bind, template.bind, atol=1e-9)
    assert np.allclose(back.weights, template.weights, atol=1e-12)
