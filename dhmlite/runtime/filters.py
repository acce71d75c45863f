"""Filters for keypoint streams: the One Euro filter (Casiez, Roussel and Vogel, "1 Euro
Filter: A Simple Speed-based Low-pass Filter for Noisy Input in Interactive Systems", CHI
2012), vectorised over the points of a frame.

Per coordinate, with ``Te`` the time since the previous sample (s) and
``alpha(fc) = 1 / (1 + tau / Te)``, ``tau = 1 / (2 pi fc)``, the paper's equations::

    dx_i    = (x_i - xhat_{i-1}) / Te                      the speed, against the last output
    dxhat_i = alpha(d_cutoff) dx_i + (1 - alpha(d_cutoff)) dxhat_{i-1}
    fc_i    = min_cutoff + beta |dxhat_i|
    xhat_i  = alpha(fc_i) x_i + (1 - alpha(fc_i)) xhat_{i-1}

and ``xhat_0 = x_0``, ``dxhat_0 = 0``. A slow point is smoothed with a cutoff near
``min_cutoff`` (little jitter), a fast one with a higher cutoff (little lag). The speed is
in the input's units per second: ``beta`` for keypoints in mm is per mm/s.

A point with a non-finite coordinate (a missing keypoint) passes through as it came and
leaves that point's state as it was; when it comes back, its ``Te`` is the time since its
last sample, so the filter resumes where it stood.
"""

from __future__ import annotations

import math

import numpy as np

from dhmlite.errors import InputError
from dhmlite.runtime import ONE_EURO_BETA, ONE_EURO_D_CUTOFF, ONE_EURO_MIN_CUTOFF


def smoothing_factor(te, cutoff):
    """The exponential smoothing factor of a first-order low-pass filter of cutoff
    frequency ``cutoff`` (Hz) sampled every ``te`` seconds: ``alpha = 1 / (1 + tau / te)``,
    ``tau = 1 / (2 pi cutoff)``. Broadcasts over arrays."""
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff, dtype=np.float64))
    return 1.0 / (1.0 + tau / te)


def _positive(value, name: str, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"expected a number, got {value!r}", name) from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise InputError(f"expected a finite number {'>=' if allow_zero else '>'} 0, got {value!r}", name)
    return v


class OneEuroFilter:
    """The One Euro filter (module text) over frames of points, e.g. ``(21, 3)`` keypoints.

    Args:
        min_cutoff: Hz, the cutoff at rest (lower: less jitter, more lag).
        beta: s/unit (per mm/s for keypoints in mm), how fast the cutoff rises with speed
            (higher: less lag on fast motion). 0: a fixed exponential smoothing.
        d_cutoff: Hz, the cutoff of the speed's own smoothing (1 Hz, the paper's).
        fps: frames per second, the sampling rate when a call gives no timestamp.

    Call ``filt(x (..., C), t=None) -> (..., C)`` float64, once per frame in time order:
    ``t`` the frame's time in seconds (strictly increasing), None for the previous
    call's ``t`` plus ``1 / fps`` (the first frame at 0). Every frame must have the shape
    of the first. A point (a row of ``C`` coordinates) with a non-finite coordinate passes
    through unchanged and its state holds (module text). :meth:`reset` forgets everything
    (a new stream); :meth:`skip` lets a frame's time pass with nothing observed.
    """

    def __init__(self, min_cutoff: float = ONE_EURO_MIN_CUTOFF, beta: float = ONE_EURO_BETA,
                 d_cutoff: float = ONE_EURO_D_CUTOFF, fps: float = 30.0):  # fmt: skip
        self.min_cutoff = _positive(min_cutoff, "min_cutoff")
        self.beta = _positive(beta, "beta", allow_zero=True)
        self.d_cutoff = _positive(d_cutoff, "d_cutoff")
        self.fps = _positive(fps, "fps")
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next frame starts a new stream (at time 0 without ``t``)."""
        self._x = self._dx = self._t_prev = self._seen = None
        self._t = None

    def _clock(self, t) -> float:
        if t is None:
            return 0.0 if self._t is None else self._t + 1.0 / self.fps
        t = float(t)
        if not math.isfinite(t):
            raise InputError(f"expected a finite time in seconds, got {t!r}", "t")
        if self._t is not None and not t > self._t:
            raise InputError(f"timestamps must increase: {t!r} s after {self._t!r} s", "t")
        return t

    def skip(self, t=None) -> None:
        """A frame with nothing observed (every point missing): only the clock moves."""
        self._t = self._clock(t)

    def __call__(self, x, t=None) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 1:
            raise InputError(f"expected points (..., C), got a scalar {x!r}", "x")
        if self._x is not None and x.shape != self._x.shape:
            raise InputError(f"expected a frame of shape {self._x.shape} (the stream's first), got {x.shape}", "x")
        t = self._clock(t)
        if self._x is None:
            self._x = np.zeros(x.shape)
            self._dx = np.zeros(x.shape)
            self._t_prev = np.zeros(x.shape[:-1])
            self._seen = np.zeros(x.shape[:-1], dtype=bool)
        self._t = t
        ok = np.isfinite(x).all(-1)
        out = x.copy()
        first = ok & ~self._seen
        self._x[first], self._dx[first] = x[first], 0.0
        go = ok & self._seen
        if go.any():
            te = (t - self._t_prev[go])[:, None]  # (K, 1) s since each point's last sample
            xp, dxp, xk = self._x[go], self._dx[go], x[go]
            a_d = smoothing_factor(te, self.d_cutoff)
            dx = a_d * ((xk - xp) / te) + (1.0 - a_d) * dxp
            a = smoothing_factor(te, self.min_cutoff + self.beta * np.abs(dx))
            self._x[go] = a * xk + (1.0 - a) * xp
            self._dx[go] = dx
        out[ok] = self._x[ok]
        self._t_prev[ok] = t
        self._seen |= ok
        return out


def one_euro(frames, min_cutoff: float = ONE_EURO_MIN_CUTOFF, beta: float = ONE_EURO_BETA,
             d_cutoff: float = ONE_EURO_D_CUTOFF, fps: float = 30.0, timestamps=None) -> np.ndarray:
    """The One Euro filter run over a whole sequence ``frames (T, ..., C)`` (a fresh
    :class:`OneEuroFilter`, frame by frame in order): ``(T, ..., C)`` float64.
    ``timestamps (T,)`` s (strictly increasing), or None for ``fps``."""
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim < 2:
        raise InputError(f"expected frames (T, ..., C), got shape {frames.shape}", "frames")
    if timestamps is not None:
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if len(timestamps) != len(frames):
            raise InputError(f"expected {len(frames)} timestamps (one per frame), got {len(timestamps)}",
                             "timestamps")  # fmt: skip
    filt = OneEuroFilter(min_cutoff, beta, d_cutoff, fps)
    out = np.empty_like(frames)
    for i in range(len(frames)):  # a recursion in time: one vectorised step per frame
        out[i] = filt(frames[i], None if timestamps is None else timestamps[i])
    return out
