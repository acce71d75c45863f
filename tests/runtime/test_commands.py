"""``dhmlite decode`` and ``dhmlite export``: file and streaming modes, bad frames that must
not stop the stream, bad input that must exit 2 with one line."""

from __future__ import annotations

import io
import json
import logging
import subprocess
import sys

import numpy as np
import pytest
import torch

from dhmlite.cli import main
from dhmlite.errors import InputError
from dhmlite.io import save_hand_model, write_pts
from dhmlite.runtime.fast import FastDecoder, random_quaternions
from dhmlite.runtime.stream import StreamDecoder, load_model, read_frames
from tests.runtime.conftest import keypoints_of

#: the toy hands' frames are random rotations, not a hand's poses (no hinges, no limits):
#: they are decoded by the closed form, which reproduces them; the fit is tested apart
DECODE = ["decode", "--pose-solve", "closed"]


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory, small_hand):
    folder = tmp_path_factory.mktemp("model") / "hand_model"
    save_hand_model(small_hand, folder)
    return folder


@pytest.fixture(scope="module")
def fast_and_frames(model_dir):
    dec = load_model(model_dir)
    q = random_quaternions(5, 22, 0.5, torch.Generator().manual_seed(5))
    kp = keypoints_of(dec, q, torch.randn(5, 3, generator=torch.Generator().manual_seed(6)) * 10).float()
    fast = FastDecoder.from_decoder(dec)
    return fast, kp.numpy().astype(np.float64), fast.from_keypoints(kp).numpy()


def test_decode_file_writes_verts_and_meshes(model_dir, fast_and_frames, tmp_path):
    fast, kp, ref = fast_and_frames
    bad = kp.copy()
    bad[2, 7] = np.nan
    np.save(tmp_path / "kp.npy", bad)
    out = tmp_path / "out"
    assert main([*DECODE, str(model_dir), "--keypoints", str(tmp_path / "kp.npy"), "--out", str(out),
                 "--meshes", "ply"]) == 0  # fmt: skip
    data = np.load(out / "verts.npz")
    v = data["verts"]
    assert v.shape == (5, fast.n_verts, 3) and v.dtype == np.float32
    good = [0, 1, 3, 4]
    assert np.abs(v[good] - ref[good]).max() < 1e-3
    assert np.isnan(v[2]).all()
    summary = json.loads((out / "decode.json").read_text())
    assert summary["decoded"] == 4 and summary["bad"][0]["frame"] == 2
    assert "NaN" in summary["bad"][0]["error"] and "b_r_index1" in summary["bad"][0]["error"]
    assert sorted(p.name for p in (out / "meshes").iterdir()) == [f"{i:06d}.ply" for i in good]


@pytest.fixture(scope="module")
def arched_model(tmp_path_factory, arched_hand):
    """A template whose palm arches (so it has a handedness), right-hand frames and their
    meshes decoded as right hands."""
    folder = tmp_path_factory.mktemp("arched") / "hand_model"
    save_hand_model(arched_hand, folder)
    dec = load_model(folder)
    fast = FastDecoder.from_decoder(dec)
    q = random_quaternions(5, 22, 0.5, torch.Generator().manual_seed(7))
    kp = keypoints_of(dec, q, torch.randn(5, 3, generator=torch.Generator().manual_seed(8)) * 10).float()
    return folder, fast, kp.numpy().astype(np.float64), fast.from_keypoints(kp).numpy()


def test_decode_refuses_a_left_file_given_as_right(arched_model, tmp_path, capsys):
    """A file of mirrored (left-hand) frames decoded as right exits 2 naming the file and
    --side left; with --side left its meshes are the right hand's mirrored; a single
    mirrored frame in a right-hand file is reported as a bad frame, the others decoded."""
    folder, fast, kp, ref = arched_model
    left = kp * np.array([-1.0, 1.0, 1.0])
    np.save(tmp_path / "left.npy", left)
    assert main([*DECODE, str(folder), "-k", str(tmp_path / "left.npy"), "-o", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "left.npy" in err[0] and "--side left" in err[0], err
    assert main([*DECODE, str(folder), "-k", str(tmp_path / "left.npy"), "-o", str(tmp_path / "b"),
                 "--side", "left"]) == 0  # fmt: skip
    got = np.load(tmp_path / "b" / "verts.npz")
    assert np.abs(got["verts"] - ref * np.array([-1.0, 1.0, 1.0])).max() < 1e-3
    assert (got["faces"] == fast.faces.numpy()[:, ::-1]).all()
    mixed = kp.copy()
    mixed[3] = left[3]
    np.save(tmp_path / "mixed.npy", mixed)
    assert main([*DECODE, str(folder), "-k", str(tmp_path / "mixed.npy"), "-o", str(tmp_path / "c")]) == 0
    v = np.load(tmp_path / "c" / "verts.npz")["verts"]
    assert np.isnan(v[3]).all() and np.abs(v[[0, 1, 2, 4]] - ref[[0, 1, 2, 4]]).max() < 1e-3
    bad = json.loads((tmp_path / "c" / "decode.json").read_text())["bad"]
    assert [b["frame"] for b in bad] == [3] and "left hand" in bad[0]["error"]


def test_stream_reports_a_mirrored_frame_and_goes_on(arched_model):
    _, fast, kp, ref = arched_model
    lines = [json.dumps(kp[0].tolist()), json.dumps((kp[1] * [-1.0, 1.0, 1.0]).tolist()), json.dumps(kp[2].tolist())]
    out, err = io.StringIO(), io.StringIO()
    assert StreamDecoder(fast, "jsonl").run(lines, out, err) == 1
    recs = [json.loads(r) for r in out.getvalue().splitlines()]
    assert "left hand" in recs[1]["error"] and 'side="left"' in recs[1]["error"]
    assert np.abs(np.array(recs[2]["verts"]) - ref[2]).max() < 2e-3
    assert err.getvalue().startswith("dhmlite decode: frame 1: looks like a left hand")


def test_a_template_decodes_by_skinning_alone_and_says_so(model_dir, caplog):
    """``load_model`` on a hand_model/ folder: the template posed by LBS alone (a NumPy
    reference, no correctives) and a warning that no trained model is used."""
    from dhmlite.io import load_hand_model
    from tests.runtime.conftest import make_decoder
    from tests.runtime.test_runtime import reference_decode

    with caplog.at_level(logging.WARNING):
        dec = load_model(model_dir)
    assert "no trained model" in caplog.text and "skinning alone" in caplog.text
    gen = torch.Generator().manual_seed(9)
    q = random_quaternions(3, 22, 0.6, gen)
    root = torch.randn(3, 3, generator=gen) * 30
    ref = reference_decode(make_decoder(load_hand_model(model_dir), "none"), q, root)
    with torch.no_grad():
        assert np.abs(dec(q, root).double().numpy() - ref).max() < 1e-4


def test_a_subject_folder_decodes_with_the_subjects_bone_lengths(small_hand, tmp_path, caplog):
    """A subject whose keypoints are a hand 1.1x the template's: the decoder's bone lengths
    are 1.1x the template's (mean over its frames), its skeleton re-proportioned to them."""
    from dhmlite.io import load_hand_model
    from dhmlite.model.decoder import Decoder

    folder = tmp_path / "subject"
    save_hand_model(small_hand, folder / "hand_model")
    hand = load_hand_model(folder / "hand_model")
    big = hand.with_bone_lengths(hand.bone_lengths() * 1.1)
    q = random_quaternions(4, 22, 0.5, torch.Generator().manual_seed(10))
    q[:, 1] = torch.tensor([1.0, 0, 0, 0])  # thumb0 at rest: |thumb CMC - wrist| is the bind's
    kp = keypoints_of(Decoder(big, correctives="none"), q).double().numpy()
    (folder / "keypoints").mkdir()
    for i in range(len(kp)):
        write_pts(folder / "keypoints" / f"{i:03d}.pts", kp[i])
    with caplog.at_level(logging.WARNING):
        dec = load_model(folder)
    assert "no trained model" in caplog.text and "bone lengths" in caplog.text
    assert dec.pose_mlp is None and dec.identity_mlp is None
    assert np.abs(dec.bone_lengths.double().numpy() - 1.1 * hand.bone_lengths()).max() < 1e-3
    assert np.abs(dec.bind.double().numpy() - big.bind).max() < 1e-3


def test_export_side_left(arched_model, tmp_path, capsys):
    """``export --side left``: OBJ meshes and the glTF's skin posed by its animation (read
    by pygltflib) are the right hand's mirrored; without it the left frames are refused."""
    from tests.runtime.test_export import _gltf_lbs

    folder, fast, kp, ref = arched_model
    np.save(tmp_path / "left.npy", kp * np.array([-1.0, 1.0, 1.0]))
    mirrored = ref * np.array([-1.0, 1.0, 1.0])
    args = ["export", str(folder), "-k", str(tmp_path / "left.npy"), "--pose-solve", "closed"]  # the toy: see DECODE
    assert main(args + ["-f", "obj", "-o", str(tmp_path / "a")]) == 2
    assert "--side left" in capsys.readouterr().err
    assert main(args + ["-f", "obj", "-o", str(tmp_path / "objs"), "--side", "left"]) == 0
    import trimesh

    m = trimesh.load(tmp_path / "objs" / "000001.obj", process=False, force="mesh")
    assert np.abs(np.asarray(m.vertices) - mirrored[1]).max() < 1e-3
    assert (np.asarray(m.faces) == fast.faces.numpy()[:, ::-1]).all()
    assert main(args + ["-f", "gltf", "-o", str(tmp_path / "h.glb"), "--side", "left"]) == 0
    for f in (0, 3):
        posed, _, _ = _gltf_lbs(tmp_path / "h.glb", frame=f)
        assert np.abs(posed * 1e3 - mirrored[f]).max() < 1e-2, f


def test_read_frames_formats(fast_and_frames, tmp_path):
    _, kp, _ = fast_and_frames
    (tmp_path / "a.json").write_text(json.dumps([k.tolist() for k in kp]))
    (tmp_path / "b.json").write_text(json.dumps({"keypoints": kp[0].tolist(), "units": "mm"}))
    np.savez(tmp_path / "c.npz", keypoints=kp, valid=np.ones((5, 21), bool))
    (tmp_path / "pts").mkdir()
    for i in range(2):
        write_pts(tmp_path / "pts" / f"f{i}.pts", kp[i])
    np.save(tmp_path / "m.npy", kp / 1000.0)  # metres: converted with a warning
    for name, n in [("a.json", 5), ("b.json", 1), ("c.npz", 5), ("pts", 2)]:
        got, valid, names = read_frames(tmp_path / name)
        assert got.shape == (n, 21, 3) and valid.all() and len(names) == n
        assert np.abs(got - kp[:n]).max() < 1e-6
    with pytest.warns(UserWarning, match="m"):
        got, _, _ = read_frames(tmp_path / "m.npy")
    assert np.abs(got - kp).max() < 1e-6


def test_read_frames_units_per_frame_not_from_the_travel(fast_and_frames, tmp_path):
    """A capture in metres that moves 0.6 m, or in centimetres that moves 50 cm, is read in
    mm with its root where it was (the units come from each frame's hand size); a capture
    whose frames disagree is refused, naming the file and the frames."""
    _, kp, _ = fast_and_frames
    moved = kp + np.linspace(0, 600.0, len(kp))[:, None, None] * np.array([1.0, 0.2, 0.0])
    for units, scale in (("m", 1e-3), ("cm", 0.1)):
        np.save(tmp_path / f"{units}.npy", moved * scale)
        with pytest.warns(UserWarning, match=f"looks like {units}"):
            got, _, _ = read_frames(tmp_path / f"{units}.npy")
        assert np.abs(got - moved).max() < 1e-6, units
    mixed = moved.copy()
    mixed[2] *= 1e-3
    np.save(tmp_path / "mixed.npy", mixed)
    with pytest.raises(InputError, match=r"mixed\.npy: .*frame\(s\) 2 .*m"):
        read_frames(tmp_path / "mixed.npy")


def test_decode_refuses_keypoints_of_another_size_than_the_template(model_dir, fast_and_frames, tmp_path,
                                                                   capsys):
    """Keypoints 3x the template's bone lengths (in mm, so no unit guess catches them)
    exit 2, naming the file and the ratio; --units says what they are."""
    _, kp, ref = fast_and_frames
    np.save(tmp_path / "big.npy", kp * 3.0)
    assert main([*DECODE, str(model_dir), "-k", str(tmp_path / "big.npy"), "-o", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "big.npy" in err[0] and "3.0x" in err[0] and "--units" in err[0], err
    np.save(tmp_path / "cm.npy", kp / 10.0)
    assert main([*DECODE, str(model_dir), "-k", str(tmp_path / "cm.npy"), "-o", str(tmp_path / "b"),
                 "--units", "cm"]) == 0  # fmt: skip
    assert np.abs(np.load(tmp_path / "b" / "verts.npz")["verts"] - ref).max() < 1e-3
    out, err = io.StringIO(), io.StringIO()  # a stream: that frame reported, the next decoded
    assert StreamDecoder(fast_and_frames[0], "jsonl").run([json.dumps((kp[0] * 3).tolist()),
                                                          json.dumps(kp[1].tolist())], out, err) == 1
    assert "frame 0: the hand is 3.0x the size" in err.getvalue()


def test_read_frames_real_capture(real_data):
    kp, valid, names = read_frames(real_data / "keypoints" / "handyjs_poses_right_25.npz")
    assert kp.shape == (55, 21, 3) and valid.all() and len(set(names)) == 55


def test_stream_goes_on_after_bad_lines(fast_and_frames):
    fast, kp, ref = fast_and_frames
    nan = kp[1].tolist()
    nan[4] = [float("nan")] * 3
    missing = kp[2].tolist()
    missing[0] = None
    lines = [
        json.dumps(kp[0].tolist()),
        "{not json",
        json.dumps(nan),  # NaN (Python's json writes it; so do browsers' JSON.stringify as null)
        json.dumps(kp[1].tolist()[:20]),
        json.dumps({"keypoints": missing, "id": "m"}),
        "",
        json.dumps({"keypoints": (kp[3] / 1000).tolist()}),  # metres without "units"
        json.dumps({"keypoints": (kp[3] / 1000).tolist(), "units": "m", "id": 7}),
        json.dumps(["a"] * 21),
    ]
    out, err = io.StringIO(), io.StringIO()
    s = StreamDecoder(fast, "jsonl")
    assert s.run(lines, out, err) == 6
    recs = [json.loads(r) for r in out.getvalue().splitlines()]
    assert [("verts" in r) for r in recs] == [True, False, False, False, False, False, True, False]
    assert np.abs(np.array(recs[0]["verts"]) - ref[0]).max() < 2e-3
    assert np.abs(np.array(recs[6]["verts"]) - ref[3]).max() < 2e-3 and recs[6]["id"] == 7
    assert recs[4]["id"] == "m" and "b_r_thumb_null" in recs[4]["error"]
    msgs = err.getvalue().splitlines()
    assert len(msgs) == 6 and all(m.startswith("dhmlite decode: frame ") for m in msgs)
    assert "JSON" in msgs[0] and "NaN" in msgs[1] and "21" in msgs[2] and "mm" in msgs[4]

    bout = io.BytesIO()
    s = StreamDecoder(fast, "f32")
    s.run(lines, bout, io.StringIO())
    frames = np.frombuffer(bout.getvalue(), dtype="<f4").reshape(-1, fast.n_verts, 3)
    assert len(frames) == 8  # one frame out per line in
    assert np.abs(frames[0] - ref[0]).max() < 1e-3 and np.isnan(frames[1]).all()


def test_stream_through_the_cli(model_dir, fast_and_frames):
    fast, kp, ref = fast_and_frames
    text = "\n".join([json.dumps(kp[0].tolist()), "oops", json.dumps(kp[4].tolist())]) + "\n"
    r = subprocess.run([sys.executable, "-m", "dhmlite", *DECODE, str(model_dir), "--keypoints", "-"],
                       input=text.encode(), capture_output=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr.decode()
    frames = np.frombuffer(r.stdout, dtype="<f4").reshape(-1, fast.n_verts, 3)
    assert len(frames) == 3
    assert np.abs(frames[2] - ref[4]).max() < 1e-3
    assert "frame 1: not valid JSON" in r.stderr.decode()


def test_export_command(model_dir, fast_and_frames, tmp_path, capsys):
    _, kp, ref = fast_and_frames
    np.save(tmp_path / "kp.npy", kp[:2])
    assert main(["export", str(model_dir), "-f", "gltf", "-o", str(tmp_path / "h.glb"),
                 "-k", str(tmp_path / "kp.npy"), "--pose-solve", "closed"]) == 0  # fmt: skip
    assert "animation of 2 frames" in capsys.readouterr().out
    assert main(["export", str(model_dir), "-f", "obj", "-o", str(tmp_path / "objs"),
                 "-k", str(tmp_path / "kp.npy"), "--pose-solve", "closed"]) == 0  # fmt: skip
    import trimesh

    m = trimesh.load(tmp_path / "objs" / "000001.obj", process=False, force="mesh")
    assert np.abs(np.asarray(m.vertices) - ref[1]).max() < 1e-3
    assert main(["export", str(model_dir), "-f", "ply", "-o", str(tmp_path / "rest")]) == 0
    assert (tmp_path / "rest" / "rest.ply").exists()


def test_bad_input_exits_2_with_one_line(model_dir, tmp_path, capsys):
    assert main(["decode", str(tmp_path / "nope"), "--keypoints", "x.npy"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]
    np.save(tmp_path / "bad.npy", np.zeros((3, 20, 3)))
    assert main(["decode", str(model_dir), "--keypoints", str(tmp_path / "bad.npy")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.npy" in err[0] and "21" in err[0]
    (tmp_path / "bad.json").write_text("[1, 2")
    assert main(["export", str(model_dir), "-f", "gltf", "-k", str(tmp_path / "bad.json"),
                 "-o", str(tmp_path / "h.glb")]) == 2  # fmt: skip
    assert "bad.json" in capsys.readouterr().err
    assert not (tmp_path / "h.glb").exists()


def test_help_explains(capsys):
    for cmd, words in (("decode", ("Streaming", "f32", "NaN")), ("export", ("inverse bind matrices", "onnx"))):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert all(w in out for w in words), (cmd, out)


def test_commands_that_pose_from_keypoints_solve_by_the_fit_by_default():
    from dhmlite.cli import build_parser

    parser = build_parser()
    for argv in (["decode", "RUN", "-k", "x.npy"], ["export", "RUN", "-f", "obj"], ["view", "RUN"], ["evaluate", "RUN"]):
        assert parser.parse_args(argv).pose_solve == "fit", argv
        assert parser.parse_args(argv + ["--pose-solve", "closed"]).pose_solve == "closed", argv
