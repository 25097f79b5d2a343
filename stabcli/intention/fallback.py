"""The fallback: how far a commanded channel trusts its command model (paper section 3.5).

Per commanded channel two filters run on the same measurements: the commanded
one (the vehicle model driven by the pilot's commands) and the no-input one
(constant velocity). :class:`ModelFallback` holds that channel's blend of the
two: the evidence against the model (:func:`evidence_against`, the
log-likelihood ratio of their innovations under :func:`innovation_log_likelihood`,
with each filter's predicted variance calibrated on the video, the
``EVIDENCE_*`` constants), the model's target weight, the weight's rate limits
and the counts the summary reports. The filters themselves are in
:mod:`stabcli.intention.kalman`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stabcli.config import FilterConfig

#: Degrees of freedom of the Student-t likelihood of :func:`evidence_against`
#: (``math.inf``: Gaussian). 4 is the usual robust choice: the density is close
#: to the Gaussian within two standard deviations, and its tails grow only
#: logarithmically in the innovation. Measured motion has such tails: moving
#: objects, and frames whose motion was estimated wrong, give innovations of
#: tens of standard deviations that are not evidence about the vehicle.
EVIDENCE_DOF = 4.0

#: Time constant (s) of each filter's calibration in the evidence: the running mean of its
#: squared normalised innovations ``e^2 / S``, by which the evidence multiplies its predicted
#: variance, so the two filters are compared by the predictive densities they really have on this
#: video, not by the ones their configured noise claims: a filter whose ``S`` understates its
#: innovations is overconfident, and the few frames where correlated shake happens to follow its
#: prediction would give it a large likelihood. Long against the evidence's window, so a model that
#: starts to disagree mid-flight (a payload, the ground) is not calibrated into acceptance
#: (docs/decisions.md: EVIDENCE_CALIBRATION_S). Until the updates span it, the mean is over those
#: so far (with :data:`EVIDENCE_CALIBRATION_PRIOR_S`), so the calibration holds from the first
#: seconds. 0: no calibration.
EVIDENCE_CALIBRATION_S = 10.0
#: The configured variance counts as this many seconds of updates in the calibration's mean, so the
#: filters' start-up (their variances still settling) cannot calibrate either of them.
EVIDENCE_CALIBRATION_PRIOR_S = 2.0
#: A frame's squared normalised innovation counts at most this much in the calibration (4 sigma):
#: a cut or a moving object must not make a filter look uncertain for seconds.
EVIDENCE_CALIBRATION_CLIP = 16.0

def evidence_against(e_model: float, s_model: float, e_free: float, s_free: float,
                     dof: float = EVIDENCE_DOF) -> float:
    """One frame's log-likelihood ratio (nats) of the no-input filter over the model filter.

    Each filter's innovation ``e`` is weighed against its predicted variance
    ``S`` by a Student-t density with ``dof`` degrees of freedom and scale
    ``sqrt(S)``: ``(nu + 1)/2 (ln(1 + e_m^2/(nu S_m)) - ln(1 + e_f^2/(nu S_f))) + ln(S_m/S_f)/2``.
    With ``dof = inf`` this is the Gaussian ratio ``(e_m^2/S_m - e_f^2/S_f)/2 + ln(S_m/S_f)/2``.
    """
    return float(innovation_log_likelihood(e_free, s_free, dof) - innovation_log_likelihood(e_model, s_model, dof))


def innovation_log_likelihood(e: Any, s: Any, dof: float = EVIDENCE_DOF) -> Any:
    """One innovation's log-likelihood (nats, without the constant) under the Student-t of
    :func:`evidence_against`: ``-ln(S)/2 - (nu + 1)/2 ln(1 + e^2/(nu S))``; their difference
    between the two filters is :func:`evidence_against`. ``e``, ``s``: floats, or arrays (elementwise)."""
    if isinstance(e, np.ndarray) or isinstance(s, np.ndarray):
        sa = np.maximum(s, 1e-300)
        ra = e * e / sa
        fa = 0.5 * ra if math.isinf(dof) else 0.5 * (dof + 1.0) * np.log1p(ra / dof)
        return -fa - 0.5 * np.log(sa)
    sv = max(s, 1e-300)
    r = e * e / sv
    fit = 0.5 * r if math.isinf(dof) else 0.5 * (dof + 1.0) * math.log1p(r / dof)
    return -fit - 0.5 * math.log(sv)


class ModelFallback:
    """The weight of one commanded channel's model filter against its no-input filter.

    Each update gives each filter's innovation ``e`` and its predicted
    variance ``S`` (state uncertainty plus jitter), so its log-likelihood. The
    evidence against the model is the exponentially weighted mean (time
    constant ``innovation_window_s``) of the log-likelihood ratio, free over
    model (:func:`evidence_against`), per second of video (stated per 30 fps
    frame, so the thresholds mean the same at every frame rate): innovations
    normalised by their predicted variance, so a filter that knows it is
    uncertain is not blamed for it, and each variance scaled by how far it
    misstated that filter's innovations over the last seconds
    (:data:`EVIDENCE_CALIBRATION_S`), under a Student-t likelihood with
    :data:`EVIDENCE_DOF` degrees of freedom, so a few outlying measurements (a
    moving object, a frame whose motion came out wrong) do not outweigh many
    that the model predicts well. The model's target weight is 1 for
    ``D <= fallback_evidence_low``, 0 for ``D >= fallback_evidence_high`` and
    linear between; the weight moves toward its target by at most
    ``dt / innovation_window_s`` per frame (falling four times faster) and
    never by so much that the output moves by more than the jitter level in
    one frame. The intended pose is ``w * model + (1 - w) * free``
    (:meth:`blend`). A model that does not fit the vehicle is thereby never
    worse than the no-input filter for long.

    Parameters
    ----------
    config : FilterConfig
        ``innovation_window_s``, ``fallback`` (False: the weight stays 1) and
        the evidence thresholds.
    jitter : float
        The channel's jitter level (channel units): the most the blend may move the output in one frame.
    evidence_rate : float
        The weight of one frame's log-likelihood ratio in the evidence: the frames at 30 fps
        it spans (the nominal frame interval over 1/30 s).

    Attributes
    ----------
    weight : float
        The model filter's weight in :meth:`blend`.
    evidence : float
        The windowed evidence against the model, nats per 1/30 s.
    calibration_model, calibration_free : float
        The running mean of ``e^2 / S`` of the model filter and of the no-input filter
        (:data:`EVIDENCE_CALIBRATION_S`): how far each one's predicted variance misstates its
        innovations on this video.
    frames_dropped : int
        Frames whose weight ended below 0.5.
    first_drop_frame : int or None
        The first of them.
    """

    def __init__(self, config: FilterConfig, jitter: float, evidence_rate: float) -> None:
        self.config = config
        self.jitter = jitter
        # The evidence is a rate: nats per second, stated per frame at 30 fps. A frame at 10 fps
        # spans three 30 fps frames, so its log-likelihood ratio counts a third per frame; the
        # thresholds then ask the same evidence per second at every frame rate (per frame, a
        # 0.3 s window holds 3 frames at 10 fps: their mean crosses a per-frame threshold by chance).
        self._evidence_rate = evidence_rate
        self.weight = 1.0
        self.evidence = 0.0
        self.calibration_model = 1.0
        self.calibration_free = 1.0
        self._calibrated = 0  # updates in the calibration so far
        self.frames_dropped = 0
        self.first_drop_frame: int | None = None

    def restart(self) -> None:
        """A new segment (a scene cut): the evidence starts over; the weight, the calibration and the counts stay."""
        self.evidence = 0.0

    def update(self, e_model: float, s_model: float, e_free: float, s_free: float, gap: float, dt_s: float,
               frame: int) -> None:
        """One frame's update of both filters: its evidence, then the weight (with ``config.fallback``).

        Parameters
        ----------
        e_model, e_free : float
            The innovations of the model filter and of the no-input filter.
        s_model, s_free : float
            Their predicted variances ``S``.
        gap : float
            How far apart the two filters' values are after the update.
        dt_s : float
            The frame interval, s.
        frame : int
            The frame's index (for :attr:`first_drop_frame`).
        """
        alpha = min(1.0, dt_s / self.config.innovation_window_s)
        d = evidence_against(e_model, s_model * self.calibration_model, e_free, s_free * self.calibration_free)
        if EVIDENCE_CALIBRATION_S > 0:
            # The running mean over the updates so far (the configured 1 counting as
            # EVIDENCE_CALIBRATION_PRIOR_S of them), exponential once they span
            # EVIDENCE_CALIBRATION_S.
            self._calibrated += 1
            beta = max(min(1.0, dt_s / EVIDENCE_CALIBRATION_S),
                       1.0 / (self._calibrated + EVIDENCE_CALIBRATION_PRIOR_S / dt_s))
            self.calibration_model += beta * (min(e_model * e_model / s_model, EVIDENCE_CALIBRATION_CLIP)
                                              - self.calibration_model)
            self.calibration_free += beta * (min(e_free * e_free / s_free, EVIDENCE_CALIBRATION_CLIP)
                                             - self.calibration_free)
        self.evidence += alpha * (d * self._evidence_rate - self.evidence)
        if self.config.fallback:
            self._adapt(alpha, gap, frame)

    def target_weight(self) -> float:
        """The weight the evidence asks for: 1 at ``fallback_evidence_low`` and below, 0 at ``fallback_evidence_high``."""
        c = self.config
        return float(np.clip((c.fallback_evidence_high - self.evidence)
                             / (c.fallback_evidence_high - c.fallback_evidence_low), 0.0, 1.0))

    def _adapt(self, alpha: float, gap: float, frame: int) -> None:
        """Move the weight toward :meth:`target_weight` within its rate limits."""
        target = self.target_weight()
        w = self.weight
        # Drop fast, recover slowly: a model caught disagreeing is trusted
        # again only after a long stretch of agreement. And never faster
        # than moves the output by the jitter level in one frame: the blend
        # w * model + (1 - w) * free must not jump where the two disagree.
        most = self.jitter / gap if gap > 0 else math.inf
        w += float(np.clip(target - w, -min(4.0 * alpha, most), min(alpha / 10.0, most)))
        self.weight = w
        if w < 0.5:
            self.frames_dropped += 1
            if self.first_drop_frame is None:
                self.first_drop_frame = frame

    def blend(self, model: float, free: float) -> float:
        """The intended value: ``w * model + (1 - w) * free``."""
        w = self.weight
        return w * model + (1.0 - w) * free
