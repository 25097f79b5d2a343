"""How clearly a correlation peak stands out: effective samples, margins in standard errors, confidence.

Shared by the two syncs (:mod:`stabcli.intention.gyro`, :mod:`stabcli.intention.sync`). A correlation's
standard error depends on how many independent samples it rests on: :func:`n_eff` (Bartlett's formula,
the samples over the sum of the two signals' autocorrelation products). :func:`margins` gives the peak's
two margins in standard errors of Fisher's ``z = atanh(rho)``: over the next candidate and over the
largest correlation chance gives among the independent offsets searched (Bonferroni). :func:`confidence_of` maps the
smaller to ``[0, 1)``: ``z / (z + 3)``, one half at three standard errors.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["MAX_SHARED", "Z_HALF", "confidence_of", "margins", "n_eff", "shared_correlation"]

Array = NDArray[np.float64]

#: Standard errors at which the confidence is one half.
Z_HALF = 3.0


def confidence_of(z: float) -> float:
    """Map a margin in standard errors to ``[0, 1)``: ``z / (z + 3)``, 0 for ``z <= 0``."""
    return 0.0 if not z > 0 else float(z / (z + Z_HALF))


def n_eff(v: Array, fitted: Array) -> float:
    """Bartlett's effective sample size of the correlation of ``v`` with ``fitted``, averaged over channels."""
    n = v.shape[0]
    out = []
    for j in range(v.shape[1]):
        a = v[:, j] - v[:, j].mean()
        b = fitted[:, j] - fitted[:, j].mean()
        if not (np.any(a) and np.any(b)):
            continue
        fa = np.fft.rfft(a, 2 * n)
        fb = np.fft.rfft(b, 2 * n)
        ra = np.fft.irfft(fa * np.conj(fa))[:n] / float(np.dot(a, a))
        rb = np.fft.irfft(fb * np.conj(fb))[:n] / float(np.dot(b, b))
        # Summed up to the first lag where either autocorrelation crosses zero: beyond it the
        # estimates are noise, and their products (positive where the two signals agree) bias N_eff low.
        k = max(1, n // 4)
        crossed = np.flatnonzero((ra[1:k] <= 0) | (rb[1:k] <= 0))
        if crossed.shape[0]:
            k = 1 + int(crossed[0])
        out.append(n / max(1.0, 1.0 + 2.0 * float(np.sum(ra[1:k] * rb[1:k]))))
    return float(np.mean(out)) if out else 0.0


#: The largest correlation between the two estimates that :func:`margins` credits (Steiger's ``c``):
#: it halves the difference's variance at most, so its z grows by sqrt(2) at most.
MAX_SHARED = 0.5


def margins(peak: float, side: float, n_eff: float, independent: float,
            between: float = 0.0) -> tuple[float, float]:
    """The peak's margins over the next candidate and over chance, in standard errors.

    ``between`` is the correlation of the two candidates' predictions with each other: both
    correlations are of the same measured signal, so their errors are correlated and their
    difference is known better than two independent ones' (Steiger 1980, the Z test of two
    dependent correlations sharing one variable; credited up to :data:`MAX_SHARED`).
    """
    if n_eff <= 4 or peak <= 0:
        return 0.0, 0.0
    zp = math.atanh(min(peak, 0.999999))
    zs = math.atanh(min(max(side, 0.0), 0.999999))
    r = 0.5 * (min(peak, 0.999999) + max(side, 0.0))
    r23 = min(max(between, -1.0), 1.0)
    psi = r23 * (1 - 2 * r * r) - 0.5 * r * r * (1 - 2 * r * r - r23 * r23)
    shared = min(MAX_SHARED, max(0.0, psi / (1 - r * r) ** 2))
    z_side = (zp - zs) * math.sqrt((n_eff - 3.0) / (2.0 * (1.0 - shared)))
    # Bonferroni over the independent offsets searched: P(peak) m, back in standard errors
    # (for a normal tail, z'^2 = z^2 - 2 ln m).
    z = zp * math.sqrt(n_eff - 3.0)
    z_chance = math.sqrt(max(0.0, z * z - 2.0 * math.log(max(2.0, independent))))
    return float(z_side), float(z_chance)


def shared_correlation(a: Array, b: Array) -> float:
    """Mean over channels (columns) of the correlation of two candidates' predictions."""
    out = []
    for j in range(a.shape[1]):
        x, y = a[:, j] - a[:, j].mean(), b[:, j] - b[:, j].mean()
        d = math.sqrt(float(x @ x) * float(y @ y))
        if d > 0:
            out.append(float(x @ y) / d)
    return float(np.mean(out)) if out else 0.0
