"""Subject folders: manifest.json round trip, DeepHandMesh layout without a manifest, errors."""

import json

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.io import load_subject, save_hand_model, save_keypoints, save_manifest, save_mesh
from tests.io.test_hand_model import _random_hand


@pytest.fixture
def subject(tmp_path):
    rng = np.random.default_rng(5)
    root = tmp_path / "subj"
    save_hand_model(_random_hand(rng), root / "hand_model")
    frames = []
    for i, (seq, split) in enumerate([("grasp", "train"), ("grasp", "train"), ("fist", "test")]):
        fid = f"f{i}"
        kp = rng.normal(size=(21, 3)) * 50
        save_keypoints(root / "keypoints" / f"{fid}.pts", kp)
        save_mesh(root / "scans" / "raw" / f"{fid}.ply", rng.normal(size=(4, 3)) * 50, [[0, 1, 2], [0, 2, 3]])
        frames.append({"id": fid, "sequence": seq, "split": split, "keypoints": f"keypoints/{fid}.pts",
                       "scan": f"scans/raw/{fid}.ply", "truth": None})
    save_manifest(root, frames, name="toy")
    return root


def test_manifest_round_trip(subject):
    s = load_subject(subject)
    assert s.name == "toy" and [f.id for f in s.frames] == ["f0", "f1", "f2"]
    assert [f.split for f in s.frames] == ["train", "train", "test"]
    assert s.frame("f2").sequence == "fist"
    assert s.frame("f1").scan == subject / "scans" / "raw" / "f1.ply"
    assert s.keypoints("train").shape == (2, 21, 3)
    assert s.hand.n_joints == 22
    manifest = json.loads((subject / "manifest.json").read_text())
    assert manifest["units"] == "mm" and manifest["format"] == "dhmlite-subject"


def test_deephandmesh_layout_without_manifest(subject):
    (subject / "manifest.json").unlink()
    s = load_subject(subject)
    assert sorted(f.id for f in s.frames) == ["f0", "f1", "f2"]
    assert all(f.scan is not None and f.scan.stem == f.id for f in s.frames)


def test_val_split(subject):
    """A validation split is read and written like the others."""
    m = json.loads((subject / "manifest.json").read_text())
    m["frames"][1]["split"] = "val"
    save_manifest(subject, m["frames"], name="with-val")
    s = load_subject(subject)
    assert [f.split for f in s.frames] == ["train", "val", "test"]
    assert [f.id for f in s.split("val")] == [m["frames"][1]["id"]]


def test_bad_manifests(subject):
    m = json.loads((subject / "manifest.json").read_text())
    m["frames"][0]["split"] = "holdout"
    (subject / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InputError, match="split must be 'train' or 'val' or 'test', got 'holdout'"):
        load_subject(subject)
    with pytest.raises(InputError, match="split must be"):
        save_manifest(subject, m["frames"])
    m["frames"][0]["split"] = "train"
    m["frames"][1]["id"] = "f0"
    (subject / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InputError, match="not unique"):
        load_subject(subject)
    with pytest.raises(InputError, match="subject folder not found"):
        load_subject(subject / "nope")
