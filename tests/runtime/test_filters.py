"""The One Euro filter (dhmlite.runtime.filters) against a slow scalar reference written
from the paper's equations, closed forms, missing keypoints, and the PyPI package where it
is installed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.runtime.filters import OneEuroFilter, one_euro, smoothing_factor


def reference_one_euro(xs, ts, min_cutoff, beta, d_cutoff):
    """One coordinate, the published equations in a loop over samples (Casiez et al. 2012):
    ``xs`` (T,) floats or None (missing: output None, state held), ``ts`` (T,) seconds."""

    def alpha(te, fc):
        tau = 1.0 / (2.0 * math.pi * fc)
        return 1.0 / (1.0 + tau / te)

    out, x_hat, dx_hat, t_prev = [], None, None, None
    for x, t in zip(xs, ts, strict=True):
        if x is None:
            out.append(None)
            continue
        if x_hat is None:
            x_hat, dx_hat = x, 0.0
        else:
            te = t - t_prev
            dx = (x - x_hat) / te
            dx_hat = alpha(te, d_cutoff) * dx + (1.0 - alpha(te, d_cutoff)) * dx_hat
            fc = min_cutoff + beta * abs(dx_hat)
            x_hat = alpha(te, fc) * x + (1.0 - alpha(te, fc)) * x_hat
        t_prev = t
        out.append(x_hat)
    return out


def noisy_stream(T=120, P=21, seed=0, missing=True):
    """Smooth motion plus noise, (T, P, 3) mm; with ``missing``, a few points NaN for a
    while (one of them in one coordinate only: the whole point counts as missing)."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) / 30.0
    phase = rng.uniform(0, 2 * np.pi, (P, 3))
    amp = rng.uniform(5, 60, (P, 3))
    x = amp * np.sin(2 * np.pi * 0.7 * t[:, None, None] + phase) + rng.normal(0, 2.0, (T, P, 3))
    if missing:
        x[10:16, 3] = np.nan
        x[40, :] = np.nan  # a frame with nothing
        x[50:53, 7, 1] = np.nan
        x[0:5, 20] = np.nan  # a point that starts late
    return x


@pytest.mark.parametrize("beta", [0.0, 0.004, 0.05])
def test_matches_the_scalar_reference_with_gaps_and_timestamps(beta):
    x = noisy_stream()
    rng = np.random.default_rng(1)
    ts = np.cumsum(rng.uniform(0.02, 0.05, len(x)))  # irregular sampling
    got = one_euro(x, 1.3, beta, 0.8, timestamps=ts)
    present = np.isfinite(x).all(-1)
    for p in range(x.shape[1]):
        for c in range(3):
            xs = [float(x[i, p, c]) if present[i, p] else None for i in range(len(x))]
            ref = reference_one_euro(xs, ts, 1.3, beta, 0.8)
            want = np.array([np.nan if r is None else r for r in ref])
            np.testing.assert_allclose(got[present[:, p], p, c], want[present[:, p]], rtol=0, atol=1e-9)
    # missing points pass through as they came (NaN, or the finite coordinates of a partial row)
    np.testing.assert_array_equal(got[~present], x[~present])


def test_frame_rate_and_resume_after_a_gap():
    """At a fixed rate a missing point's gap counts as elapsed time: filtering with the
    point missing equals filtering its present samples alone at their timestamps."""
    x = noisy_stream(missing=False)
    gap = x.copy()
    gap[20:27, 5] = np.nan
    got = OneEuroFilter(0.9, 0.01, fps=30.0)
    out = np.stack([got(f) for f in gap])
    keep = np.flatnonzero(np.isfinite(gap[:, 5]).all(-1))
    alone = one_euro(x[keep, 5], 0.9, 0.01, timestamps=keep / 30.0)
    np.testing.assert_allclose(out[keep, 5], alone, rtol=0, atol=1e-12)
    assert np.isnan(out[20:27, 5]).all()
    # the other points never noticed
    np.testing.assert_allclose(out[:, 6], one_euro(x[:, 6], 0.9, 0.01), rtol=0, atol=0)


def test_a_constant_signal_is_unchanged():
    x = np.broadcast_to(np.random.default_rng(2).normal(0, 50, (21, 3)), (60, 21, 3))
    np.testing.assert_allclose(one_euro(x, 0.5, 0.02), x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("fc, fps", [(1.0, 30.0), (3.0, 90.0)])
def test_step_response_without_beta_is_exponential_smoothing(fc, fps):
    """beta = 0: a fixed cutoff, x_hat_n = 1 - (1 - alpha)^n after a unit step, with
    alpha = 1 / (1 + tau / Te), tau = 1 / (2 pi fc), Te = 1 / fps."""
    x = np.zeros((40, 1, 1))
    x[1:] = 1.0
    got = one_euro(x, fc, 0.0, fps=fps)[:, 0, 0]
    alpha = 1.0 / (1.0 + (1.0 / (2 * np.pi * fc)) * fps)
    assert smoothing_factor(1.0 / fps, fc) == pytest.approx(alpha, rel=1e-15)
    n = np.arange(40)
    np.testing.assert_allclose(got, 1.0 - (1.0 - alpha) ** n, rtol=0, atol=1e-12)


def test_speed_raises_the_cutoff():
    """beta > 0 lags less behind a ramp than beta = 0, and a faster ramp more so."""
    t = np.arange(90) / 30.0
    ramp = (100.0 * t)[:, None, None]  # 100 mm/s
    lag = [float((ramp - one_euro(ramp, 1.0, b))[-1, 0, 0]) for b in (0.0, 0.01, 0.1)]
    assert lag[0] > lag[1] > lag[2] > 0
    # settled on a ramp of speed v, a first-order filter lags by L = v tau(fc); the speed
    # it sees is taken against its last output, v + L / Te, so fc = min_cutoff + beta (v +
    # L / Te): L solves 2 pi L (min_cutoff + beta (v + L / Te)) = v, a quadratic
    v, Te, b = 100.0, 1 / 30.0, 0.1
    qa, qb = 2 * np.pi * b / Te, 2 * np.pi * (1.0 + b * v)
    settled = (-qb + np.sqrt(qb * qb + 4 * qa * v)) / (2 * qa)
    assert lag[2] == pytest.approx(settled, rel=1e-6)


def test_bad_settings_and_streams_are_refused():
    with pytest.raises(InputError, match="min_cutoff"):
        OneEuroFilter(min_cutoff=0)
    with pytest.raises(InputError, match="beta"):
        OneEuroFilter(beta=-1)
    with pytest.raises(InputError, match="fps"):
        OneEuroFilter(fps=float("nan"))
    f = OneEuroFilter()
    f(np.zeros((21, 3)), t=1.0)
    with pytest.raises(InputError, match="increase"):
        f(np.zeros((21, 3)), t=1.0)
    with pytest.raises(InputError, match=r"\(21, 3\)"):
        f(np.zeros((20, 3)), t=2.0)
    f.reset()
    f(np.zeros((20, 3)))  # a new stream may have another shape
    f.skip()  # time passes, nothing observed
    out = f(np.ones((20, 3)))
    assert np.all((out > 0) & (out < 1))


def test_agrees_with_the_pypi_package():
    """The package by the paper's authors (OneEuroFilter 0.2, scalar; its derivative, like
    the paper's, is taken against the last filtered value)."""
    pkg = pytest.importorskip("OneEuroFilter")
    x = noisy_stream(T=80, P=4, missing=False)
    ts = 1.0 + np.cumsum(np.random.default_rng(3).uniform(0.02, 0.04, len(x)))  # the package skips t = 0
    got = one_euro(x, 0.7, 0.02, 1.0, timestamps=ts)
    for p in range(x.shape[1]):
        for c in range(3):
            f = pkg.OneEuroFilter(30.0, 0.7, 0.02, 1.0)
            want = [f(float(v), float(t)) for v, t in zip(x[:, p, c], ts, strict=True)]
            np.testing.assert_allclose(got[:, p, c], want, rtol=0, atol=1e-9)
