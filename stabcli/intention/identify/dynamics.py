"""The dynamic linear part (paper 3.4): FOPDT fits of a channel's inputs, validated on held-out blocks.

Each input is ``Kp exp(-Td s) / (1 + Tp s)`` from its static output to the
channel's velocity. Two kinds of fit, both on the low-passed velocity of a
:class:`~stabcli.intention.identify.problem.ChannelProblem`:

* **on the grid** (:func:`fit_grid_point`, :func:`grid_held_out_rmse`): each
  command's unit-gain responses for every ``(Tp, Td)`` of :data:`GRID` with a
  linear static part (:func:`grid_responses`), the gains by linear least
  squares. This screens candidate commands and gives the starting values.
* **jointly** (:func:`fit_jointly`): nonlinear least squares of every input's
  ``(Kp, Tp, Td, L)`` (the packed vector of
  :class:`~stabcli.intention.identify.problem.Packed`), the saturation
  ``L tanh(q / L)`` as the static part. :func:`fit_and_validate` fits a set of
  inputs on the whole flight and again on each fold's training blocks;
  :func:`standard_errors` gives the Jacobian's standard errors, scaled by
  the residuals' autocorrelation.

On a fold's training blocks the gains carry the ridge :data:`GRID_RIDGE`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from stabcli.intention.identify.problem import Array, ChannelProblem, Mask, Packed, lowpass, saturation, saturations

#: Tikhonov weight of the gains in the fits on a fold's training blocks (:func:`fit_grid_point`,
#: :func:`fit_jointly`), relative to each response's energy over the whole flight; the fits on the
#: whole flight carry none. A command used in only one time block has no excitation in the
#: training data of the fold that holds that block out, so unregularised its gain there is fitted
#: to the low-pass filter's leakage; with the ridge it shrinks to 0, the honest prediction of a
#: command the training data never showed. A gain whose training blocks hold a share f of the
#: command's energy shrinks by f / (f + this): under 0.5 % for f above 0.2
#: (docs/decisions.md: GRID_RIDGE).
GRID_RIDGE = 1e-3
#: Bounds of each input's ``(Kp, Tp, Td, L)`` in the joint fit. A multirotor answers its
#: sticks within a fraction of a second; a time constant beyond 3 s or a dead time beyond
#: 0.6 s (twice the slowest responses of the grid below) is a command fitted to the slow
#: drift of the measured path, not a response to it (docs/decisions.md: _LOWER, _UPPER).
_LOWER = np.array([-np.inf, 0.005, 0.0, 0.2])
_UPPER = np.array([np.inf, 3.0, 0.6, 5.0])
#: The upper bounds of the time constant and the dead time, s (an input fitted at one is no fit).
TP_MAX_S = float(_UPPER[1])
TD_MAX_S = float(_UPPER[2])
#: Time constants and dead times (s) of the starting grid and of the screening of candidates.
GRID = [(tp, td) for tp in (0.05, 0.1, 0.2, 0.35, 0.6, 1.0, 1.6) for td in (0.0, 0.05, 0.1, 0.2, 0.35, 0.5)]
#: The saturation limit every input's joint fit starts from.
START_LIMIT = 2.0


def _identity(q: Array) -> Array:
    """The linear static part of the grid fits."""
    return q


def fit_jointly(prob: ChannelProblem, commands: tuple[str, ...], mask: Mask, p0: Array, max_nfev: int) -> Any:
    """Joint least squares of every input's ``(Kp, Tp, Td, L)`` on the samples in ``mask``.

    The model is linear in each ``Kp``: each input's low-passed response to a
    unit gain is simulated once per parameter set, and the Jacobian takes its
    ``Kp`` column exactly and the others by one-sided differences of that input alone.

    Parameters
    ----------
    p0 : array, shape (4 m,)
        Starting values (:class:`~stabcli.intention.identify.problem.Packed`),
        clipped into the bounds.
    max_nfev : int
        The solver's budget of function evaluations.

    Returns
    -------
    scipy.optimize.OptimizeResult
        Of ``scipy.optimize.least_squares``; its residuals end with one ridge
        row per gain (zero off the folds).
    """
    m = len(commands)
    lower, upper = Packed.repeat(_LOWER, m), Packed.repeat(_UPPER, m)
    shape_upper = _UPPER[Packed.SHAPE]
    meas = prob.measured

    def unit_response(i: int, tp: float, td: float, lim: float) -> Array:
        v = prob.input_velocity(commands[i], saturation(lim), 1.0, tp, td)
        return lowpass(v, prob.fps, prob.lowpass_hz)

    cache: dict[bytes, list[Array]] = {}

    def unit_responses(p: Array) -> list[Array]:
        key = p.tobytes()
        if key not in cache:
            cache.clear()
            packed = Packed(p)
            cache[key] = [unit_response(i, *packed.shape(i)) for i in range(m)]
        return cache[key]

    start = np.clip(p0, lower + 1e-9, upper - 1e-9)
    # Each gain's ridge from its starting response (cached: the solver's first evaluation is at ``start``).
    ridge = _fold_ridge(prob, unit_responses(start)) if _is_fold(prob, mask) else np.zeros(m)

    def residual(p: Array) -> Array:
        packed = Packed(p)
        total = np.zeros_like(meas)
        for i, u in enumerate(unit_responses(p)):
            total += packed.kp(i) * u
        return np.concatenate([(total - meas)[mask], ridge * packed.gains()])

    def jacobian(p: Array) -> Array:
        packed = Packed(p)
        cols = []
        for i, base in enumerate(unit_responses(p)):
            cols.append(base)
            shape = [float(x) for x in packed.shape(i)]
            for k in range(len(shape)):
                h = 1e-4 * max(1.0, abs(shape[k]))
                if shape[k] + h > shape_upper[k]:
                    h = -h
                moved = list(shape)
                moved[k] += h
                cols.append(packed.kp(i) * (unit_response(i, *moved) - base) / h)
        penalty = np.zeros((m, Packed.WIDTH * m))
        penalty[np.arange(m), Packed.gain_slots(m)] = ridge
        return np.vstack([np.column_stack(cols)[mask], penalty])

    from scipy import optimize

    return optimize.least_squares(residual, start, jac=jacobian, bounds=(lower, upper), x_scale="jac",
                                  max_nfev=max_nfev)


def grid_responses(prob: ChannelProblem, command: str) -> Array:
    """Low-passed responses (unit gain, linear static part) of ``command`` for each grid point, shape (G, n)."""
    return np.array([lowpass(prob.input_velocity(command, _identity, 1.0, tp, td), prob.fps, prob.lowpass_hz)
                     for tp, td in GRID])


def _is_fold(prob: ChannelProblem, mask: Mask) -> bool:
    """``mask`` is a fold's training blocks, not the whole flight (where the fits carry no ridge)."""
    return not np.array_equal(mask, prob.valid)


def _fold_ridge(prob: ChannelProblem, responses: list[Array]) -> Array:
    """The ridge row weights of the gains of ``responses`` on a fold's training blocks:
    ``sqrt(GRID_RIDGE x`` each response's energy over the whole flight``)``."""
    return np.sqrt(GRID_RIDGE * np.array([float(np.sum(r[prob.valid] ** 2)) for r in responses], dtype=np.float64))


def fit_grid_point(prob: ChannelProblem, responses: dict[str, Array], fixed: dict[str, int], command: str,
                   mask: Mask) -> tuple[int, Array]:
    """Grid point of ``command`` (others at their ``fixed`` points) and gains of least squares on ``mask``
    (ridge-regularised by :data:`GRID_RIDGE` on a fold).

    ``responses``: per command, its :func:`grid_responses`. Returns the index
    into :data:`GRID` and the gains, those of ``fixed`` first, ``command``'s last.
    """
    meas = prob.measured[mask]
    base = [responses[c][j][mask] for c, j in fixed.items()]
    fold = _is_fold(prob, mask)
    if fold:
        target = np.concatenate([meas, np.zeros(len(base) + 1)])
        base_ridge = _fold_ridge(prob, [responses[c][j] for c, j in fixed.items()])
        grid_ridge = _fold_ridge(prob, list(responses[command]))
    best: tuple[float, int, Array] | None = None
    for j in range(len(GRID)):
        design = np.column_stack([*base, responses[command][j][mask]])
        if fold:
            ridge = np.diag(np.append(base_ridge, grid_ridge[j]))
            gains, *_ = np.linalg.lstsq(np.vstack([design, ridge]), target, rcond=None)
        else:
            gains, *_ = np.linalg.lstsq(design, meas, rcond=None)
        cost = float(np.sum((design @ gains - meas) ** 2))
        if best is None or cost < best[0]:
            best = (cost, j, gains)
    assert best is not None
    return best[1], best[2]


def grid_held_out_rmse(prob: ChannelProblem, responses: dict[str, Array], fixed: dict[str, int], command: str,
                       folds: list[tuple[Mask, Mask]]) -> float:
    """Held-out RMSE of the channel with ``command`` added to the ``fixed`` inputs, each a linear
    static part and FOPDT from the grid (the grid point and gains chosen on each fold's training data)."""
    sse, count = 0.0, 0
    for train, test in folds:
        j, gains = fit_grid_point(prob, responses, fixed, command, train)
        design = np.column_stack([*(responses[c][i][test] for c, i in fixed.items()), responses[command][j][test]])
        sse += float(np.sum((design @ gains - prob.measured[test]) ** 2))
        count += int(test.sum())
    return math.sqrt(sse / max(count, 1))


@dataclass
class ValidatedFit:
    """A set of inputs fitted jointly on the whole flight and validated on held-out blocks.

    ``params`` and ``result``: the whole flight's fit
    (:class:`~stabcli.intention.identify.problem.Packed`; the solver's result);
    ``fold_params``: each fold's fit on its training blocks; ``cv_rmse`` and
    ``cv_prediction``: the held-out error and prediction (each block predicted
    by its fold's fit, NaN outside the blocks).
    """

    commands: tuple[str, ...]
    params: Array
    result: Any
    fold_params: list[Array]
    cv_rmse: float
    cv_prediction: Array


def fit_and_validate(prob: ChannelProblem, commands: tuple[str, ...], p0: Array,
                     folds: list[tuple[Mask, Mask]]) -> ValidatedFit:
    """:func:`fit_jointly` on the whole flight from ``p0``, then on each fold's training blocks from that fit."""
    full = fit_jointly(prob, commands, prob.valid, p0, max_nfev=300)
    fold_params = []
    pred = np.full(len(prob.measured), np.nan)
    for train, test in folds:
        res = fit_jointly(prob, commands, train, full.x, max_nfev=50)
        fold_params.append(res.x)
        pred[test] = prob.model_velocity(commands, saturations(commands, res.x), res.x)[test]
    test_all = np.isfinite(pred)
    rmse = float(np.sqrt(np.mean((pred[test_all] - prob.measured[test_all]) ** 2)))
    return ValidatedFit(commands, full.x, full, fold_params, rmse, pred)


def _correlation_factor(r: Array, max_lag: int = 300) -> float:
    """``1 + 2 sum rho_k`` over the initial positive autocorrelations of ``r``:
    the variance inflation of a mean (``n / n_eff``) for correlated residuals."""
    x = np.asarray(r, dtype=np.float64) - float(np.mean(r))
    c0 = float(np.dot(x, x))
    if not c0 > 0:
        return 1.0
    total = 0.0
    for k in range(1, min(max_lag, len(x) // 4)):
        rho = float(np.dot(x[:-k], x[k:])) / c0
        if rho <= 0:
            break
        total += rho
    return 1.0 + 2.0 * total


def standard_errors(fit: ValidatedFit) -> Array:
    """Standard errors of the whole flight's parameters (laid out as ``fit.params``, NaN if singular).

    From the Jacobian at the solution and the residual variance, scaled by
    the residuals' autocorrelation (:func:`_correlation_factor`: the
    low-passed residuals are far from independent).
    """
    p, res = fit.params, fit.result
    m = len(fit.commands)
    fun, jac = res.fun[:-m], res.jac[:-m]  # without the gains' ridge rows
    dof = max(1, len(fun) - len(p))
    s2 = float(np.sum(fun**2)) / dof * _correlation_factor(fun)
    try:
        std = np.sqrt(np.clip(np.diag(np.linalg.pinv(jac.T @ jac) * s2), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(len(p), math.nan)
    return np.asarray(std, dtype=np.float64)
