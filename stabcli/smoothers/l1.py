"""``l1-optimal``: Grundmann, Kwatra & Essa 2011 as a linear program per similarity parameter (scipy HiGHS)."""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from stabcli.config import CompensationConfig
from stabcli.errors import ConfigError
from stabcli.smoothers.base import WHOLE_SEQUENCE, SmootherBase
from stabcli.types import FloatArray, MotionTrack


def _difference_matrix(n: int, order: int) -> sp.csr_matrix:
    """Sparse forward difference of ``order``, shape (n - order, n)."""
    d = sp.identity(n, format="csr")
    for m in range(n, n - order, -1):
        d = sp.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m), format="csr") @ d
    return sp.csr_matrix(d)


def l1_optimal_path(
    x: FloatArray,
    bound: float,
    weights: tuple[float, float, float] = (10.0, 1.0, 100.0),
    proximity: float = 1e-3,
) -> FloatArray:
    """L1-optimal smooth path of one parameter (Grundmann, Kwatra & Essa 2011).

    Solves the linear program

    ``min w1 |D P|_1 + w2 |D^2 P|_1 + w3 |D^3 P|_1 + eps |P - x|_1``
    subject to ``|x_k - P_k| <= bound``

    with ``scipy.optimize.linprog(method="highs")`` on sparse matrices. The
    path is written ``P = x + c`` with the correction split into non-negative
    slacks ``c = c+ - c-`` (``0 <= c+, c- <= bound``: the crop constraint), and
    each difference likewise, ``D^j P = p_j - n_j`` with ``p_j, n_j >= 0`` and
    cost ``w_j (p_j + n_j)`` (equality rows ``D^j (c+ - c-) - p_j + n_j =
    -D^j x``). At the optimum ``p_j + n_j = |D^j P|``. The L1 norms favour
    paths made of constant, linear and parabolic segments (static camera,
    constant pan, smooth transitions). The small proximity term ``eps`` (not
    in the paper) makes the optimum unique where the derivative terms do not
    decide (e.g. a constant path stays the same constant instead of any
    constant within the bound). The problem is solved in units of ``bound``
    (variables of order 1) and the result clipped to the bound against solver
    tolerances. About 2 s for 3000 frames on one core.

    Parameters
    ----------
    x : array, shape (n,)
        Measured path of one parameter.
    bound : float
        Largest allowed ``|x - P|`` (units of ``x``); ``<= 0`` returns ``x``.
    weights : (w1, w2, w3)
        Weights of the first, second and third differences (paper: 10, 1, 100).
    proximity : float
        ``eps`` above, per frame, in units of ``bound``.

    Returns
    -------
    array, shape (n,)

    Raises
    ------
    RuntimeError
        The solver did not reach an optimum.
    """
    xa = np.asarray(x, dtype=np.float64)
    n = xa.shape[0]
    if n <= 1 or not bound > 0:
        return xa.copy()
    z = (xa - xa[0]) / bound
    orders = [j for j in (1, 2, 3) if n > j]
    sizes = [n - j for j in orders]
    total = sum(sizes)
    n_var = 2 * n + 2 * total
    blocks: list[sp.csr_matrix] = []
    rhs: list[FloatArray] = []
    costs: list[FloatArray] = [np.full(2 * n, float(proximity))]
    col = 2 * n
    for j, m in zip(orders, sizes):
        dj = _difference_matrix(n, j)
        eye_m = sp.identity(m, format="csr")
        left = sp.csr_matrix((m, col - 2 * n))
        right = sp.csr_matrix((m, n_var - col - 2 * m))
        blocks.append(sp.hstack([dj, -dj, left, -eye_m, eye_m, right], format="csr"))
        rhs.append(-(dj @ z))
        costs.append(np.full(2 * m, weights[j - 1]))
        col += 2 * m
    hi = np.concatenate([np.ones(2 * n), np.full(2 * total, np.inf)])
    res = linprog(
        np.concatenate(costs), A_eq=sp.vstack(blocks, format="csr"), b_eq=np.concatenate(rhs),
        bounds=np.column_stack([np.zeros(n_var), hi]), method="highs",
    )
    if res.status != 0 or res.x is None:
        raise RuntimeError(f"l1-optimal: the linear program failed ({res.message})")
    corr = np.clip(np.asarray(res.x[:n] - res.x[n:2 * n], dtype=np.float64), -1.0, 1.0)
    return np.asarray(np.clip(xa[0] + (z + corr) * bound, xa - bound, xa + bound), dtype=np.float64)


class L1OptimalSmoother(SmootherBase):
    """``l1-optimal``: Grundmann, Kwatra & Essa 2011, per similarity parameter.

    Each of ``angle_rad``, ``log_scale``, ``tx_px``, ``ty_px`` is smoothed by
    its own LP (:func:`l1_optimal_path`, weights 10, 1, 100). This decouples
    the paper's joint LP over the affine/similarity parameters, whose crop
    constraint keeps the warped crop-window corners inside the frame; here the
    crop budget is a box on the parameter differences instead:

    ``|tx_meas - tx_smooth| <= budget * shift_x``, same for ``ty`` with
    ``shift_y``, ``|angle diff| <= budget * max_rotation``,
    ``|log_scale diff| <= budget * log1p(max_zoom)``

    with the bounds of :class:`~stabcli.compensation.warping.Bounds` for ``compensation``
    (see :meth:`bounds`). The parameter difference approximates the
    correction ``N^{-1} M`` for small corrections. The pipeline's soft limit
    is the identity only up to ``knee`` times the bound: pass
    ``budget=compensation.knee`` to keep the L1 corrections out of it.
    Offline over the whole clip (``latency_frames`` = :data:`WHOLE_SEQUENCE`).

    Parameters
    ----------
    compensation : CompensationConfig
        Crop budget (default ``CompensationConfig()``).
    budget : float
        Fraction of the bounds the LP may use, in (0, 1].
    weights : (w1, w2, w3)
    proximity : float
        Tie-breaking weight of ``|P - x|_1`` (see :func:`l1_optimal_path`).
    """

    causal = False
    latency_frames = WHOLE_SEQUENCE

    def __init__(self, compensation: CompensationConfig | None = None, budget: float = 1.0,
                 weights: tuple[float, float, float] = (10.0, 1.0, 100.0), proximity: float = 1e-3) -> None:
        self.compensation = compensation if compensation is not None else CompensationConfig()
        if not 0.0 < budget <= 1.0:
            raise ConfigError("l1-optimal budget must be in (0, 1]")
        self.budget = float(budget)
        if len(weights) != 3 or any(not (math.isfinite(w) and w >= 0) for w in weights):
            raise ConfigError("l1-optimal weights must be three non-negative numbers")
        self.weights = (float(weights[0]), float(weights[1]), float(weights[2]))
        self.proximity = float(proximity)
        self.description = (
            f"L1-optimal camera path (Grundmann et al. 2011), weights {self.weights}, "
            "per parameter (offline, whole clip)"
        )

    def bounds(self, width: int, height: int) -> FloatArray:
        """Per-parameter bound on ``|measured - smoothed|``: [rad, log, px, px], shape (4,)."""
        c = self.compensation
        sx, sy = c.shift_bounds_px(width, height)
        b = float(self.budget)
        return np.array([b * math.radians(c.rotation_budget_deg()), b * math.log1p(c.max_zoom), b * sx, b * sy],
                        dtype=np.float64)

    def latency_at(self, fps: float) -> int:
        return WHOLE_SEQUENCE

    def smooth(self, track: MotionTrack) -> FloatArray:
        b = self.bounds(track.width, track.height)
        out = np.empty_like(track.poses)
        for j in range(4):
            out[:, j] = l1_optimal_path(track.poses[:, j], float(b[j]), self.weights, self.proximity)
        return out
