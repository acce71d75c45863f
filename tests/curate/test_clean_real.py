"""Cleaning on the real hand meshes (../shared/data/real/templates), spoiled the way real
scanners spoil them (dhmlite.curate.spoil: a sparse cap beside dense surface, noise rising
toward grazing angles, 40 spikes of 6-12 mm, 3 fragments, duplicated shells, a 12 mm hole
and a one-sided one), measured against the unspoiled mesh (issue 19's Must show)."""

import warnings

import numpy as np
import pytest

from dhmlite.curate.clean import clean_mesh
from dhmlite.curate.spoil import REAL_HANDS, load_real_hand, measure_clean, spoil_real


@pytest.fixture(scope="module", params=REAL_HANDS)
def bench(request):
    from tests.conftest import REAL_DATA

    path = REAL_DATA / "templates" / request.param
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    v, f = load_real_hand(path)
    spoiled = spoil_real(v, f, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cv, cf, rep = clean_mesh(spoiled.verts, spoiled.faces)
    return spoiled, cv, cf, rep, measure_clean(cv, cf, spoiled)


def test_the_bench_is_spoiled_as_planted(bench):
    spoiled, *_ = bench
    raw = measure_clean(spoiled.verts, spoiled.faces, spoiled, n=20000)
    assert raw["verts_within_3mm"] < 0.99  # spikes, fragments and the lifted shell
    assert raw["vert_max"] > 12.0
    # the cap's triangles are large beside the dense ones
    from dhmlite.curate.clean import face_areas

    area = face_areas(spoiled.truth_verts, spoiled.truth_faces)
    assert np.median(area[spoiled.cap_faces]) > 15 * np.median(area[~spoiled.cap_faces])
    assert spoiled.counts["spikes_in_cap"] == 8


def test_the_hand_is_not_eaten(bench):
    """Issue 19's Must show, on each real mesh: mean <= 0.3 mm, 99% of the unspoiled surface
    within 2 mm, 99.9% of the cleaned vertices within 3 mm, no hole larger than before."""
    _, _, _, rep, m = bench
    assert m["mean"] <= 0.3, m
    assert m["truth_within_2mm"] >= 0.99, m
    assert m["cap_within_2mm"] >= 0.95, m  # the sparse cap is kept, not deleted
    assert m["verts_within_3mm"] >= 0.999, m
    assert m["largest_hole_after_mm"] <= m["largest_hole_before_mm"], m
    assert rep["area_removed_mm2"]["outliers"] == 0.0
    assert rep["fragments_removed"] >= 3


def test_spikes_are_moved_not_deleted(bench):
    spoiled, cv, cf, rep, _ = bench
    assert rep["spike_verts_moved"] >= 0.9 * spoiled.counts["spikes"]
    assert rep["outlier_verts_removed"] == 0
    # the surface removed is the fragments', the shells' and nothing of the hand's
    removed = sum(rep["area_removed_mm2"].values())
    assert removed < 0.05 * rep["area_in_mm2"]
