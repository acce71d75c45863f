"""Keypoints from scans alone (`curate keypoints`, dhmlite.register.align and
scan_keypoints): against scans whose joints are known by construction (the template
re-proportioned, posed and turned by a known transform, with a forearm), their mirror
images, and inputs that are not one hand in millimetres."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dhmlite.curate.keypoints import prepare_scan
from dhmlite.errors import InputError
from dhmlite.io import save_hand_model
from dhmlite.io.keypoints import read_pts, write_pts
from dhmlite.io.meshes import save_mesh
from dhmlite.register import ArticulatedModel, RegistrationError
from dhmlite.register.scan_keypoints import scan_keypoints
from dhmlite.rig.hand import KEYPOINT_TO_JOINT
from dhmlite.rig.kinematics import axis_angle_to_matrix
from dhmlite.synth import build_template
from dhmlite.synth.template import TemplateConfig

D = torch.float64
MIRROR = np.array([-1.0, 1.0, 1.0])
TIPS = [5, 9, 13, 17, 21]


@pytest.fixture(scope="module")
def hand():
    return build_template(TemplateConfig(grid_mm=1.6, target_verts=2500))


def curled(hand, curl: float, seed: int) -> torch.Tensor:
    """``(22, 3, 3)``: every finger joint flexed by ``curl`` radians (+-10%), the thumb half
    as much, b_r_thumb0 and the tips at rest."""
    rng = np.random.default_rng(seed)
    rv = np.zeros((22, 3))
    rv[:, 2] = -curl * rng.uniform(0.9, 1.1, 22)
    rv[[2, 3, 4], 2] *= 0.5
    rv[[0, 1] + TIPS] = 0
    return axis_angle_to_matrix(torch.as_tensor(rv))


def subject_scan(hand, curl: float, seed: int, forearm_mm: float = 60.0, bones_seed: int | None = None,
                 palm: float = 1.0):
    """A scan of a known hand: the template with its palm ``palm`` times as wide and each
    bone 0.94 or 1.06 as long, posed at ``curl`` (bones drawn with ``bones_seed``, default
    ``seed``), a forearm (a capped cylinder) at the wrist, the whole turned by a random
    rotation and moved (the forearm is a part of its own, as a gap at the wrist leaves it).
    Returns ``(verts, faces, true keypoints (21, 3))``."""
    import trimesh

    rng = np.random.default_rng(seed)
    L = hand.bone_lengths() * np.where(np.random.default_rng(bones_seed or seed).random(22) < 0.5, 0.94, 1.06)
    L[TIPS] = hand.bone_lengths()[TIPS]
    subject = hand.with_palm_width(palm).with_bone_lengths(np.where(hand.parents >= 0, L, 1.0))
    model = ArticulatedModel(subject)
    x = torch.zeros(model.n_params, dtype=D)
    R = curled(hand, curl, seed)
    with torch.no_grad():
        v = model.verts(R, torch.zeros(3, dtype=D), x).numpy()
        G = model.transforms(R, torch.zeros(3, dtype=D), x).numpy()
    hand_mesh = trimesh.Trimesh(v, hand.faces, process=False)
    axis, wrist = G[0, :3, 0], G[0, :3, 3]  # the wrist's +x points to the elbow
    cyl = trimesh.creation.cylinder(radius=22.0, height=forearm_mm, sections=40)
    z = np.array([0.0, 0.0, 1.0])
    turn = trimesh.geometry.align_vectors(z, axis)
    cyl.apply_transform(turn)
    cyl.apply_translation(wrist + axis * (forearm_mm / 2 + 8.0))
    mesh = trimesh.util.concatenate([hand_mesh, cyl])
    Q = axis_angle_to_matrix(torch.as_tensor(rng.normal(0, 1.2, 3))).numpy()
    t = rng.normal(0, 50, 3)
    joints = G[:, :3, 3][list(KEYPOINT_TO_JOINT)] @ Q.T + t
    return np.asarray(mesh.vertices) @ Q.T + t, np.asarray(mesh.faces), joints


@pytest.mark.parametrize("curl,seed", [(0.15, 0), (0.8, 1)])
def test_keypoints_of_a_turned_hand_with_a_forearm(hand, tmp_path, curl, seed):
    """Flat and half-closed, turned any way: the template finds the hand, its side and its
    joints (bones 6% off the template's, recovered by the fit)."""
    v, f, truth = subject_scan(hand, curl, seed)
    path = tmp_path / "scan.ply"
    save_mesh(path, v, f)
    points, normals, notes = prepare_scan(path)
    r = scan_keypoints(hand, points, normals, where=str(path))
    err = np.linalg.norm(r.keypoints - truth, axis=1)
    assert r.hand == "right"
    assert err.mean() < 2.0, err.round(1)
    assert np.percentile(err, 95) < 5.0, err.round(1)
    assert r.fit_mm < 1.0
    assert r.confidence.min() >= 0.01 and r.confidence.mean() > 0.7


def test_the_threaded_search_equals_the_sequential_one(hand, tmp_path):
    """The placements' first round and the probes run on two threads by default: the same
    keypoints, fit and confidences as on one."""
    from dhmlite.register.scan_keypoints import ScanKeypointSettings

    v, f, _ = subject_scan(hand, 0.5, 2)
    path = tmp_path / "scan.ply"
    save_mesh(path, v, f)
    points, normals, _ = prepare_scan(path)
    assert ScanKeypointSettings().threads == 2
    one = scan_keypoints(hand, points, normals, ScanKeypointSettings(threads=1))
    two = scan_keypoints(hand, points, normals, ScanKeypointSettings(threads=2))
    np.testing.assert_allclose(two.keypoints, one.keypoints, atol=1e-9)
    np.testing.assert_allclose(two.confidence, one.confidence, atol=1e-9)
    assert two.fit_mm == pytest.approx(one.fit_mm, abs=1e-9) and two.tries == one.tries


def _keypoints_of(hand, tmp_path, v, f, name):
    path = tmp_path / name
    save_mesh(path, v, f)
    points, normals, _ = prepare_scan(path)
    return scan_keypoints(hand, points, normals, where=str(path))


def test_a_mirrored_scan_is_found_left_and_gives_mirrored_keypoints(hand, tmp_path):
    """The mirror image of a right-hand scan is found left, and its keypoints are the
    mirror image of the right scan's, joint for joint."""
    v, f, truth = subject_scan(hand, 0.15, 0)
    right = _keypoints_of(hand, tmp_path, v, f, "right.ply")
    r = _keypoints_of(hand, tmp_path, v * MIRROR, f[:, ::-1], "left.ply")
    assert right.hand == "right" and r.hand == "left"
    np.testing.assert_allclose(r.keypoints, right.keypoints * MIRROR, atol=0.01)
    np.testing.assert_allclose(r.confidence, right.confidence, atol=1e-3)
    err = np.linalg.norm(r.keypoints - truth * MIRROR, axis=1)
    assert err.mean() < 2.0, err.round(1)
    out = tmp_path / "left.pts"
    write_pts(out, r.keypoints, scores=r.confidence, hand=r.hand)
    kp, valid, score = read_pts(out, hand="left")
    np.testing.assert_allclose(kp, r.keypoints)
    assert valid.all()
    with pytest.raises(InputError, match="right hand needs all 21 rows"):
        read_pts(out, hand="right")


def test_keypoints_of_a_half_closed_hand(hand, tmp_path):
    """A half-closed hand (curl 0.5). Its ring and pinky DIPs stopped nearly straight up to
    dhmlite 0.2.5 (tips 6 mm off, a known miss); 0.2.6 comes within 0.60 mm on average."""
    v, f, truth = subject_scan(hand, 0.5, 3)
    r = _keypoints_of(hand, tmp_path, v, f, "scan.ply")
    err = np.linalg.norm(r.keypoints - truth, axis=1)
    assert err.mean() < 2.0 and np.percentile(err, 95) < 5.0, err.round(1)


def _sphere(radius=40.0):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _box():
    import trimesh

    m = trimesh.creation.box(extents=(180.0, 80.0, 30.0)).subdivide().subdivide().subdivide()
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_not_a_hand_is_refused_or_flagged(hand, tmp_path, shape):
    """Never a confident wrong answer: a sphere or a box raises, or comes back flagged."""
    v, f = _sphere() if shape == "sphere" else _box()
    path = tmp_path / f"{shape}.ply"
    save_mesh(path, v, f)
    points, normals, _ = prepare_scan(path)
    try:
        r = scan_keypoints(hand, points, normals, where=str(path))
    except RegistrationError as e:
        assert str(path) in str(e) and "not a hand" in str(e)
    else:
        assert r.warnings and r.confidence.mean() < 0.5, (r.fit_mm, r.confidence.mean())


def test_two_hands_and_metres_are_refused_naming_the_file(hand, tmp_path):
    v, f, _ = subject_scan(hand, 0.3, 5)
    two = tmp_path / "two.ply"
    save_mesh(two, np.concatenate([v, v + 400.0]), np.concatenate([f, f + len(v)]))
    with pytest.raises(InputError, match="2 hand-sized parts") as e:
        prepare_scan(two)
    assert "two.ply" in str(e.value)
    metres = tmp_path / "metres.ply"
    save_mesh(metres, v / 1000.0, f)
    with pytest.raises(InputError) as e:
        prepare_scan(metres)
    assert "metres.ply" in str(e.value) and "m" in str(e.value)


def test_curate_keypoints_writes_pts_and_a_report_and_resumes(hand, tmp_path, capsys):
    """The command on a scans-only subject folder: a .pts and a report entry per scan, one
    shared skeleton, a second run resumes (nothing refitted), existing keypoints kept."""
    from dhmlite.cli import EXIT_INPUT, main

    root = tmp_path / "subject"
    save_hand_model(hand, root / "hand_model")
    truths = {}
    for k, curl in enumerate((0.1, 0.4, 0.7)):
        v, f, truth = subject_scan(hand, curl, 10 + k, bones_seed=7)
        save_mesh(root / "scans" / "raw" / f"s{k}.ply", v, f)
        truths[f"s{k}"] = truth
    raw_before = {p.name: p.read_bytes() for p in (root / "scans" / "raw").iterdir()}
    assert main(["curate", "keypoints", str(root)]) == 0
    rep = json.loads((root / "keypoints_report.json").read_text())
    assert sorted(rep["scans"]) == ["s0", "s1", "s2"]
    assert all(e["status"] == "done" for e in rep["scans"].values())
    lengths = [e["bone_lengths_mm"] for e in rep["scans"].values()]
    assert lengths[0] == lengths[1] == lengths[2]  # one skeleton for the subject
    assert len({e["palm_width"] for e in rep["scans"].values()}) == 1  # one palm too
    assert abs(rep["subject_palm_width"] - 1.0) < 0.03  # the scans' palm is the template's
    for fid, truth in truths.items():
        kp, valid, conf = read_pts(root / "keypoints" / f"{fid}.pts")
        assert np.linalg.norm(kp - truth, axis=1).mean() < 2.0
        assert valid.all() and (conf > 0).all()
    assert {p.name: p.read_bytes() for p in (root / "scans" / "raw").iterdir()} == raw_before
    mtimes = {p.name: p.stat().st_mtime_ns for p in (root / "keypoints").iterdir()}
    assert main(["curate", "keypoints", str(root)]) == 0  # resumes: nothing to do
    assert {p.name: p.stat().st_mtime_ns for p in (root / "keypoints").iterdir()} == mtimes
    # a run stopped between the two passes: s0 fitted, its file not yet written; resumed
    # with --independent, s0's keypoints come from its own fit, read back from the report
    rep["scans"]["s0"]["status"] = "fitted"
    (root / "keypoints_report.json").write_text(json.dumps(rep))
    (root / "keypoints" / "s0.pts").unlink()
    assert main(["curate", "keypoints", str(root), "--independent"]) == 0
    kp, valid, conf = read_pts(root / "keypoints" / "s0.pts")
    assert valid.all() and (conf > 0).all()
    assert np.linalg.norm(kp - truths["s0"], axis=1).mean() < 2.0
    # a subject that has keypoints of its own keeps them
    (root / "keypoints_report.json").unlink()
    assert main(["curate", "keypoints", str(root)]) == EXIT_INPUT
    assert "exist already" in capsys.readouterr().err


def test_worker_processes_give_the_keypoints_of_one_process(hand, tmp_path):
    """``workers=2``: scans fitted and refitted in two single-threaded processes give the
    keypoint files, fits and skeleton that one process on two threads gives."""
    from dhmlite.curate.keypoints import keypoints_subject
    from dhmlite.io.subject import MANIFEST

    root = tmp_path / "subject"
    save_hand_model(hand, root / "hand_model")
    for k, curl in enumerate((0.1, 0.5, 0.8)):
        v, f, _ = subject_scan(hand, curl, 20 + k, bones_seed=9)
        save_mesh(root / "scans" / "raw" / f"s{k}.ply", v, f)
    assert not (root / MANIFEST).exists()
    reports = {}
    for workers in (1, 2):
        reports[workers] = keypoints_subject(root, out=tmp_path / f"w{workers}", progress=False, workers=workers)
    one, two = reports[1]["scans"], reports[2]["scans"]
    assert sorted(one) == sorted(two) == ["s0", "s1", "s2"]
    assert reports[1]["subject_bone_lengths_mm"] == reports[2]["subject_bone_lengths_mm"]
    for fid in ("s0", "s1", "s2"):
        assert one[fid]["status"] == two[fid]["status"] == "done"
        assert two[fid]["fit_mm"] == pytest.approx(one[fid]["fit_mm"], abs=1e-6)
        a, b = (read_pts(tmp_path / f"w{w}" / f"{fid}.pts") for w in (1, 2))
        np.testing.assert_allclose(b[0], a[0], atol=1e-6)
        np.testing.assert_allclose(b[2], a[2], atol=1e-6)


def test_one_scan_with_workers_runs_here_on_its_own_threads(hand, tmp_path, monkeypatch):
    """No pool for a single scan: it runs in this process with the settings' threads (two
    by default), not on the one thread a worker process gets."""
    import dhmlite.curate.keypoints as K
    from dhmlite.register.scan_keypoints import ScanKeypointSettings

    seen = []

    def fit_job(job):
        seen.append(job[-1])
        return job[1], {"scan": str(job[2]), "status": "failed", "error": "stub", "seconds": 0.0}

    monkeypatch.setattr(K, "_fit_job", fit_job)
    jobs = [("s0", tmp_path / "s0.ply", tmp_path / "s0.pts")]
    K.keypoints_for_scans(jobs, tmp_path / "report.json", hand, progress=False, workers=2)
    assert len(seen) == 1 and (seen[0] or ScanKeypointSettings()).threads == 2


def test_subject_lengths_are_medians_over_the_scans_that_fit(hand):
    """Each bone's median over the scans that fit; a loosely fitting scan does not count."""
    from types import SimpleNamespace

    from dhmlite.register.scan_keypoints import subject_lengths

    L0 = hand.bone_lengths()
    scales = [1.0, 1.02, 1.04, 1.06, 1.08]
    results = [SimpleNamespace(fit_mm=1.0, bone_lengths=L0 * c) for c in scales]
    results.append(SimpleNamespace(fit_mm=2.5, bone_lengths=L0 * 3.0))  # loose: left out
    out = subject_lengths(results, hand)
    np.testing.assert_allclose(out[1:], 1.04 * L0[1:])
    assert out[0] == 0.0


def test_subject_palm_width_is_the_median_over_the_scans_that_fit():
    from types import SimpleNamespace

    from dhmlite.register.scan_keypoints import subject_palm_width

    results = [SimpleNamespace(fit_mm=1.0, palm_width=w) for w in (0.98, 1.05, 1.01, 1.03, 1.0)]
    results.append(SimpleNamespace(fit_mm=2.5, palm_width=1.5))  # loose: left out
    assert subject_palm_width(results) == pytest.approx(1.01)
    with pytest.raises(InputError, match="no scan"):
        subject_palm_width([])


def test_a_wider_palm_is_measured(hand, tmp_path):
    """A scan of a hand whose palm is 8% wider than the template's: the registration
    finds the width, and the keypoints are as close as for a palm of the template's."""
    v, f, truth = subject_scan(hand, 0.4, 3, palm=1.08)
    path = tmp_path / "wide.ply"
    save_mesh(path, v, f)
    points, normals, _ = prepare_scan(path)
    r = scan_keypoints(hand, points, normals, where=str(path))
    assert r.palm_width == pytest.approx(1.08, abs=0.025)
    assert np.linalg.norm(r.keypoints - truth, axis=1).mean() < 1.5


def test_a_digit_that_fits_loosely_lowers_its_own_keypoints_confidence():
    """The digit factor: 1 up to good_fit_mm (1.5), 0 from max_fit_mm (3.0), linear
    between; only that digit's keypoints, never the wrist's."""
    from dhmlite.register.scan_keypoints import ScanKeypointSettings, digit_factors
    from dhmlite.rig.hand import KEYPOINT_NAMES

    s = ScanKeypointSettings()
    f = digit_factors({"thumb": 1.0, "index": 2.25, "middle": 3.5, "ring": 1.5, "pinky": float("nan")}, s)
    by_name = dict(zip(KEYPOINT_NAMES, f, strict=True))
    assert by_name["b_r_thumb_null"] == by_name["b_r_thumb1"] == 1.0
    assert by_name["b_r_index1"] == by_name["b_r_index_null"] == pytest.approx(0.5)
    assert by_name["b_r_middle2"] == 0.0
    assert by_name["b_r_ring3"] == 1.0 and by_name["b_r_pinky2"] == 1.0 and by_name["b_r_wrist"] == 1.0
