"""The studio's held-out sequences at the full frame rate (``truth/sequences.npz``,
``keypoints/sequences/``) and :func:`write_sequences`, which adds them to a studio written
before they existed."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dhmlite.cli import main
from dhmlite.errors import InputError
from dhmlite.io import load_subject
from dhmlite.rig.hand import KEYPOINT_TO_JOINT
from dhmlite.synth import write_sequences
from dhmlite.synth.studio import SEQUENCE_FPS

SEQUENCE_FILES = ("truth/sequences.npz", "keypoints/sequences")


def _files(folder):
    out = {}
    for name in SEQUENCE_FILES:
        p = folder / name
        for f in sorted(p.rglob("*")) if p.is_dir() else [p]:
            out[str(f.relative_to(folder))] = f.read_bytes()
    return out


def test_full_rate_frames_hold_the_kept_ones_exactly(quick_studio, quick_cfg):
    z = np.load(quick_studio / "truth" / "sequences.npz")
    t = np.load(quick_studio / "truth" / "poses.npz")
    ids, kept = [str(i) for i in z["ids"]], z["kept"]
    index = {str(i): k for k, i in enumerate(t["ids"])}
    held_out = [i for i in index if not i.startswith("train")]
    assert sorted(np.array(ids)[kept]) == sorted(held_out)  # every kept frame, nothing else
    rows = [index[i] for i in np.array(ids)[kept]]
    for key in ("rotations", "root", "joints", "angles"):
        assert np.array_equal(z[key][kept], t[key][rows]), key
    k = quick_cfg.poses.keep_every
    lo, hi = quick_cfg.poses.sequence_frames
    seqs = {str(s) for s in z["sequence"]}
    assert len(seqs) == quick_cfg.poses.n_test_sequences + quick_cfg.poses.n_val_sequences
    for s in seqs:
        sel = z["sequence"] == s
        T = int(sel.sum())
        assert lo <= T <= hi and np.array_equal(z["frame"][sel], np.arange(T))
        assert np.array_equal(z["kept"][sel], np.arange(T) % k == 0)
        # the motion is smooth at the full rate: between two kept frames, the in-between
        # frames' joints lie near the chords (a rest -> target -> rest cosine ramp)
        J = z["joints"][sel]
        assert np.linalg.norm(np.diff(J, 2, axis=0), axis=-1).max() < 2.0
    assert float(z["fps"]) == SEQUENCE_FPS


def test_full_rate_keypoints_have_the_noise_model_from_their_own_stream(quick_studio, quick_cfg):
    z = np.load(quick_studio / "truth" / "sequences.npz")
    index = json.loads((quick_studio / "keypoints" / "sequences" / "index.json").read_text())
    subject = load_subject(quick_studio)
    res, same = [], []
    for name, entry in index["sequences"].items():
        kp = np.load(quick_studio / entry["keypoints"])
        sel = z["sequence"] == name
        assert kp.shape == (sel.sum(), 21, 3) and entry["frames"] == len(kp)
        res.append(kp - z["joints"][sel][:, list(KEYPOINT_TO_JOINT)])
        lines = (quick_studio / entry["stream"]).read_text().splitlines()
        recs = [json.loads(line) for line in lines]
        assert [r["id"] for r in recs] == [str(i) for i in z["ids"][sel]]
        assert np.array_equal(np.array([r["keypoints"] for r in recs]), kp)  # exact round trip
        assert [r["t"] for r in recs] == list(np.arange(len(kp)) / SEQUENCE_FPS)
        for f in entry["kept"]:  # the kept frames' .pts keypoints carry other noise
            same.append(np.abs(kp[f] - subject.frame(recs[f]["id"]).keypoints).max())
    res = np.concatenate(res)
    assert abs(res.std() - quick_cfg.keypoints.noise_mm) < 0.05 * quick_cfg.keypoints.noise_mm
    assert abs(res.mean()) < 0.05
    assert min(same) > 0.1


@pytest.fixture
def bare_studio(quick_studio, tmp_path):
    """What write_sequences reads of a studio, without its full-rate sequences."""
    out = tmp_path / "studio"
    (out / "truth").mkdir(parents=True)
    for name in ("truth/subject.json", "truth/poses.npz", "manifest.json"):
        shutil.copy(quick_studio / name, out / name)
    return out


def test_write_sequences_rederives_the_same_files(quick_studio, bare_studio):
    before = {p: p.read_bytes() for p in bare_studio.rglob("*") if p.is_file()}
    summary = write_sequences(bare_studio)
    assert summary["kept"] == len([i for i in np.load(bare_studio / "truth" / "poses.npz")["ids"]
                                   if not str(i).startswith("train")])
    assert _files(bare_studio) == _files(quick_studio)
    assert all(p.read_bytes() == b for p, b in before.items())  # nothing it had is touched


def test_write_sequences_refuses_a_studio_it_did_not_make(bare_studio, capsys):
    z = dict(np.load(bare_studio / "truth" / "poses.npz"))
    i = int(np.flatnonzero(np.char.startswith(z["ids"].astype(str), "test_"))[3])
    z["joints"] = z["joints"].copy()
    z["joints"][i, 7, 1] += 1e-6
    np.savez(bare_studio / "truth" / "poses.npz", **z)
    with pytest.raises(InputError, match=f"joints of the kept frames differ .*\\(frame {z['ids'][i]}"):
        write_sequences(bare_studio)
    assert not (bare_studio / "truth" / "sequences.npz").exists()
    meta = json.loads((bare_studio / "truth" / "subject.json").read_text())
    meta["config"]["seed"] = 5
    (bare_studio / "truth" / "subject.json").write_text(json.dumps(meta))
    assert main(["synth", str(bare_studio), "--sequences-only"]) == 2
    assert "digest" in capsys.readouterr().err
    assert main(["synth", str(bare_studio), "--sequences-only", "--quick"]) == 2
    assert "--quick" in capsys.readouterr().err
