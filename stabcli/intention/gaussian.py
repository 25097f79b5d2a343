"""The linear Kalman filter's two steps, for the streaming filter of each channel.

These are the equations of ``filterpy.kalman.KalmanFilter`` (the same
operations in the same order: ``x = F x + B u``, ``P = F P F' + Q``; the update
with the Joseph form ``P = (I - K H) P (I - K H)' + K R K'``), for a scalar
measurement: as a class (:class:`LinearKalman`), as functions of one state
(:func:`predict`, :func:`update`) and as functions of a stack of states that
share ``F``, ``B`` and ``H`` but not their noise (:func:`predict_stacked`,
:func:`update_stacked`: one pass over a record serves many noise levels).
They are written out here instead of imported because ``filterpy.kalman``
cannot be imported alone: its package imports every filter it has and
``filterpy.stats``, which imports ``scipy.stats``, a large share of the
interpreter's start-up for a class whose per-frame work is a few 2x2 to 6x6
products (docs/decisions.md: stabcli.intention.gaussian). filterpy stays the
reference: the tests run the same flights through filterpy's functional
``predict``/``update`` and require the same numbers (``tests/test_gaussian.py``,
``tests/test_kalman.py``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def white_acceleration_noise(dt_s: float, density: float) -> Array:
    """Process noise of a constant-velocity state ``[p, v]`` under white acceleration.

    ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` with spectral density ``q``
    (filterpy's ``Q_continuous_white_noise(dim=2, dt, q)``).
    """
    dt = dt_s
    q = float(density)
    return np.array([[dt**3 / 3.0 * q, dt**2 / 2.0 * q], [dt**2 / 2.0 * q, dt * q]], dtype=np.float64)


class LinearKalman:
    """State ``x`` (n x 1) and covariance ``P`` of a linear Gaussian filter with a scalar measurement.

    The model matrices ``F``, ``B``, ``H``, ``Q``, ``R`` are attributes set by
    the caller (as on ``filterpy.kalman.KalmanFilter``).
    """

    def __init__(self, dim_x: int) -> None:
        self.x: Array = np.zeros((dim_x, 1))
        self.P: Array = np.eye(dim_x)
        self.F: Array = np.eye(dim_x)
        self.B: Array | None = None
        self.H: Array = np.zeros((1, dim_x))
        self.Q: Array = np.eye(dim_x)
        self.R: Array = np.eye(1)
        self._I = np.eye(dim_x)
        #: The last update's innovation and its predicted variance ``H P H' + R`` (for likelihoods).
        self.y: float = 0.0
        self.S: float = 1.0

    def predict(self, u: Array | None = None, Q: Array | None = None) -> None:
        """Time update ``x = F x + B u``, ``P = F P F' + Q`` (``Q`` defaults to :attr:`Q`)."""
        x = self.F @ self.x
        if self.B is not None and u is not None:
            x = x + self.B @ u
        self.x = x
        self.P = self.F @ self.P @ self.F.T + (self.Q if Q is None else Q)

    def update(self, z: float) -> None:
        """Measurement update with the scalar ``z`` (Joseph form, symmetric ``P``)."""
        H, P = self.H, self.P
        y = z - float((H @ self.x)[0, 0])
        PHT = P @ H.T
        S = float((H @ PHT)[0, 0] + self.R[0, 0])
        self.y, self.S = y, S
        K = PHT / S
        self.x = self.x + K * y
        I_KH = self._I - K @ H
        self.P = I_KH @ P @ I_KH.T + (K * self.R[0, 0]) @ K.T


def predict(x: Array, P: Array, F: Array, Q: Array, u: Array | None = None,
            B: Array | None = None) -> tuple[Array, Array]:
    """Functional time update of a 1-D state ``x`` (filterpy's ``predict``)."""
    x = F @ x
    if B is not None and u is not None:
        x = x + B @ u
    return x, F @ P @ F.T + Q


def update(x: Array, P: Array, z: float, R: Array, H: Array) -> tuple[Array, Array]:
    """Functional measurement update of a 1-D state ``x`` with a scalar ``z`` (filterpy's ``update``)."""
    h = H[0]
    y = z - float(h @ x)
    PHT = P @ h
    S = float(h @ PHT + R[0, 0])
    K = PHT / S
    I_KH = np.eye(len(x)) - np.outer(K, h)
    return x + K * y, I_KH @ P @ I_KH.T + np.outer(K, K) * R[0, 0]


def predict_stacked(x: Array, P: Array, F: Array, Q: Array, u: Array | None = None,
                    B: Array | None = None) -> tuple[Array, Array]:
    """:func:`predict` of ``g`` states at once that share ``F`` and ``B``.

    Parameters
    ----------
    x : array, shape (g, n)
        The states, one per row.
    P : array, shape (g, n, n)
        Their covariances.
    F : array, shape (n, n)
    Q : array, shape (n, n) or (g, n, n)
        The process noise: one for all, or one per state.
    u : array, shape (m,), optional
        The known input, the same for every state.
    B : array, shape (n, m), optional

    Returns
    -------
    x : array, shape (g, n)
    P : array, shape (g, n, n)
    """
    x = x @ F.T
    if B is not None and u is not None:
        x = x + (B @ u)[None, :]
    return x, F @ P @ F.T + Q


def update_stacked(x: Array, P: Array, z: float, R: Array, H: Array) -> tuple[Array, Array, Array, Array]:
    """:func:`update` of ``g`` states at once with the same scalar ``z`` (Joseph form).

    Parameters
    ----------
    x : array, shape (g, n)
        The prior states, one per row.
    P : array, shape (g, n, n)
        Their covariances.
    z : float
        The measurement.
    R : array, shape (g,)
        The measurement variance of each state.
    H : array, shape (1, n)
        The measurement row, the same for every state.

    Returns
    -------
    x : array, shape (g, n)
    P : array, shape (g, n, n)
    y : array, shape (g,)
        The innovations ``z - H x_prior``.
    S : array, shape (g,)
        Their predicted variances ``H P_prior H' + R``.
    """
    h = H[0]
    y = z - x @ h
    PHT = P @ h
    S = PHT @ h + R
    K = PHT / S[:, None]
    I_KH = np.eye(len(h))[None, :, :] - K[:, :, None] * h[None, None, :]
    P = I_KH @ P @ np.swapaxes(I_KH, 1, 2) + K[:, :, None] * K[:, None, :] * R[:, None, None]
    return x + K * y[:, None], P, y, S
