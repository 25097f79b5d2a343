"""Identify one channel: which commands drive it (forward selection), their fit, held-out errors.

:func:`identify_channel` screens every candidate command on the grid
(:func:`~stabcli.intention.identify.dynamics.grid_held_out_rmse`) and adds,
one at a time, the command that lowers the channel's held-out RMSE most, as
long as it lowers it by :data:`IMPROVEMENT` and explains
:data:`MIN_EXPLAINED` of the no-input variance. The selected inputs are then
fitted jointly and validated
(:func:`~stabcli.intention.identify.dynamics.fit_and_validate`), their static
parts chosen (:func:`~stabcli.intention.identify.statics.choose_statics`),
and stretches where the vehicle did not follow its commands left out
(:func:`~stabcli.intention.identify.excitation.stalled_samples`). The outcome
is a :class:`ChannelFit` of :class:`InputFit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stabcli.intention.identify.dynamics import (
    GRID,
    START_LIMIT,
    TD_MAX_S,
    TP_MAX_S,
    ValidatedFit,
    fit_and_validate,
    fit_grid_point,
    grid_held_out_rmse,
    grid_responses,
    standard_errors,
)
from stabcli.intention.identify.excitation import MIN_LEVELS, is_excited, stalled_samples
from stabcli.intention.identify.problem import FOLDS, Array, ChannelProblem, Mask, Packed
from stabcli.intention.identify.statics import choose_statics, static_forms, steady_points
from stabcli.intention.vehicle import MlpStatic, PolynomialStatic, Static, TanhStatic
from stabcli.types import COMMAND_NAMES, MotionTrack

#: A command joins a channel when it lowers the held-out RMSE by at least this share ...
IMPROVEMENT = 0.10
#: ... and explains at least this share of the channel's held-out variance without input (so a
#: command does not join for a sliver of what the others left).
MIN_EXPLAINED = 0.02
#: How many times a channel is identified again without its stalled samples
#: (:func:`~stabcli.intention.identify.excitation.stalled_samples`; chosen on a synthetic flight
#: held at a zoom limit, tests/test_identify.py).
STALL_PASSES = 2
#: A channel's fit is credible when its held-out R^2 is at least this (clearly positive: a held-out
#: RMSE 10 % below no input can still be a negative R^2 when the measured velocity has a mean) ...
MIN_VALIDATED_R2 = 0.1
#: ... and each input's time constant and dead time are inside the fit's bounds (below this share of
#: the upper bound) and its time constant is determined (standard error at most the value).
AT_BOUND = 0.99


@dataclass
class InputFit:
    """Fit of one command's part of a channel.

    ``kp``, ``tp_s``, ``td_s`` and ``limit``: the joint fit on the whole
    flight, with the standard errors ``kp_std``, ``tp_std``, ``td_std``.
    ``static`` is the chosen static part (``static_kind``: ``tanh``, ``mlp`` or
    ``polynomial``); ``network`` and ``polynomial`` the other forms fitted to
    the ``static_points`` (none: too few), with their in-sample RMSEs;
    ``validation`` the chosen kind (``static``) and the held-out RMSE of the
    channel's model velocity with each static form (``rmse_tanh``,
    ``rmse_mlp``, ``rmse_polynomial``; NaN: too few steady-state points), in
    the channel's model units.
    """

    command: str
    kp: float
    tp_s: float
    td_s: float
    kp_std: float = math.nan
    tp_std: float = math.nan
    td_std: float = math.nan
    limit: float = math.inf
    static: Static = field(default_factory=lambda: TanhStatic(5.0))
    static_kind: str = "tanh"
    network: MlpStatic | None = None
    polynomial: PolynomialStatic | None = None
    network_rmse: float = math.nan
    polynomial_rmse: float = math.nan
    validation: dict[str, Any] = field(default_factory=dict)
    static_points: tuple[Array, Array] = field(default_factory=lambda: (np.zeros(0), np.zeros(0)))

    def gain_at(self, q: float) -> float:
        """Steady-state velocity of the model at command ``q`` (``Kp f(q)``, model units)."""
        return float(self.kp * self.static(np.array([q]))[0])

    def small_signal_gain(self) -> float:
        """``Kp f'(0)``: the velocity per unit command near 0."""
        h = 1e-4
        return (self.gain_at(h) - self.gain_at(-h)) / (2 * h)


@dataclass
class ChannelFit:
    """Fit of one channel: the inputs found and how well the model explains held-out data.

    ``r2`` and ``nrmse`` are of the held-out predictions (each block predicted
    by the model fitted on the others); ``validation_rmse`` their RMSE and
    ``none_rmse`` that of no input (zero modelled velocity), in model units;
    ``candidates``: per candidate command, the held-out RMSE of the channel with that
    command added to the ones selected before it (or why it was no candidate).
    """

    channel: str
    inputs: list[InputFit]
    r2: float = math.nan
    nrmse: float = math.nan
    validation_rmse: float = math.nan
    none_rmse: float = math.nan
    candidates: dict[str, Any] = field(default_factory=dict)
    time_s: Array = field(default_factory=lambda: np.zeros(0))
    measured_velocity: Array = field(default_factory=lambda: np.zeros(0))
    model_velocity: Array = field(default_factory=lambda: np.zeros(0))
    stalled_s: float = 0.0
    #: Why the channel's fit was rejected (empty: it was not): an input at a bound of the fit or
    #: undetermined, or a held-out R^2 below :data:`MIN_VALIDATED_R2`; ``inputs`` is then empty.
    rejected: str = ""


def input_doubt(f: InputFit) -> str:
    """Why a fitted input is no fit (empty when it is one): a time constant or dead time at its bound,
    or a time constant whose standard error exceeds it."""
    if f.tp_s >= AT_BOUND * TP_MAX_S:
        return f"{f.command}: its time constant {f.tp_s:.3f} s is at the fit's bound ({TP_MAX_S:g} s)"
    if f.td_s >= AT_BOUND * TD_MAX_S:
        return f"{f.command}: its dead time {f.td_s:.3f} s is at the fit's bound ({TD_MAX_S:g} s)"
    if not (math.isfinite(f.tp_std) and f.tp_std <= f.tp_s):
        return f"{f.command}: its time constant {f.tp_s:.3f} +- {f.tp_std:.3g} s is not determined"
    return ""


def identify_channel(log: MotionTrack, channel: str, *, lowpass_hz: float = 2.0,
                     commands: tuple[str, ...] | None = None, search: bool = True,
                     folds: int = FOLDS, response_grids: dict[str, Array] | None = None,
                     min_levels: int = MIN_LEVELS) -> ChannelFit:
    """Identify one channel (see the module docstring and :mod:`stabcli.intention.identify`).

    ``commands``: the candidate commands (default: every command with enough
    excitation: :data:`~stabcli.intention.identify.excitation.MIN_ACTIVE_SHARE`
    and ``min_levels`` amplitudes). ``search``: choose among them by forward
    selection on the held-out error; ``False``: fit exactly ``commands``.
    ``response_grids``: each command's unit-gain grid responses
    (:func:`~stabcli.intention.identify.dynamics.grid_responses`), shared by
    the channels of one flight (they depend on the log, not on the channel);
    filled as computed.

    Stretches where the vehicle did not follow its commands
    (:func:`~stabcli.intention.identify.excitation.stalled_samples` of the
    fitted model) are left out and the channel identified again, up to
    :data:`STALL_PASSES` times; ``ChannelFit.stalled_s`` says how much went.
    """
    prob = ChannelProblem(log, channel, lowpass_hz)
    grids = {} if response_grids is None else response_grids
    measured_valid = prob.valid.copy()
    fit = _identify_pass(prob, log, commands, search, folds, grids, min_levels)
    excluded = np.zeros_like(measured_valid)
    for _ in range(STALL_PASSES):
        if not fit.inputs:
            break
        stalled = stalled_samples(measured_valid, prob.measured, fit.model_velocity, prob.fps)
        if np.array_equal(stalled, excluded):
            break
        excluded = stalled
        prob.valid = measured_valid & ~stalled
        fit = _identify_pass(prob, log, commands, search, folds, grids, min_levels)
    fit.stalled_s = float(np.sum(np.diff(log.time_s)[excluded & measured_valid]))
    return _credible(fit, prob, log, folds, grids, min_levels)


def _credible(fit: ChannelFit, prob: ChannelProblem, log: MotionTrack, folds: int, grids: dict[str, Array],
              min_levels: int) -> ChannelFit:
    """The fit without its doubtful inputs (refitted on the others), or rejected (no inputs, with the reason)."""
    reasons: list[str] = []
    for _ in range(len(fit.inputs)):
        doubts = {f.command: why for f in fit.inputs if (why := input_doubt(f))}
        if not doubts:
            break
        reasons += doubts.values()
        keep = tuple(f.command for f in fit.inputs if f.command not in doubts)
        if not keep:
            return _rejected(fit, "; ".join(reasons))
        stalled = fit.stalled_s
        fit = _identify_pass(prob, log, keep, False, folds, grids, min_levels)
        fit.stalled_s = stalled
    if fit.inputs and not fit.r2 >= MIN_VALIDATED_R2:
        reasons.append(f"{'+'.join(f.command for f in fit.inputs)}: held-out R2 {fit.r2:.3f} is below "
                       f"{MIN_VALIDATED_R2:g}")
        return _rejected(fit, "; ".join(reasons))
    return fit


def _rejected(fit: ChannelFit, reason: str) -> ChannelFit:
    return ChannelFit(channel=fit.channel, inputs=[], r2=fit.r2, nrmse=math.nan, validation_rmse=fit.none_rmse,
                      none_rmse=fit.none_rmse, candidates=fit.candidates, time_s=fit.time_s,
                      measured_velocity=fit.measured_velocity, model_velocity=np.zeros_like(fit.measured_velocity),
                      stalled_s=fit.stalled_s, rejected=reason)


def _identify_pass(prob: ChannelProblem, log: MotionTrack, commands: tuple[str, ...] | None, search: bool,
                   folds: int, grids: dict[str, Array], min_levels: int) -> ChannelFit:
    """One identification of the channel of ``prob`` on the samples ``prob.valid``."""
    blocks = prob.folds(folds)
    candidates: tuple[str, ...] = (tuple(c for c in COMMAND_NAMES if is_excited(log, c, min_levels))
                                   if commands is None else tuple(commands))
    none_rmse = float(np.sqrt(np.mean(prob.measured[prob.valid] ** 2)))
    report: dict[str, Any] = {c: "too little excitation" for c in COMMAND_NAMES
                              if commands is None and c not in candidates}
    for c in candidates:
        if c not in grids:
            grids[c] = grid_responses(prob, c)
    responses = {c: grids[c] for c in candidates}
    selected = _select_inputs(prob, responses, candidates, search, blocks, none_rmse, report)
    if not selected:
        return ChannelFit(channel=prob.channel, inputs=[], r2=0.0, nrmse=math.nan, validation_rmse=none_rmse,
                          none_rmse=none_rmse, candidates=report, time_s=log.time_s[1:],
                          measured_velocity=prob.measured, model_velocity=np.zeros_like(prob.measured))
    cmds, p0 = _starting_params(prob, responses, selected)
    chosen = fit_and_validate(prob, cmds, p0, blocks)
    fits = _input_fits(prob, chosen, blocks)
    model_v = prob.model_velocity(cmds, {f.command: f.static for f in fits}, chosen.params)
    test = np.isfinite(chosen.cv_prediction)
    meas = prob.measured[test]
    resid = chosen.cv_prediction[test] - meas
    r2 = 1.0 - float(np.sum(resid**2)) / max(1e-30, float(np.sum((meas - meas.mean()) ** 2)))
    nrmse = float(np.sqrt(np.mean(resid**2))) / max(1e-30, float(np.ptp(meas)))
    return ChannelFit(channel=prob.channel, inputs=fits, r2=r2, nrmse=nrmse, validation_rmse=chosen.cv_rmse,
                      none_rmse=none_rmse, candidates=report, time_s=log.time_s[1:],
                      measured_velocity=prob.measured, model_velocity=model_v)


def _select_inputs(prob: ChannelProblem, responses: dict[str, Array], candidates: tuple[str, ...], search: bool,
                   blocks: list[tuple[Mask, Mask]], none_rmse: float, report: dict[str, Any]) -> dict[str, int]:
    """The channel's inputs, each at its grid point (an index into :data:`~stabcli.intention.identify.dynamics.GRID`).

    With ``search``, by forward selection on the held-out error of the grid
    fits (each candidate's RMSE, selected or not, recorded in ``report``);
    without, every candidate.
    """
    selected: dict[str, int] = {}
    if search:
        current = none_rmse
        remaining = list(candidates)
        while remaining:
            trials = {c: grid_held_out_rmse(prob, responses, selected, c, blocks) for c in remaining}
            for c, rmse in trials.items():
                report[c] = {"selected": False, "rmse": round(rmse, 6)}
            c = min(trials, key=lambda x: trials[x])
            explained = (current**2 - trials[c] ** 2) / max(none_rmse**2, 1e-30)
            if not (trials[c] < (1.0 - IMPROVEMENT) * current and explained >= MIN_EXPLAINED):
                break
            selected[c] = fit_grid_point(prob, responses, selected, c, prob.valid)[0]
            current = trials[c]
            remaining.remove(c)
            report[c] = {"selected": True, "rmse": round(trials[c], 6)}
    else:
        for c in candidates:
            selected[c] = fit_grid_point(prob, responses, selected, c, prob.valid)[0]
    return selected


def _starting_params(prob: ChannelProblem, responses: dict[str, Array],
                     selected: dict[str, int]) -> tuple[tuple[str, ...], Array]:
    """The selected commands in :data:`~stabcli.types.COMMAND_NAMES` order and the joint fit's
    starting vector: their grid points, the gains of one least-squares fit of them all on the whole
    flight, the saturation at :data:`~stabcli.intention.identify.dynamics.START_LIMIT`."""
    fixed = tuple(c for c in COMMAND_NAMES if c in selected)
    last = fixed[-1]
    _, gains = fit_grid_point(prob, responses, {c: selected[c] for c in fixed if c != last}, last, prob.valid)
    gain_of = dict(zip([c for c in fixed if c != last] + [last], gains))
    return fixed, Packed.pack((gain_of[c], *GRID[selected[c]], START_LIMIT) for c in fixed)


def _input_fits(prob: ChannelProblem, chosen: ValidatedFit, blocks: list[tuple[Mask, Mask]]) -> list[InputFit]:
    """Each input of ``chosen``: its parameters and standard errors, its static forms fitted on the
    whole flight's steady-state points, and the form of least held-out error."""
    cmds, p = chosen.commands, chosen.params
    packed, std = Packed(p), Packed(standard_errors(chosen))
    statics_choice = choose_statics(prob, chosen, blocks)
    fits: list[InputFit] = []
    for i, c in enumerate(cmds):
        kp, tp, td, lim = (float(x) for x in packed.input(i))
        q_arr, v_arr = steady_points(prob, cmds, i, p, prob.valid)
        forms = static_forms(q_arr, v_arr, kp, lim)
        network, polynomial = forms.get("mlp"), forms.get("polynomial")
        network_rmse = polynomial_rmse = math.nan
        if network is not None and polynomial is not None:
            network_rmse = float(np.sqrt(np.mean((kp * network(q_arr) - v_arr) ** 2)))
            polynomial_rmse = float(np.sqrt(np.mean((kp * polynomial(q_arr) - v_arr) ** 2)))
        kind, held_out = statics_choice[i]
        if kind not in forms:  # the whole flight has fewer points than the folds had
            kind = "tanh"
        validation = {"static": kind, **{f"rmse_{k}": round(v, 6) if math.isfinite(v) else None
                                         for k, v in held_out.items()}}
        fits.append(InputFit(command=c, kp=kp, tp_s=tp, td_s=td, kp_std=float(std.kp(i)),
                             tp_std=float(std.tp(i)), td_std=float(std.td(i)), limit=lim,
                             static=forms[kind], static_kind=kind, network=network, polynomial=polynomial,
                             network_rmse=network_rmse, polynomial_rmse=polynomial_rmse,
                             validation=validation, static_points=(q_arr, v_arr)))
    return fits
