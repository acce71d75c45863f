"""Small input checks for public functions (in the manner of kornia's ``KORNIA_CHECK_SHAPE``).

Each raises :class:`dhmlite.errors.InputError` naming the argument, what was expected and
what came. Shapes are given as tuples whose entries are ints or names: a name matches any
size, and one name used twice must match the same size (``("B", "V", 3)``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dhmlite.errors import InputError


def _shape_of(x) -> tuple[int, ...]:
    return tuple(int(s) for s in x.shape)


def check_shape(x, shape: Sequence[int | str], name: str, sizes: dict | None = None) -> dict:
    """Check that ``x.shape`` matches ``shape``; returns the named sizes it bound.

    ``shape`` may start with ``"..."`` to allow any leading dimensions.
    """
    if not hasattr(x, "shape"):
        raise InputError(f"expected an array of shape {tuple(shape)}, got {type(x).__name__}", name)
    got = _shape_of(x)
    spec = list(shape)
    if spec and spec[0] == "...":
        spec = spec[1:]
        if len(got) < len(spec):
            raise InputError(f"expected shape (..., {', '.join(map(str, spec))}), got {got}", name)
        got_tail = got[len(got) - len(spec):]
    else:
        if len(got) != len(spec):
            raise InputError(f"expected shape {tuple(shape)}, got {got}", name)
        got_tail = got
    bound = dict(sizes or {})
    for want, have in zip(spec, got_tail, strict=True):
        if isinstance(want, str):
            if want in bound and bound[want] != have:
                raise InputError(
                    f"expected shape {tuple(shape)} with {want}={bound[want]}, got {got}", name
                )
            bound[want] = have
        elif want != have:
            raise InputError(f"expected shape {tuple(shape)}, got {got}", name)
    return bound


def check_finite(x, name: str) -> None:
    """Raise if ``x`` (NumPy array or torch tensor) holds NaN or infinity."""
    arr = x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        raise InputError(
            f"holds {len(bad)} non-finite value(s) (NaN or inf), first at index {tuple(bad[0])}",
            name,
        )


def check_positive_int(value, name: str, minimum: int = 1) -> int:
    """Return ``value`` as an int, raising if it is not an integer >= ``minimum``."""
    try:
        iv = int(value)
    except (TypeError, ValueError):
        raise InputError(f"expected an integer >= {minimum}, got {value!r}", name) from None
    if iv != value or iv < minimum:
        raise InputError(f"expected an integer >= {minimum}, got {value!r}", name)
    return iv
