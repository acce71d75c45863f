"""Scan cleaning on scans with known defects; distances checked with a KD-tree on dense
samples of the true surface (SciPy), not with the cleaner's own tools."""

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from dhmlite.curate.clean import CleanSettings, clean_folder, clean_mesh
from dhmlite.errors import InputError
from dhmlite.io import save_mesh
from tests.curate.scans import spoil


@pytest.fixture(scope="module")
def spoiled():
    return spoil(seed=0)


@pytest.fixture(scope="module")
def cleaned(spoiled):
    return clean_mesh(spoiled.verts, spoiled.faces)


def _dist_to(mesh: trimesh.Trimesh, pts, n=400_000, seed=0):
    """Distance of ``pts`` to ``mesh`` by a KD-tree on a dense sample (error ~ sample gap)."""
    samples, _ = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    return cKDTree(samples).query(pts)[0]


def test_counts_match_the_planted_defects(spoiled, cleaned):
    _, _, rep = cleaned
    assert rep["fragments_removed"] == spoiled.n_fragments
    assert rep["duplicate_faces_removed"] == spoiled.n_duplicate
    assert rep["degenerate_faces_removed"] == spoiled.n_degenerate
    # spikes are moved back to their neighbours, not deleted (no fan of faces goes with them)
    assert rep["spike_verts_moved"] >= len(spoiled.spike_verts)
    assert rep["outlier_verts_removed"] == 0
    assert rep["area_removed_mm2"]["outliers"] == 0.0
    assert rep["components_kept"] == 1
    assert rep["holes_left"] == 0


def test_spikes_and_fragments_are_gone_and_the_surface_stays(spoiled, cleaned):
    v, f, _ = cleaned
    truth = spoiled.truth
    raw_d = _dist_to(truth, spoiled.verts)
    assert raw_d.max() > 7.0  # the raw scan has its 8 mm spikes and far fragments
    d = _dist_to(truth, v)
    assert d.max() < 2.0, f"a cleaned vertex lies {d.max():.2f} mm off the true surface"
    # true surface wrongly removed: true points farther than 1.5 mm from the cleaned scan
    pts, _ = trimesh.sample.sample_surface_even(truth, 20000, seed=1)
    back = _dist_to(trimesh.Trimesh(v, f, process=False), pts)
    assert (back > 1.5).mean() < 0.002


def test_holes_are_filled_watertight(spoiled, cleaned):
    v, f, rep = cleaned
    m = trimesh.Trimesh(v, f, process=True)
    assert m.is_watertight
    assert len(m.split(only_watertight=False)) == 1
    # filled: the planted holes, on a rough surface (spike tips are moved, leaving no hole)
    assert 0.8 * spoiled.hole_area < rep["hole_area_filled_mm2"] < 3.0 * spoiled.hole_area
    assert rep["holes_filled"] >= 2


def test_large_openings_stay_open(spoiled):
    _, _, rep = clean_mesh(spoiled.verts, spoiled.faces, CleanSettings(max_hole_perimeter=10.0))
    assert rep["holes_left"] >= 2  # the two planted holes (perimeter ~ 38 mm)
    assert rep["largest_hole_left_mm"] > 30


def test_optional_smoothing_and_decimation(spoiled):
    v, f, rep = clean_mesh(spoiled.verts, spoiled.faces, CleanSettings(smooth_steps=5, target_faces=8000))
    assert abs(len(f) - 8000) < 100
    assert _dist_to(spoiled.truth, v).max() < 2.0


def test_bad_scans(spoiled, tmp_path):
    with pytest.raises(InputError, match="metres"):
        clean_mesh(spoiled.verts / 1000, spoiled.faces, where="m.ply")
    with pytest.raises(InputError, match="centimetres"):
        clean_mesh(spoiled.verts / 10, spoiled.faces)
    blob = trimesh.creation.icosphere(subdivisions=3, radius=12)  # 24 mm: extent looks mm-ish, no hand
    far = trimesh.creation.icosphere(subdivisions=3, radius=12)
    far.apply_translation([40, 0, 0])
    two = trimesh.util.concatenate([blob, far])
    with pytest.raises(InputError, match="no hand-sized component"):
        clean_mesh(two.vertices, two.faces)
    with pytest.raises(InputError, match="no triangles"):
        clean_mesh(spoiled.verts, np.zeros((0, 3), int))
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(InputError, match="broken.ply"):
        clean_folder([bad], tmp_path / "out", workers=1)
    assert not (tmp_path / "out" / "broken.ply").exists()


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_cli_loose_files_restartable(spoiled, tmp_path):
    raw = tmp_path / "raw"
    for i in range(2):
        s = spoil(seed=i, n_fragments=1 + i)
        save_mesh(raw / f"scan{i}.ply", s.verts, s.faces)
    before = {p.name: _sha(p) for p in raw.iterdir()}
    out = tmp_path / "clean"
    cmd = [sys.executable, "-m", "dhmlite", "-q", "curate", "clean", *map(str, sorted(raw.iterdir())),
           "--out", str(out), "--workers", "2"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "clean_report.json").read_text())
    assert report["totals"]["cleaned"] == 2
    assert report["scans"]["scan1"]["fragments_removed"] == 2
    assert {p.name: _sha(p) for p in raw.iterdir()} == before  # raw never touched
    assert sorted(p.name for p in out.iterdir()) == ["clean_report.json", "scan0.ply", "scan1.ply"]
    stamp = (out / "scan0.ply").stat().st_mtime_ns
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "skipped 2" in r.stdout
    assert (out / "scan0.ply").stat().st_mtime_ns == stamp
    assert json.loads((out / "clean_report.json").read_text())["scans"].keys() == {"scan0", "scan1"}
    r = subprocess.run(cmd + ["--force"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "cleaned 2" in r.stdout


def test_cli_refuses_a_scan_in_metres(spoiled, tmp_path):
    save_mesh(tmp_path / "m.ply", spoiled.verts / 1000, spoiled.faces)
    r = subprocess.run([sys.executable, "-m", "dhmlite", "curate", "clean", str(tmp_path / "m.ply"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]  # progress bars above it
    assert last.startswith("dhmlite: error: ") and last.endswith("scale it by 1000") and "m.ply: looks like it is in metres" in last
    assert not (tmp_path / "o" / "m.ply").exists()


def test_clean_subject_writes_beside_raw(tmp_path):
    from dhmlite.curate.clean import clean_subject
    from tests.curate.subjects import mini_subject

    s0, s1 = spoil(seed=3), spoil(seed=4, n_fragments=2)
    root = mini_subject(tmp_path / "subj", n=4, scans={0: (s0.verts, s0.faces), 2: (s1.verts, s1.faces)})
    raw = sorted((root / "scans" / "raw").iterdir())
    before = [_sha(p) for p in raw]
    rep = clean_subject(root, workers=1)
    assert rep["totals"]["cleaned"] == 2 and rep["totals"]["fragments_removed"] == 5
    assert sorted(p.name for p in (root / "scans" / "clean").iterdir()) == ["train_0000.ply", "train_0002.ply"]
    assert [_sha(p) for p in raw] == before
    report = json.loads((root / "clean_report.json").read_text())
    assert set(report["scans"]) == {"train_0000", "train_0002"}
    assert clean_subject(root, workers=1)["totals"]["skipped"] == 2


def test_a_spike_on_a_coarse_sphere_goes_back_onto_the_sphere():
    """A closed-form case: a coarse sphere (r = 40 mm, rings of about 10 mm, where a ring's
    centroid lies r^2 / 2R = 1.2 mm inside the skin), three vertices pushed out by 10 mm.
    They are found, no other vertex moves, and they come back within 0.3 mm of the sphere
    (the quadric of their 2-ring), where the centroid alone would leave them 1 mm inside."""
    from dhmlite.curate.clean import repair_spikes

    m = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    v, f = np.array(m.vertices), np.array(m.faces)
    tips = np.array([3, 50, 120])
    spiked = v.copy()
    spiked[tips] *= 1.25  # 10 mm out along the normal
    out, moved = repair_spikes(spiked, f)
    assert set(np.flatnonzero(moved)) == set(tips)
    assert np.abs(np.linalg.norm(out[tips], axis=1) - 40.0).max() < 0.3
    np.testing.assert_array_equal(out[~moved], spiked[~moved])
    # the same sphere without spikes: its curvature lifts every vertex alike, none is one
    _, none = repair_spikes(v, f)
    assert not none.any()
