"""Pose selection: distances against SciPy's rotations and slow loops, FPS against an
obvious implementation, coverage against hand-counted cases, the search against random."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dhmlite.curate.select import (
    SelectSettings,
    coverage,
    farthest_point_sampling,
    geodesic_angles,
    grasp_scores,
    lever_weights,
    pose_distance,
    rom_coverage,
    rotation_vectors,
    select_poses,
)
from dhmlite.errors import InputError
from dhmlite.io.selection import read_selection
from dhmlite.rig.hand import JOINT_NAMES, PARENTS


def _quats(rotvecs):
    """(N, J, 3) rotation vectors -> (N, J, 4) quaternions (w, x, y, z) via SciPy."""
    xyzw = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1).reshape(*rotvecs.shape[:-1], 4)


def _library(n=400, clusters=12, seed=0, spread=0.08):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(clusters, 22, 3)) * 0.5
    lab = rng.integers(clusters, size=n)
    return _quats(centres[lab] + rng.normal(size=(n, 22, 3)) * spread), lab


def test_geodesic_angles_match_scipy():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(5, 22, 3)), rng.normal(size=(7, 22, 3))
    qa, qb = _quats(a), _quats(b)
    qb[::2] *= -1  # q and -q are the same rotation
    got = geodesic_angles(qa, qb)
    Ra, Rb = Rotation.from_rotvec(a.reshape(-1, 3)), Rotation.from_rotvec(b.reshape(-1, 3))
    for i in range(5):
        for k in range(7):
            want = (Ra[i * 22:(i + 1) * 22].inv() * Rb[k * 22:(k + 1) * 22]).magnitude()
            np.testing.assert_allclose(got[i, k], want, atol=1e-7)


def test_pose_distance_is_the_weighted_sum_slow_loop():
    rng = np.random.default_rng(2)
    qa, qb = _quats(rng.normal(size=(9, 22, 3))), _quats(rng.normal(size=(300, 22, 3)))
    w = rng.uniform(0, 3, 22)
    w[[0, 5]] = 0
    slow = np.zeros((9, 300))
    for i in range(9):
        for k in range(300):
            for j in range(22):
                c = min(1.0, abs(float(qa[i, j] @ qb[k, j])))
                slow[i, k] += w[j] * 2 * np.arccos(c)
    np.testing.assert_allclose(pose_distance(qa, qb, w, chunk=4), slow, atol=1e-8)


def test_lever_weights_sum_the_bones_below():
    lengths = np.arange(22, dtype=float) + 1.0
    w = lever_weights(lengths)
    j = {n: i for i, n in enumerate(JOINT_NAMES)}
    idx = [j[f"b_r_index{k}"] for k in ("2", "3", "_null")]
    assert w[j["b_r_index1"]] == pytest.approx(lengths[idx].sum())
    assert w[j["b_r_index3"]] == pytest.approx(lengths[j["b_r_index_null"]])
    assert w[j["b_r_thumb1"]] == pytest.approx(sum(lengths[j[n]] for n in ("b_r_thumb2", "b_r_thumb3", "b_r_thumb_null")))
    for name in ("b_r_wrist", "b_r_thumb0", "b_r_index_null", "b_r_pinky_null"):
        assert w[j[name]] == 0.0
    assert len(w) == len(PARENTS)


def test_rotation_vectors_match_scipy():
    rng = np.random.default_rng(3)
    rv = rng.normal(size=(20, 22, 3))
    rv *= np.minimum(1.0, 3.0 / np.linalg.norm(rv, axis=-1, keepdims=True))  # angles < pi
    np.testing.assert_allclose(rotation_vectors(_quats(rv)), rv, atol=1e-9)


def test_fps_matches_the_obvious_implementation():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(60, 3))
    D = np.linalg.norm(X[:, None] - X[None], axis=-1)
    got = farthest_point_sampling(D, 10, start=7)
    want = [7]
    while len(want) < 10:
        want.append(max(range(60), key=lambda i: min(D[i, s] for s in want)))
    assert got.tolist() == want


def test_coverage_scores_by_hand():
    D = np.array([[0, 1, 4], [1, 0, 2], [4, 2, 0]], float)
    sc = coverage(D, [0])
    assert sc == {"mean": pytest.approx(5 / 3), "max": 4.0}
    sc = coverage(D, [0], importance=np.array([1.0, 1.0, 2.0]))
    assert sc["mean"] == pytest.approx((0 + 1 + 2 * 4) / 4)
    # two axes, 4 bins: library occupies bins {0, 1, 3} and {2}; the subset {0, 1} of axis 0
    bins = np.array([[0, 2], [1, 2], [3, 2]])
    assert rom_coverage(bins, [0], 4) == pytest.approx((1 / 3 + 1) / 2)
    assert rom_coverage(bins, [0, 1, 2], 4) == 1.0


def test_grasp_scores_follow_flexion():
    rv = np.zeros((3, 22, 3))
    fingers = [JOINT_NAMES.index(f"b_r_{d}{k}") for d in ("index", "middle", "ring", "pinky") for k in "123"]
    rv[1, fingers, 2] = np.radians(45)
    rv[2, fingers, 2] = np.radians(120)
    np.testing.assert_allclose(grasp_scores(_quats(rv)), [0, 0.5, 1.0], atol=1e-9)


def test_selection_beats_random_and_ransac_beats_fps():
    q, lab = _library()
    s_fps = select_poses(q, SelectSettings(n=12, method="fps", candidates=4))
    s_ran = select_poses(q, SelectSettings(n=12, method="ransac", candidates=8))
    for s in (s_fps, s_ran):
        base = s.random_baseline
        assert s.random_baseline["draws"] >= 20
        assert s.scores["mean"] < 0.8 * base["mean"]
        assert s.scores["max"] < base["max"]
        assert len(set(s.indices.tolist())) == 12
    assert s_ran.scores["objective"] <= s_fps.scores["objective"] + 1e-12
    # 12 clusters, 12 picks: a good cover takes one pose from (nearly) every cluster
    assert len(set(lab[s_ran.indices])) >= 11


def test_selection_is_seeded():
    q, _ = _library(n=200)
    a = select_poses(q, SelectSettings(n=8, seed=3, candidates=4))
    b = select_poses(q, SelectSettings(n=8, seed=3, candidates=4))
    assert a.indices.tolist() == b.indices.tolist()


def test_bad_settings():
    q, _ = _library(n=30)
    with pytest.raises(InputError, match="only 30 frames"):
        select_poses(q, SelectSettings(n=31))
    with pytest.raises(InputError, match="--method"):
        select_poses(q, SelectSettings(method="magic"))
    q[0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        select_poses(q, SelectSettings(n=4))


def test_read_selection_checks_the_frames(tmp_path):
    p = tmp_path / "selection.json"
    p.write_text(json.dumps({"frames": ["a", "b"], "method": "fps"}))
    assert read_selection(p, ["a", "b", "c"]) == ["a", "b"]
    p.write_text(json.dumps({"frames": ["a", "zz"]}))
    with pytest.raises(InputError, match="does not have: zz"):
        read_selection(p, ["a", "b"])
    p.write_text(json.dumps({"frames": ["a", "a"]}))
    with pytest.raises(InputError, match="more than once"):
        read_selection(p, ["a"])
    p.write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        read_selection(p, ["a"])


# ------------------------------------------------------------- subject level
def _run(*args):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "dhmlite", "-q", "curate", "select", *map(str, args)],
                          capture_output=True, text=True, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    from tests.curate.subjects import mini_subject

    return mini_subject(tmp_path_factory.mktemp("subj") / "mini", n=150)


def test_select_subject_writes_selection_json(subject):
    r = _run(subject, "--n", 24)
    assert r.returncode == 0, r.stderr
    assert "random (mean of 32)" in r.stdout and "rom_coverage" in r.stdout
    sel = json.loads((subject / "selection.json").read_text())
    assert sel["n"] == 24 and sel["method"] == "ransac" and sel["seed"] == 0
    assert len(set(sel["frames"])) == 24 and sel["library"]["size"] == 150
    assert read_selection(subject / "selection.json", [f"train_{i:04d}" for i in range(150)]) == sel["frames"]
    rb = sel["random_baseline"]
    assert rb["draws"] >= 20
    assert sel["scores"]["mean"] < rb["mean"] - 2 * rb["mean_std"]
    assert sel["scores"]["max"] < rb["max"]


def test_select_subject_bad_input(subject, tmp_path):
    r = _run(subject, "--n", 151)
    assert r.returncode == 2 and "only 150 usable training frames" in r.stderr
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(subject, bad)
    (bad / "selection.json").unlink()
    kp = bad / "keypoints" / "train_0003.pts"
    lines = kp.read_text().splitlines()
    tok = lines[0].split()
    tok[1] = "nan"  # the first keypoint's x
    kp.write_text("\n".join([" ".join(tok), *lines[1:]]) + "\n")
    r = _run(bad, "--n", 4)
    assert r.returncode == 2 and "train_0003.pts" in r.stderr and "NaN" in r.stderr
    assert not (bad / "selection.json").exists()
