"""The lag of one path behind another, from the cross-correlation of their velocities.

:func:`latency_frames` exposes the phantom delay of a smoother: how many
frames its intended path trails the true one.
"""

from __future__ import annotations

import math

import numpy as np

from stabcli.types import FloatArray


def _pearson(a: FloatArray, b: FloatArray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(np.dot(a, a)) * float(np.dot(b, b)))
    return float(np.dot(a, b)) / den if den > 0.0 else -math.inf


def lag_correlations(reference_path: FloatArray, test_path: FloatArray, max_lag: int) -> FloatArray:
    """Correlation of the two paths' velocities for every lag ``-max_lag .. max_lag``.

    ``r(L) = corr(v_ref[t], v_test[t + L])`` (Pearson over the overlapping
    samples), ``v = diff(path)``. ``-inf`` where a window does not move.

    Returns
    -------
    array, shape (2 max_lag + 1,)
        ``r(L)`` for ``L = -max_lag .. max_lag``.
    """
    ref = np.asarray(reference_path, dtype=np.float64)
    test = np.asarray(test_path, dtype=np.float64)
    if ref.ndim != 1 or ref.shape != test.shape:
        raise ValueError("paths must be 1-D arrays of equal length")
    vr, vt = np.diff(ref), np.diff(test)
    m = vr.size
    if max_lag < 0 or m - max_lag < 2:
        raise ValueError("max_lag must be in [0, len(path) - 3]")
    out = np.empty(2 * max_lag + 1)
    for i, lag in enumerate(range(-max_lag, max_lag + 1)):
        if lag >= 0:
            out[i] = _pearson(vr[: m - lag], vt[lag:])
        else:
            out[i] = _pearson(vr[-lag:], vt[: m + lag])
    return out


def latency_frames(
    reference_path: FloatArray,
    test_path: FloatArray,
    max_lag: int,
    *,
    subframe: bool = False,
) -> float:
    """Delay of ``test_path`` behind ``reference_path``, frames.

    The lag ``L`` in ``-max_lag .. max_lag`` maximising the Pearson
    correlation of the velocities (first differences; a constant offset or
    drift of either path does not matter), ``r(L) = corr(v_ref[t],
    v_test[t + L])`` over the overlapping samples. ``L > 0``: the test path
    lags behind the reference (``test[t] = ref[t - L]``), e.g. the phantom
    delay of a smoother's intended path against the truth; ``L < 0``: it
    leads. Ties (within 1e-12) go to the smallest ``|L|``.

    Parameters
    ----------
    reference_path, test_path : arrays, shape (n,)
        One component of two paths sampled per frame (e.g. ``tx`` of the
        true and of the intended poses).
    max_lag : int
        Largest lag searched, frames (``<= n - 3``).
    subframe : bool
        Refine by fitting a parabola through ``r(L - 1), r(L), r(L + 1)``
        (not at the ends of the search range).

    Returns
    -------
    float
        Lag in frames (an integer value unless ``subframe``).
    """
    r = lag_correlations(reference_path, test_path, max_lag)
    best = float(np.max(r))
    if not math.isfinite(best):
        raise ValueError("paths do not move: no lag can be measured")
    lags = np.arange(-max_lag, max_lag + 1)
    cand = lags[r >= best - 1e-12]
    lag = int(cand[np.argmin(np.abs(cand))])
    if not subframe:
        return float(lag)
    i = lag + max_lag
    if i == 0 or i == len(r) - 1:
        return float(lag)
    y0, y1, y2 = r[i - 1], r[i], r[i + 1]
    if not (math.isfinite(y0) and math.isfinite(y2)):
        return float(lag)
    den = y0 - 2.0 * y1 + y2
    if den >= 0.0:
        return float(lag)
    return float(lag + 0.5 * (y0 - y2) / den)
