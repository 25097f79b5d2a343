"""The log-likelihood of a recorded commanded filter, replayed with other noise levels.

An :class:`~stabcli.intention.kalman.IntentionEstimator` built with
``record=True`` keeps, per commanded channel, every call its commanded filter
was given (:attr:`~stabcli.intention.kalman.IntentionEstimator.trace`: the
measurements, the inputs, the frame intervals and the shifts that turn the
commanded motion into the first frame's axes). Replaying that trace with
another model noise and jitter gives the innovations that filter would have
had, so the log-likelihood of the measurements under those noise levels
(:func:`~stabcli.intention.fallback.innovation_log_likelihood`, the Student-t
of the fallback's evidence): :func:`likelihood` for one pair, through the same
:class:`~stabcli.intention.kalman.ChannelFilter`, and :func:`likelihoods` for
many pairs in one pass (:func:`~stabcli.intention.gaussian.predict_stacked`,
:func:`~stabcli.intention.gaussian.update_stacked`).
:func:`~stabcli.intention.noise.choose_model_noise` picks the likeliest pair.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import numpy as np
from numpy.typing import NDArray

from stabcli.intention.fallback import innovation_log_likelihood
from stabcli.intention.gaussian import predict_stacked, update_stacked
from stabcli.intention.kalman import ChannelFilter, IntentionEstimator
from stabcli.intention.state_space import DelayedInputs, StateModel, initial_covariance, step_noise

Array = NDArray[np.float64]


def likelihood(intention: IntentionEstimator, channel: str, model_noise: float,
               jitter: float | None = None) -> tuple[float, int]:
    """The log-likelihood of what the commanded filter of ``channel`` was given, under other noise.

    Parameters
    ----------
    intention : IntentionEstimator
        Built with ``record=True``, after its run.
    channel : str
        A commanded channel.
    model_noise : float
        The model noise to replay with, channel units per sqrt(s).
    jitter : float, optional
        The measurement noise (jitter) to replay with; None: the configured.

    Returns
    -------
    log_likelihood : float
        Nats, Student-t as :func:`~stabcli.intention.fallback.innovation_log_likelihood`, summed over the updates.
    updates : int
        The number of updates.
    """
    assert intention.trace is not None, "record=True first"
    j = intention.configured_jitter[channel]
    f: ChannelFilter | None = None
    total, updates = 0.0, 0
    for event in intention.trace.get(channel, []):
        if event[0] == "start":
            f = ChannelFilter(partial(intention.commanded_model, channel, model_noise=model_noise,
                                      jitter=j if jitter is None else jitter), j, intention.nominal_dt_s)
            f.start(event[1])
        elif f is None:
            continue
        elif event[0] == "predict":
            f.predict(event[1], event[2])
        elif event[0] == "shift":
            f.shift(event[1])
        else:
            e = f.update(event[1], event[2] if len(event) > 2 else 0.0)
            total += innovation_log_likelihood(float(e), f.S)
            updates += 1
    return total, updates


def likelihoods(intention: IntentionEstimator, channel: str,
                pairs: Sequence[tuple[float, float]]) -> tuple[Array, int]:
    """:func:`likelihood` for many ``(model_noise, jitter)`` pairs at once, and the number of updates.

    The same filter equations with the states and covariances of all pairs stacked
    (:func:`~stabcli.intention.gaussian.predict_stacked`,
    :func:`~stabcli.intention.gaussian.update_stacked`): the matrices ``F``, ``B`` and
    ``H`` do not depend on the noise, so one pass over the record serves every pair
    (:func:`likelihood` is the reference, one filter per pair).

    Returns
    -------
    log_likelihoods : array, shape (len(pairs),)
        Nats, one per pair.
    updates : int
        The number of updates.
    """
    assert intention.trace is not None, "record=True first"
    j0 = intention.configured_jitter[channel]
    g = len(pairs)
    total = np.zeros(g)
    updates = 0
    models: list[StateModel] = []
    Q = np.zeros((g, 0, 0))
    R = np.zeros(g)
    built_dt: float | None = None
    x = np.zeros((g, 0))
    P = np.zeros((g, 0, 0))
    inputs: DelayedInputs | None = None

    def build(dt_s: float) -> list[StateModel]:
        return [intention.commanded_model(channel, dt_s, model_noise=q, jitter=r) for q, r in pairs]

    for event in intention.trace.get(channel, []):
        if event[0] == "start":
            models, built_dt = build(intention.nominal_dt_s), intention.nominal_dt_s
            Q, R = np.stack([m.Q for m in models]), np.array([m.R[0, 0] for m in models])
            n = models[0].F.shape[0]
            x = np.zeros((g, n))
            x[:, 0] = event[1]
            P = np.stack([initial_covariance(m, j0) for m in models])
            inputs = DelayedInputs(models[0].delays)
        elif inputs is None:
            continue
        elif event[0] == "predict":
            dt_s = float(event[1])
            if built_dt is None or abs(dt_s - built_dt) > 0.005 * built_dt:  # as ChannelFilter._set_dt
                models, built_dt = build(dt_s), dt_s
                Q, R = np.stack([m.Q for m in models]), np.array([m.R[0, 0] for m in models])
            m0 = models[0]
            w, before = inputs.push(np.asarray(event[2], dtype=np.float64))  # a commanded filter has inputs
            step_q = np.stack([step_noise(m, before, j0) for m in models]) if before.any() else Q
            x, P = predict_stacked(x, P, m0.F, step_q, u=w, B=m0.B)
        elif event[0] == "shift":
            x[:, 0] += event[1]
        else:
            extra = float(event[2]) if len(event) > 2 else 0.0
            x, P, y, S = update_stacked(x, P, float(event[1]), R + extra, models[0].H)
            total += innovation_log_likelihood(y, S)
            updates += 1
    return total, updates
