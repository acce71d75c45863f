"""Helpers of the scripts under bench/ that compute a figure, against closed forms."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _module(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("true_min", [-0.12, -0.031, 0.0, 0.047, 0.09])
def test_inflate_parabola_minimum_is_exact_on_a_parabola(true_min):
    inflate = _module("inflate")
    d = np.asarray(inflate.RUN_OFFSETS)
    values = 3.0 * (d - true_min) ** 2 + 0.5
    assert inflate.parabola_minimum(d, values) == pytest.approx(true_min, abs=1e-12)


def test_inflate_parabola_minimum_at_the_grid_end():
    inflate = _module("inflate")
    d = np.asarray(inflate.RUN_OFFSETS)
    assert inflate.parabola_minimum(d, d) == d[0]  # rising: the lowest end, no extrapolation
    assert inflate.parabola_minimum(d, -d) == d[-1]
