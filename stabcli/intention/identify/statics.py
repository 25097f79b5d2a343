"""The static nonlinear part (paper 3.3) of each input: saturation, monotone network or polynomial.

During the joint FOPDT fit every input's static part is the saturation
``L tanh(q / L)`` (unit slope at 0, so ``Kp`` is the small-signal gain).
Afterwards the network (:func:`fit_static_network`) and the eq. 6 polynomial
(:func:`fit_static_polynomial`), both pinned to ``f(0) = 0`` and flat outside
the commands they were fitted on, are fitted as in the paper to steady-state
points ``(q, v_ss / Kp)`` from the settled parts of constant-command holds
(:func:`steady_points`, the other inputs' contributions removed).
:func:`choose_statics` keeps, per input, the form of least held-out error of
the whole model's velocity, the saturation unless another form is better by
more than :data:`STATIC_MARGIN` (the simplest form that explains the data).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from stabcli.intention.identify.dynamics import ValidatedFit
from stabcli.intention.identify.problem import Array, ChannelProblem, Mask, Packed, saturation, saturations
from stabcli.intention.vehicle import MlpStatic, PolynomialStatic

#: A network or polynomial replaces the saturation only when its held-out RMSE is lower by more than this share.
STATIC_MARGIN = 0.02
#: Steady-state points needed to fit (and validate) a network or a polynomial.
MIN_STATIC_POINTS = 6


def _excited_range(q: Array) -> tuple[float, float] | None:
    lo, hi = float(np.min(q)), float(np.max(q))
    lo, hi = max(-1.0, lo), min(1.0, hi)
    return (lo, hi) if lo < hi else None


#: The fixed hidden layer of :func:`fit_static_network`: slopes ``w1`` (per unit of command)
#: and knee positions ``-b1 / w1`` across the command range.
NETWORK_SLOPES = (0.5, 1.0, 2.0, 4.0, 8.0)
NETWORK_KNEES = tuple(np.linspace(-1.0, 1.0, 9))
#: Bound on the hidden biases (as for a trained network: no neuron is a step).
NETWORK_BIAS_LIMIT = 6.0


def fit_static_network(q: Array, v: Array) -> tuple[MlpStatic, float]:
    """A **monotone** network of tanh neurons through 0: a convex fit, no restarts.

    ``f(q) = s sum_j w2_j (tanh(w1_j q + b1_j) - tanh(b1_j))`` with a fixed
    hidden layer (every slope of :data:`NETWORK_SLOPES` at every knee of
    :data:`NETWORK_KNEES`, biases bounded to +-6), ``w2_j >= 0`` and one sign
    ``s`` (that of the data's slope). So ``f`` is monotone and ``f(0) = 0``.
    The output weights are non-negative least squares with a light ridge, so
    the curve stays smooth between points; the fit is unique (no seeds, no
    local minima), and only the neurons with a weight are kept. The network
    clips its input to the range of ``q`` (flat outside the commands it was
    fitted on: no extrapolated bends).

    Returns the network and its (in-sample) RMSE, units of ``v``.
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    sign = 1.0 if float(np.dot(q, v)) >= 0 else -1.0
    w1 = np.repeat(np.asarray(NETWORK_SLOPES), len(NETWORK_KNEES))
    b1 = np.clip(-w1 * np.tile(np.asarray(NETWORK_KNEES), len(NETWORK_SLOPES)),
                 -NETWORK_BIAS_LIMIT, NETWORK_BIAS_LIMIT)
    basis = np.tanh(np.outer(q, w1) + b1) - np.tanh(b1)
    scale = float(np.std(v)) or 1.0
    ridge = 1e-3 * scale
    a = np.vstack([basis, ridge * np.eye(len(w1))])
    from scipy import optimize

    w2, _ = optimize.nnls(a, np.concatenate([sign * v, np.zeros(len(w1))]))
    keep = w2 > 0
    if not np.any(keep):  # no monotone curve of that sign fits better than 0
        keep = np.zeros(len(w1), dtype=bool)
        keep[0] = True
    w1, b1, w2 = w1[keep], b1[keep], sign * w2[keep]
    net = MlpStatic(tuple(map(float, w1)), tuple(map(float, b1)), tuple(map(float, w2)),
                    float(-np.dot(w2, np.tanh(b1))), _excited_range(q))
    return net, float(np.sqrt(np.mean((net(q) - v) ** 2)))


def fit_static_polynomial(q: Array, v: Array, degree: int = 5) -> tuple[PolynomialStatic, float]:
    """Eq. 6: least-squares polynomial (highest power first) and its in-sample RMSE.

    The polynomial clips its input to the range of ``q`` (flat outside it).
    """
    deg = min(degree, max(1, len(q) - 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        coef = np.polyfit(q, v, deg)
    coef = np.concatenate([np.zeros(degree - deg), coef])
    rmse = float(np.sqrt(np.mean((np.polyval(coef, q) - v) ** 2)))
    return PolynomialStatic(tuple(map(float, coef)), _excited_range(np.asarray(q, dtype=np.float64))), rmse


def _pinned(poly: PolynomialStatic) -> PolynomialStatic:
    """``poly`` shifted so that ``P(0) = 0`` (no command, no motion)."""
    c = list(poly.coefficients)
    c[-1] -= float(poly(np.zeros(1))[0])
    return PolynomialStatic(tuple(c), poly.q_range)


def _hold_segments(q: Array, t: Array, min_s: float) -> list[tuple[int, int]]:
    """Index ranges [i, j) where ``q`` stays constant for at least ``min_s``."""
    out = []
    i = 0
    n = len(q)
    while i < n:
        j = i + 1
        while j < n and abs(q[j] - q[i]) < 1e-3:
            j += 1
        if t[j - 1] - t[i] >= min_s:
            out.append((i, j))
        i = j
    return out


def steady_points(prob: ChannelProblem, fit_cmds: tuple[str, ...], i: int, params: Array,
                  mask: Mask) -> tuple[Array, Array]:
    """Steady-state points ``(q, v_ss)`` of input ``i``: settled parts of its holds inside
    ``mask``, the other inputs' modelled velocity removed; with the point (0, 0).

    ``params``: the joint fit's (:class:`~stabcli.intention.identify.problem.Packed`),
    each input's static part its saturation.
    """
    c = fit_cmds[i]
    parts = prob.parts(fit_cmds, saturations(fit_cmds, params), params)
    others = np.sum(parts, axis=0) - parts[i]
    packed = Packed(params)
    tp, td = float(packed.tp(i)), float(packed.td(i))
    settle = td + 3.0 * tp
    t = prob.time_s
    q = prob.q_frames[c]
    qs, vs = [0.0], [0.0]
    for a, b in _hold_segments(q[1:], t[1:], settle + 0.2):
        sel = np.arange(a, b)
        sel = sel[(t[1 + sel] >= t[1 + a] + settle) & mask[sel]]
        if len(sel) >= 3:
            qs.append(float(q[1 + a]))
            vs.append(float(np.mean(prob.raw_velocity[sel] - others[sel])))
    return np.array(qs), np.array(vs)


def static_forms(q: Array, v: Array, kp: float, limit: float) -> dict[str, Any]:
    """The candidate static parts for steady-state points ``(q, v)`` (``v / kp`` fitted), by kind:
    ``tanh`` (the saturation at ``limit``) always, ``mlp`` and ``polynomial`` when there are
    :data:`MIN_STATIC_POINTS` over a range of commands."""
    forms: dict[str, Any] = {"tanh": saturation(limit)}
    if len(q) >= MIN_STATIC_POINTS and abs(kp) > 1e-12 and _excited_range(q) is not None:
        forms["mlp"] = fit_static_network(q, v / kp)[0]
        forms["polynomial"] = _pinned(fit_static_polynomial(q, v / kp)[0])
    return forms


def choose_statics(prob: ChannelProblem, fit: ValidatedFit,
                   folds: list[tuple[Mask, Mask]]) -> list[tuple[str, dict[str, float]]]:
    """Per input: the static form of least held-out error (the saturation unless beaten by
    more than :data:`STATIC_MARGIN`) and every form's held-out RMSE (NaN: too few points).

    Each fold's forms are fitted to the steady-state points of its training
    blocks at that fold's parameters, and its held-out block predicted by
    them, the other inputs keeping their saturations.
    """
    cmds = fit.commands
    out = []
    for i, c in enumerate(cmds):
        sse = {"tanh": 0.0, "mlp": 0.0, "polynomial": 0.0}
        count = 0
        for (train, test), p in zip(folds, fit.fold_params):
            q, v = steady_points(prob, cmds, i, p, train)
            packed = Packed(p)
            forms = static_forms(q, v, float(packed.kp(i)), float(packed.limit(i)))
            count += int(test.sum())
            base = saturations(cmds, p)
            for kind in sse:
                if kind not in forms:
                    sse[kind] = math.nan
                    continue
                statics = {**base, c: forms[kind]}
                err = (prob.model_velocity(cmds, statics, p) - prob.measured)[test]
                sse[kind] += float(np.sum(err**2))
        rmse = {kind: math.sqrt(value / max(count, 1)) if math.isfinite(value) else math.nan
                for kind, value in sse.items()}
        chosen = "tanh"
        for kind in ("mlp", "polynomial"):
            if math.isfinite(rmse[kind]) and rmse[kind] < (1.0 - STATIC_MARGIN) * rmse[chosen]:
                chosen = kind
        out.append((chosen, rmse))
    return out
