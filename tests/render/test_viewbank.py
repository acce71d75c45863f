"""The view bank format and `curate render` (through register_curate_render)."""

import argparse
import json

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.io import save_hand_model, save_keypoints, save_manifest, save_mesh
from dhmlite.render import FIXED_VIEWS, hand_cameras, load_views, raycast_depth, save_views
from dhmlite.render.commands import register_curate_render
from dhmlite.render.subject import frame_seed
from dhmlite.render.viewbank import ViewBank
from dhmlite.rig.hand import JOINT_NAMES, PARENTS, HandModel
from tests.render.conftest import blobs


def test_view_bank_round_trip(tmp_path, keypoints):
    verts, faces = blobs(2)
    cams, fixed = hand_cameras(keypoints, 3, (24, 20), seed=1)
    bank = ViewBank("f0", raycast_depth(verts, faces, cams), cams, fixed, 1, "scans/raw/f0.ply", {"views": 3})
    save_views(tmp_path / "f0.npz", bank)
    got = load_views(tmp_path / "f0.npz")
    assert got.frame_id == "f0" and got.image_size == (24, 20) and got.seed == 1
    assert np.array_equal(got.depth, bank.depth) and got.depth.dtype == np.float32
    assert np.allclose(got.cameras.K, cams.K) and np.allclose(got.cameras.t, cams.t)
    assert list(got.fixed) == [3, 4, 5, 6] and list(got.random) == [0, 1, 2]
    assert got.fixed_view("left") == 5 and got.settings == {"views": 3}
    assert [n for n in FIXED_VIEWS] == ["top", "bottom", "left", "right"]


def test_view_bank_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_views(tmp_path / "none.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(InputError, match="not a dhmlite-views"):
        load_views(tmp_path / "other.npz")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="broken.npz"):
        load_views(tmp_path / "broken.npz")


@pytest.fixture
def subject(tmp_path, keypoints):
    """A small subject: 3 train frames, 1 test frame, blob scans; frame t1 has a clean scan."""
    root = tmp_path / "subj"
    verts, faces = blobs(2)
    bind = np.tile(np.eye(4), (22, 1, 1))
    bind[:, :3, 3] = np.linspace(0, 100, 22)[:, None]
    weights = np.zeros((len(verts), 22))
    weights[:, 0] = 1
    save_hand_model(HandModel(verts, faces, JOINT_NAMES, PARENTS, bind, weights), root / "hand_model")
    frames = []
    for i, (fid, split) in enumerate([("t0", "train"), ("t1", "train"), ("t2", "train"), ("x0", "test")]):
        save_keypoints(root / "keypoints" / f"{fid}.pts", keypoints + [0, 0, 5 * i])
        save_mesh(root / "scans" / "raw" / f"{fid}.ply", verts + [0, 0, 5 * i], faces)
        frames.append({"id": fid, "sequence": "s", "split": split, "keypoints": f"keypoints/{fid}.pts",
                       "scan": f"scans/raw/{fid}.ply", "truth": None})  # fmt: skip
    save_mesh(root / "scans" / "clean" / "t1.ply", verts[:, [0, 1, 2]] * 0.5, faces)
    save_manifest(root, frames)
    return root


def _curate(argv):
    parser = argparse.ArgumentParser()
    register_curate_render(parser.add_subparsers(), argparse.HelpFormatter)
    args = parser.parse_args(argv)
    args.quiet = True
    return args.func(args)


def test_curate_render_writes_restartable_view_banks(subject, keypoints, capsys):
    (subject / "selection.json").write_text(json.dumps({"frames": ["t1"]}))
    assert _curate(["render", str(subject), "--views", "2", "--size", "16"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # the selection plus the test frame
    assert sorted(p.stem for p in (subject / "views").glob("*.npz")) == ["t1", "x0"]
    assert summary["rendered"] == 2 and summary["views_per_frame"] == 6
    bank = load_views(subject / "views" / "t1.npz")
    assert bank.source == "scans/clean/t1.ply" and bank.depth.shape == (6, 16, 16)
    assert bank.seed == frame_seed(0, "t1")
    # the depth is Open3D's of the clean scan from the stored cameras
    from dhmlite.io import load_mesh

    v, f = load_mesh(subject / "scans" / "clean" / "t1.ply")
    assert np.array_equal(bank.depth, raycast_depth(v, f, bank.cameras))
    cams, _ = hand_cameras(keypoints + [0, 0, 5], 2, 16, seed=frame_seed(0, "t1"))
    assert np.allclose(bank.cameras.R, cams.R)
    assert load_views(subject / "views" / "x0.npz").source == "scans/raw/x0.ply"
    # restart: nothing to do; --force renders again
    mtime = (subject / "views" / "t1.npz").stat().st_mtime_ns
    assert _curate(["render", str(subject), "--views", "2", "--size", "16"]) == 0
    assert json.loads(capsys.readouterr().out.strip())["skipped"] == 2
    assert (subject / "views" / "t1.npz").stat().st_mtime_ns == mtime
    _curate(["render", str(subject), "--views", "2", "--size", "16", "--force", "--no-test"])
    assert json.loads(capsys.readouterr().out.strip())["rendered"] == 1


def test_curate_render_frames_file_and_errors(subject, tmp_path, capsys):
    sel = tmp_path / "sel.json"
    sel.write_text(json.dumps({"frames": ["t0", "t2"], "method": "fps"}))
    _curate(["render", str(subject), "--views", "1", "--size", "12", "--frames", str(sel)])
    assert sorted(p.stem for p in (subject / "views").glob("*.npz")) == ["t0", "t2", "x0"]
    sel.write_text(json.dumps({"frames": ["t0", "nope"]}))
    with pytest.raises(InputError, match="nope"):
        _curate(["render", str(subject), "--frames", str(sel)])
    with pytest.raises(InputError, match="--size"):
        _curate(["render", str(subject), "--size", "2"])
