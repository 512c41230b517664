"""Host-side input checks that name the field and index of what is wrong.

The jitted numeric core cannot raise on values, so every public entry that accepts user data
checks it first: the scene types with their own `validate()` methods (`sdwrap.scene`, built
from the array checks here), polylines and centreline arrays with the functions below, and any
of them with `validate(obj)`. This module imports no sdwrap type, so every module can use it.
"""

from __future__ import annotations

import numpy as np


class InputError(ValueError):
    """Bad input, with the offending field and index in the message."""


def _first_bad(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def check_finite(name: str, array, valid=None) -> None:
    """Raise if any (valid) entry of `array` is NaN or inf, naming the first index."""
    a = np.asarray(array, dtype=np.float64)
    bad = ~np.isfinite(a)
    if valid is not None:
        v = np.asarray(valid, bool)
        bad &= v.reshape(v.shape + (1,) * (a.ndim - v.ndim))
    if bad.any():
        idx = _first_bad(bad)
        raise InputError(f"{name}{list(idx)} is {a[idx]}: coordinates must be finite")


def validate_polyline(name: str, xy, mask=None, *, min_points: int = 2) -> None:
    """A polyline (M, 2) with optional mask (M,): finite, at least `min_points` distinct points."""
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[-1] != 2:
        raise InputError(f"{name} has shape {xy.shape}; expected (M, 2)")
    m = np.ones(len(xy), bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (len(xy),):
        raise InputError(f"{name} mask has shape {m.shape}; expected ({len(xy)},)")
    check_finite(name, xy, m)
    pts = xy[m]
    if len(pts) == 0:
        raise InputError(f"{name} has no valid points")
    distinct = 1 + int(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-4))
    if distinct < min_points:
        raise InputError(
            f"{name} has {distinct} distinct valid point(s); a reference line needs at least "
            f"{min_points} (consecutive points closer than 0.1 mm count as one)"
        )


def validate_centrelines(xy, mask=None, name: str = "centrelines") -> None:
    """Centrelines (N, M, 2) with mask (N, M): each one must be a usable polyline."""
    xy = np.asarray(xy)
    if xy.ndim == 2:
        validate_polyline(name, xy, mask)
        return
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise InputError(f"{name} has shape {xy.shape}; expected (N, M, 2)")
    masks = np.ones(xy.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    for n in range(xy.shape[0]):
        validate_polyline(f"{name}[{n}]", xy[n], masks[n])


def check_positive(name: str, value) -> None:
    """Raise unless `value` is a positive finite number."""
    try:
        ok = bool(np.isfinite(value)) and float(value) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{name} is {value!r}: expected a positive finite number")


def check_index(name: str, value, size: int, what: str) -> None:
    """Raise unless `value` is an integer in [0, size)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InputError(f"{name} is {value!r}: expected an integer {what} index")
    if not 0 <= value < size:
        raise InputError(f"{name} {value} is not {what} index: expected 0..{size - 1}")


def check_links(name: str, links, size: int, valid=None) -> None:
    """Raise unless every (valid) entry of an int array is -1 (none) or an index in [0, size)."""
    a = np.asarray(links)
    if not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"{name} has dtype {a.dtype}; expected integer indices")
    bad = (a < -1) | (a >= size)
    if valid is not None:
        v = np.asarray(valid, bool)
        bad &= v.reshape(v.shape + (1,) * (a.ndim - v.ndim))
    if bad.any():
        idx = _first_bad(bad)
        raise InputError(
            f"{name}{list(idx)} is {a[idx]}: expected -1 (none) or an index in 0..{size - 1}"
        )


def check_members(name: str, values, allowed, valid=None) -> None:
    """Raise unless every (valid) entry of `values` is one of `allowed` (an IntEnum's values)."""
    a = np.asarray(values)
    bad = ~np.isin(a, [int(x) for x in allowed])
    if valid is not None:
        bad &= np.asarray(valid, bool)
    if bad.any():
        idx = _first_bad(bad)
        names = ", ".join(f"{int(x)} ({x.name})" for x in allowed)
        raise InputError(f"{name}{list(idx)} is {a[idx]}: expected one of {names}")


def validate(obj, mask=None) -> None:
    """Check a `Scenario` or a `Scene` (their `validate()` methods), or a polyline (M, 2) or
    centrelines (N, M, 2) with an optional mask.

    Raises `InputError` naming the field and index of the first problem found.
    """
    method = getattr(obj, "validate", None)
    if callable(method):
        method()
        return
    arr = np.asarray(obj)
    if arr.size == 0:
        raise InputError("empty array: nothing to validate")
    validate_centrelines(arr, mask)
