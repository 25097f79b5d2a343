"""Identify a vehicle model from a flight log (paper sections 3.1-3.4), validated on held-out time.

Input: the measured camera path of a flight (the accumulated pose that
``stabilize`` measures, same code) and the commands. Per channel (angle,
scale, x, y), **which commands drive it is found, not assumed** (Table 1 is
one answer, an acro FPV quad another):

1. **Validation** (:mod:`~stabcli.intention.identify.problem`). The flight is
   cut into ``k`` contiguous time blocks (``k = 5``); each is held out in
   turn, the model fitted on the rest (less a guard of ``GUARD_S`` either
   side, so the zero-phase filter does not leak the held-out block into the
   training data) and its error measured on the held-out block. Every choice
   below is made on these **held-out errors**, and they are what the fit
   report and the model JSON give (:mod:`~stabcli.intention.identify.report`).
   On a fold's training blocks the gains carry a small ridge (``GRID_RIDGE``),
   so a command those blocks never show (one the pilot used only in the
   held-out block) predicts nothing there instead of a gain fitted to nothing.
2. **Mapping** (forward selection, :mod:`~stabcli.intention.identify.channel`).
   Starting from no input (the no-command filter: zero modelled velocity),
   the command whose addition lowers the channel's held-out RMSE most is
   added, as long as it lowers it by at least ``IMPROVEMENT`` and explains at
   least ``MIN_EXPLAINED`` of the no-input variance (a clear improvement, not
   noise). This screening models each candidate with a linear static part and
   the best FOPDT of a grid (chosen and fitted on each fold's training
   blocks); the selected inputs are then fitted in full (3, 4) and validated
   again. Commands with too little excitation (used in under 5 % of the
   flight or at fewer than 3 amplitudes) are not candidates
   (:mod:`~stabcli.intention.identify.excitation`).
3. **Dynamic linear part** (3.4, :mod:`~stabcli.intention.identify.dynamics`)
   of the selected inputs: first order plus dead time
   ``Kp exp(-Td s) / (1 + Tp s)`` from the static output to the channel's
   velocity. Starting values from a grid of time constants (gains by linear
   least squares), then one joint nonlinear least-squares fit of every
   input's ``(Kp, Tp, Td, L)``, with the saturation ``L tanh(q / L)`` (unit
   slope at 0, so ``Kp`` is the small-signal gain) as the static part during
   the fit. The model is simulated on a grid ten times finer than the frames
   from the zero-order-held commands and compared with the measured
   per-frame **position increments**, both low-passed by the same zero-phase
   filter to tame the jitter. Standard errors come from the Jacobian, scaled
   by the residuals' autocorrelation (the low-passed residuals are far from
   independent: the effective sample size is ``n / (1 + 2 sum rho_k)``, the
   sum over the initial positive lags).
4. **Static nonlinear part** (3.3, :mod:`~stabcli.intention.identify.statics`)
   per input, chosen by held-out error among the saturation ``L tanh(q / L)``
   of the dynamic fit, a **monotone** 5-neuron network (positive hidden
   weights and output weights of one sign, pinned to ``f(0) = 0``, flat
   outside the command range it was fitted on) and the eq. 6 polynomial (also
   pinned and clipped). Network and polynomial are fitted, as in the paper,
   to steady-state points ``(q, v_ss / Kp)`` from the settled parts of
   constant-command holds of the training blocks (other inputs' contributions
   removed); each form's held-out error is that of the whole model's velocity
   on the held-out block. The saturation is kept unless another form is
   better by more than ``STATIC_MARGIN`` (the simplest form that explains the
   data).

:func:`identify_model` (:mod:`~stabcli.intention.identify.model`) runs this
for every channel and assembles the model. Units are those of
:mod:`stabcli.intention.vehicle` (angle rad per second, frame widths per second,
log-scale per second, seconds), so the model transfers across resolutions and
frame rates.

The names below are the package's entry points; the modules hold the rest.
"""

from stabcli.intention.identify.channel import IMPROVEMENT, ChannelFit, InputFit, identify_channel
from stabcli.intention.identify.excitation import MIN_ACTIVE_SHARE, MIN_LEVELS, excitation
from stabcli.intention.identify.model import check_loadable, identify_model, load_fitting_libraries
from stabcli.intention.identify.problem import FOLDS, level_axes
from stabcli.intention.identify.report import fit_report, format_report
from stabcli.intention.identify.statics import fit_static_network, fit_static_polynomial

__all__ = [
    "FOLDS",
    "IMPROVEMENT",
    "MIN_ACTIVE_SHARE",
    "MIN_LEVELS",
    "ChannelFit",
    "InputFit",
    "check_loadable",
    "excitation",
    "fit_report",
    "fit_static_network",
    "fit_static_polynomial",
    "format_report",
    "identify_channel",
    "identify_model",
    "level_axes",
    "load_fitting_libraries",
]
