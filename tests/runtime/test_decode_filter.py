"""``dhmlite decode --filter one-euro`` and ``--pose-solve fit``: files and streams, bad
frames that must not feed the filter, the decoded meshes against the filter run by hand."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch

from dhmlite.cli import main
from dhmlite.io import save_hand_model
from dhmlite.runtime.fast import FastDecoder, random_quaternions
from dhmlite.runtime.filters import one_euro
from dhmlite.runtime.stream import StreamDecoder, load_model
from tests.runtime.conftest import keypoints_of

T = 14


@pytest.fixture(scope="module")
def model(tmp_path_factory, small_hand):
    """A template folder, its fast decoder, and a noisy motion: ``T`` frames of keypoints
    moving smoothly between two poses plus 2 mm noise."""
    folder = tmp_path_factory.mktemp("filtered") / "hand_model"
    save_hand_model(small_hand, folder)
    fast = FastDecoder.from_decoder(load_model(folder))
    q = random_quaternions(2, 22, 0.5, torch.Generator().manual_seed(11))
    s = torch.linspace(0, 1, T, dtype=q.dtype)[:, None, None]
    qt = (1 - s) * q[:1] + s * q[1:]
    qt = qt / qt.norm(dim=-1, keepdim=True)
    kp = keypoints_of(load_model(folder), qt, torch.zeros(T, 3)).double().numpy()
    kp = kp + np.random.default_rng(0).normal(0, 2.0, kp.shape)
    return folder, fast, kp


def decode(fast, kp):
    return fast.from_keypoints(torch.as_tensor(kp, dtype=torch.float32)).numpy()


def test_decode_file_with_the_one_euro_filter(model, tmp_path):
    folder, fast, kp = model
    bad = kp.copy()
    bad[5, 3] = np.nan  # a bad frame: not decoded, does not feed the filter
    np.save(tmp_path / "kp.npy", bad)
    out = tmp_path / "out"
    assert main(["decode", str(folder), "-k", str(tmp_path / "kp.npy"), "-o", str(out), "--filter", "one-euro",
                 "--min-cutoff", "1.5", "--beta", "0.02", "--fps", "60", "--pose-solve", "closed"]) == 0  # fmt: skip
    v = np.load(out / "verts.npz")["verts"]
    assert v.shape == (T, fast.n_verts, 3) and np.isnan(v[5]).all()
    good = np.array([i for i in range(T) if i != 5])
    want = decode(fast, one_euro(kp[good], 1.5, 0.02, timestamps=good / 60.0))  # the gap is elapsed time
    assert np.abs(v[good] - want).max() < 1e-3
    assert np.abs(v[good] - decode(fast, kp[good])).max() > 0.1  # the filter did something
    summary = json.loads((out / "decode.json").read_text())
    assert summary["decoded"] == T - 1 and summary["bad"][0]["frame"] == 5
    assert summary["filter"] == {"name": "one-euro", "min_cutoff": 1.5, "beta": 0.02, "d_cutoff": 1.0, "fps": 60.0}
    assert summary["pose_solve"] == "closed"


def test_stream_with_the_one_euro_filter(model):
    """A stream with bad lines (not JSON, a NaN keypoint, a missing one, a time that goes
    back) and timestamps on some lines: one output per line, the bad ones errors, the good
    ones the meshes of the keypoints filtered at their times (a line's "t", else the
    previous line's time plus 1/fps; a bad line's time passes too)."""
    from dhmlite.runtime.filters import OneEuroFilter

    folder, fast, kp = model
    lines = []  # (line, index of its keypoints)
    for i in range(T):
        rec = {"keypoints": kp[i].tolist(), "id": i}
        if i % 3:
            rec["t"] = 0.04 * i + 0.01 * (i % 2)  # irregular; every third line has none
        if i == 4:
            rec["keypoints"][2] = [float("nan")] * 3
        if i == 8:
            rec["keypoints"][0] = None
        lines.append((json.dumps(rec), i))
    lines.insert(6, ("{oops", None))
    lines.append((json.dumps({"keypoints": kp[-1].tolist(), "t": 0.1}), T - 1))  # back in time
    bad = {4, 6, 9, len(lines) - 1}  # NaN, not JSON, missing, back in time
    clock, times = None, {}
    for n, (line, _) in enumerate(lines):
        t = json.loads(line).get("t") if line.startswith("{\"") else None
        if t is None:
            t = 0.0 if clock is None else clock + 1 / 30
        elif t <= clock:
            continue  # refused: the clock stays
        clock = times[n] = t

    out, err = io.StringIO(), io.StringIO()
    s = StreamDecoder(fast, "jsonl", keypoint_filter=OneEuroFilter(1.0, 0.01, fps=30.0))
    assert s.run([line for line, _ in lines], out, err) == len(bad)
    recs = [json.loads(r) for r in out.getvalue().splitlines()]
    assert len(recs) == len(lines)
    assert ["error" in r for r in recs] == [n in bad for n in range(len(lines))]
    msgs = err.getvalue()
    assert "NaN" in msgs and "JSON" in msgs and "missing" in msgs and "increase" in msgs
    good = [n for n in range(len(lines)) if n not in bad]
    got = np.array([recs[n]["verts"] for n in good])
    want = decode(fast, one_euro(kp[[lines[n][1] for n in good]], 1.0, 0.01,
                                 timestamps=np.array([times[n] for n in good])))  # fmt: skip
    assert np.abs(got - want).max() < 2e-3


def test_pose_solve_fit_decodes(model, tmp_path):
    """The fitted solve is decode's default."""
    folder, fast, kp = model
    np.save(tmp_path / "kp.npy", kp[:3])
    out = tmp_path / "fit"
    assert main(["decode", str(folder), "-k", str(tmp_path / "kp.npy"), "-o", str(out), "--filter", "one-euro"]) == 0
    v = np.load(out / "verts.npz")["verts"]
    fit = FastDecoder.from_decoder(load_model(folder), pose_solve="fit")
    assert fit.pose_solver().method == "fit"
    want = decode(fit, one_euro(kp[:3]))
    assert np.abs(v - want).max() < 1e-3
    assert np.abs(want - decode(fast, one_euro(kp[:3]))).max() > 1e-3  # the fit is another solve
    assert json.loads((out / "decode.json").read_text())["pose_solve"] == "fit"
    s = StreamDecoder(fit, "jsonl")
    o = io.StringIO()
    assert s.run([json.dumps(kp[0].tolist())], o, io.StringIO()) == 0
    assert np.abs(np.array(json.loads(o.getvalue())["verts"]) - decode(fit, kp[:1])[0]).max() < 2e-3


def test_filter_flags_are_checked(model, tmp_path, capsys):
    folder, _, kp = model
    np.save(tmp_path / "kp.npy", kp[:2])
    base = ["decode", str(folder), "-k", str(tmp_path / "kp.npy"), "-o", str(tmp_path / "o")]
    assert main([*base, "--beta", "0.1"]) == 2  # a filter setting without the filter
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--beta" in err[0] and "--filter one-euro" in err[0]
    assert main([*base, "--filter", "one-euro", "--min-cutoff", "0"]) == 2
    assert "--min-cutoff" in capsys.readouterr().err
    assert main([*base, "--filter", "one-euro", "--fps", "-3"]) == 2
    assert "--fps" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["decode", "--help"])
    out = capsys.readouterr().out
    assert all(w in out for w in ("--filter", "One Euro", "--min-cutoff", "--beta", "--fps", "--pose-solve"))
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    assert "--pose-solve" in capsys.readouterr().out


def test_the_fit_decodes_frames_with_missing_keypoints(model, tmp_path):
    """With ``--pose-solve fit`` a frame missing a few keypoints (NaN in a file, ``null`` in
    a stream) is decoded: the same mesh as the solver given the mask by hand, near the
    frame's mesh with all 21; too many missing is still a bad frame; the closed form still
    refuses any. The One Euro filter passes the missing rows through."""
    from dhmlite.pose.solver import PoseSolver

    folder, fast, kp = model
    fit = FastDecoder.from_decoder(load_model(folder), pose_solve="fit")
    gone = kp[:4].copy()
    gone[0, [3, 9]] = np.nan  # the thumb's CMC, a middle DIP
    gone[1, 0] = np.nan  # a thumb tip
    gone[2, :8] = np.nan  # 8 missing: too many
    np.save(tmp_path / "kp.npy", gone)
    out = tmp_path / "fit"
    assert main(["-q", "decode", str(folder), "-k", str(tmp_path / "kp.npy"), "-o", str(out),
                 "--pose-solve", "fit"]) == 0  # fmt: skip
    v = np.load(out / "verts.npz")["verts"]
    assert np.isfinite(v[[0, 1, 3]]).all() and np.isnan(v[2]).all()
    solver = PoseSolver(fit.hand(), method="fit")
    valid = torch.as_tensor(np.isfinite(gone[:2]).all(-1))
    pose = solver(torch.as_tensor(np.nan_to_num(gone[:2]), dtype=torch.float32), fit.bone_lengths, valid=valid)
    want = fit(pose.quaternions, pose.root).numpy()
    assert np.abs(v[:2] - want).max() < 1e-3
    full = decode(fit, kp[:2])
    assert np.abs(v[:2] - full).max() > 1e-3 and np.linalg.norm(v[:2] - full, axis=-1).mean() < 5.0
    # a stream, with the filter: a null keypoint is left to the fit; the closed form refuses it
    line = [None if not np.isfinite(r).all() else r.tolist() for r in gone[1]]
    o, e = io.StringIO(), io.StringIO()
    assert StreamDecoder(fit, "jsonl").run([json.dumps(line), json.dumps(kp[1].tolist())], o, e) == 0
    recs = [json.loads(r) for r in o.getvalue().splitlines()]
    assert all("verts" in r for r in recs), e.getvalue()
    o, e = io.StringIO(), io.StringIO()
    StreamDecoder(fast, "jsonl").run([json.dumps(line)], o, e)
    assert "error" in json.loads(o.getvalue()) and "--pose-solve fit" in e.getvalue()
    out = tmp_path / "fit_filtered"
    assert main(["-q", "decode", str(folder), "-k", str(tmp_path / "kp.npy"), "-o", str(out),
                 "--pose-solve", "fit", "--filter", "one-euro"]) == 0  # fmt: skip
    assert np.isfinite(np.load(out / "verts.npz")["verts"][[0, 1, 3]]).all()
