"""Filters over the measured path: none, the Kalman filters, Butterworth, moving average, Gaussian.

=================  ======  ==============  ==============================================
name               causal  latency_frames  what
=================  ======  ==============  ==============================================
``none``           yes     0               intended = measured (identity correction)
``kalman-control`` yes     0               the paper: Kalman filter with the MAV model
``kalman``         yes     0               the same without input (constant velocity)
``butterworth``    yes     0               reference [1]: 2nd-order low-pass (+ gate)
``moving-average`` no      half window     centred box filter, shrinking at the ends
``gaussian``       no      kernel radius   Gaussian filter, ``mode='nearest'``
=================  ======  ==============  ==============================================
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import butter, lfilter, lfilter_zi

from stabcli.config import FilterConfig
from stabcli.errors import ConfigError
from stabcli.geometry import Similarity
from stabcli.intention.kalman import IntentionEstimator
from stabcli.intention.tuning import tune_filter
from stabcli.intention.vehicle import CHANNEL_INPUTS, VehicleModel
from stabcli.smoothers.base import SmootherBase, positive
from stabcli.types import CHANNEL_NAMES, COMMAND_NAMES, NOMINAL_FPS, BoolArray, FloatArray, MotionTrack


class NoSmoothing(SmootherBase):
    """``none``: the intended path is the measured one (identity correction)."""

    description = "no stabilization: intended = measured (identity correction)"

    def smooth(self, track: MotionTrack) -> FloatArray:
        return track.poses.copy()



class KalmanSmoother(SmootherBase):
    """``kalman-control`` / ``kalman``: :class:`~stabcli.intention.kalman.IntentionEstimator`
    run frame by frame over the track, exactly as the causal pipeline runs it.

    Parameters
    ----------
    model : VehicleModel or None
        Vehicle model (``kalman-control`` needs one: :func:`stabcli.intention.model_choice.resolve_model`
        picks it). The no-input filter (``kalman``) uses none.
    config : FilterConfig
        Noise levels (default ``FilterConfig()``); with ``noise="auto"`` the jitter
        levels are measured on the track being smoothed
        (:func:`stabcli.intention.noise.choose_noise`; the report is kept in ``noise``).
    use_model : bool
        False builds the no-input constant-velocity filter (``kalman``).

    Notes
    -----
    Frame ``k >= 1`` is ``predict(dt_k)`` then ``update(pose_k or None,
    command_k, dt_k)`` with ``dt_k = t_k - t_{k-1}``; invalid frames get no
    measurement update. The first frame starts the filter on its pose.
    A constant path stays exactly constant with the no-input filter, and with
    the model only if the model predicts no motion for the commands given
    (a static nonlinearity with ``f(0) != 0`` drifts under zero commands).
    """

    def __init__(self, model: VehicleModel | None = None, config: FilterConfig | None = None,
                 use_model: bool = True) -> None:
        self.use_model = use_model
        self.model = model if use_model else None
        self.config = config if config is not None else FilterConfig()
        #: How the last :meth:`smooth` chose the jitter levels (``noise_report``).
        self.noise: dict[str, Any] = {}
        if use_model:
            self.needs_commands = True
            self.description = "Kalman filter with the MAV model and the pilot's commands (the paper; causal, no lag)"
        else:
            self.needs_commands = False
            self.description = "Kalman filter without input (constant velocity; causal, lags commanded motion)"

    def smooth(self, track: MotionTrack) -> FloatArray:
        n = track.n_frames
        if self.use_model and track.commands is None:
            raise ConfigError("kalman-control needs the pilot's commands (the track has none)")
        if self.use_model and self.model is None:
            raise ConfigError("kalman-control needs a vehicle model")
        cmds = track.commands if track.commands is not None else np.zeros((n, 4))
        dt = track.intervals()

        def run_pass(config: FilterConfig, record: bool) -> tuple[IntentionEstimator, FloatArray]:
            est = IntentionEstimator(config, track.width, float(dt[0]), self.model, record=record)
            return est, self._run(est, track, cmds, dt)

        # --noise auto and --model-noise auto: chosen on this track as stabilize chooses them on its first pass.
        tuning = tune_filter(self.config, track, self.model is not None, run_pass)
        self.noise = tuning.report()
        if tuning.first_pass is None:
            return run_pass(tuning.config, False)[1]
        if not tuning.changed:
            return tuning.first_pass
        return self._run(IntentionEstimator(tuning.config, track.width, float(dt[0]), self.model,
                                            model_noise_factor=tuning.model_noise_factor,
                                            model_jitter_factor=tuning.model_jitter_factor),
                         track, cmds, dt)

    def _run(self, est: IntentionEstimator, track: MotionTrack, cmds: FloatArray, dt: FloatArray) -> FloatArray:
        n = track.n_frames
        # Each interval's commands at the log samples' own times, as stabilize integrates them.
        series = None
        if self.model is not None and track.log_times_s is not None and track.log_commands is not None \
                and len(track.log_times_s):
            from stabcli.io.logs.series import ControlSeries

            series = ControlSeries(np.round(track.log_times_s * 1e6).astype(np.int64), track.log_commands, "track")
        t_us = np.round(track.time_s * 1e6).astype(np.int64)
        out = np.empty((n, 4))
        out[0] = est.start(Similarity.from_array(track.poses[0]), cmds[0].copy()).as_array()
        for k in range(1, n):
            est.predict(float(dt[k]), None if series is None else series.mean_between(int(t_us[k - 1]), int(t_us[k])))
            pose = Similarity.from_array(track.poses[k]) if track.valid[k] else None
            out[k] = est.update(pose, cmds[k].copy(), float(dt[k])).as_array()
        return out


def control_gate(
    commands: FloatArray,
    time_s: FloatArray,
    inputs: Iterable[str],
    on_threshold: float = 0.1,
    off_threshold: float = 0.05,
    hold_s: float = 0.5,
) -> BoolArray:
    """Hysteresis gate "a command is active" for one channel (reference [1]).

    The gate opens when ``max |q_i|`` over the channel's commands exceeds
    ``on_threshold`` and closes once it has stayed below ``off_threshold``
    for longer than ``hold_s`` (the vehicle keeps moving for about its time
    constant plus dead time after the stick is released). Between the two
    thresholds the gate keeps its state. Causal.

    Parameters
    ----------
    commands : array, shape (n, 4)
        Roll, pitch, yaw, altitude per frame, in [-1, 1].
    time_s : array, shape (n,)
        Frame times, s.
    inputs : iterable of str
        Command names driving the channel (e.g. ``("roll", "yaw")``); empty:
        the gate never opens.

    Returns
    -------
    array of bool, shape (n,)
    """
    cols = [COMMAND_NAMES.index(c) for c in inputs]
    n = commands.shape[0]
    gate = np.zeros(n, dtype=bool)
    if not cols:
        return gate
    q = np.max(np.abs(commands[:, cols]), axis=1)
    active = False
    last = -math.inf
    for k in range(n):
        if q[k] > on_threshold or (active and q[k] >= off_threshold):
            active = True
            last = float(time_s[k])
        elif active and float(time_s[k]) - last > hold_s:
            active = False
        gate[k] = active
    return gate


class ButterworthSmoother(SmootherBase):
    """``butterworth``: causal second-order Butterworth low-pass per parameter.

    The method of the paper's reference [1] (Aguilar & Angulo 2014, "Real-time
    video stabilization without phantom movements for micro aerial vehicles"):
    each accumulated parameter is low-passed (``scipy.signal.butter(2, ...)``
    + ``lfilter``), the filter state initialised with ``lfilter_zi`` scaled by
    the first sample so a constant path stays constant (no start transient).
    The cut-off is converted to the digital frequency with the track's mean
    frame rate (uniform sampling is assumed).

    With ``gate=True`` the control action acts as a logical gate with
    hysteresis (:func:`control_gate`): while a command driving a channel is
    active (paper Table 1: ``scale`` <- pitch, ``x`` <- roll, yaw, ``y`` <-
    altitude; the angle has no command and is always filtered), that
    channel's output *is* the measured path (no smoothing, so commanded motion
    is neither delayed nor removed: no phantom movements). When the gate
    closes the filter restarts in steady state at the current measured value,
    so the output is continuous there; when it opens the output jumps to the
    measured value (the correction drops to zero at once).

    Parameters
    ----------
    cutoff_hz : float
        Cut-off frequency, Hz (must be below half the frame rate).
    gate : bool
        Enable the control gate (needs commands).
    on_threshold, off_threshold, hold_s : float
        Gate hysteresis (see :func:`control_gate`).
    """

    causal = True
    latency_frames = 0

    def __init__(self, cutoff_hz: float = 1.0, gate: bool = False, on_threshold: float = 0.1,
                 off_threshold: float = 0.05, hold_s: float = 0.5) -> None:
        self.cutoff_hz = positive("cutoff_hz", cutoff_hz)
        self.gate = bool(gate)
        if not 0.0 <= off_threshold <= on_threshold:
            raise ConfigError("gate thresholds must satisfy 0 <= off_threshold <= on_threshold")
        self.on_threshold, self.off_threshold = float(on_threshold), float(off_threshold)
        self.hold_s = float(hold_s)
        self.needs_commands = self.gate
        # Group delay of a 2nd-order Butterworth at DC: sqrt(2) / (2 pi fc).
        delay = math.sqrt(2.0) / (2.0 * math.pi * self.cutoff_hz)
        self.description = (
            f"causal 2nd-order Butterworth low-pass at {self.cutoff_hz:g} Hz "
            f"(group delay ~{delay:.2f} s)" + (", control-gated with hysteresis (ref. [1])" if self.gate else "")
        )

    def _filter(self, x: FloatArray, b: FloatArray, a: FloatArray) -> FloatArray:
        zi = lfilter_zi(b, a) * x[0]
        y, _ = lfilter(b, a, x, zi=zi)
        return np.asarray(y, dtype=np.float64)

    def smooth(self, track: MotionTrack) -> FloatArray:
        n = track.n_frames
        fs = track.fps
        wn = self.cutoff_hz / (0.5 * fs)
        if not wn < 1.0:
            raise ConfigError(
                f"butterworth cut-off {self.cutoff_hz:g} Hz is not below half the frame rate ({fs:g} fps)")
        b, a = butter(2, wn)
        out = np.empty((n, 4))
        if self.gate and track.commands is None:
            raise ConfigError("butterworth with gate=True needs the pilot's commands (the track has none)")
        for j, ch in enumerate(CHANNEL_NAMES):
            x = track.poses[:, j]
            if not self.gate or track.commands is None:
                out[:, j] = self._filter(x, b, a)
                continue
            g = control_gate(track.commands, track.time_s, CHANNEL_INPUTS.get(ch, ()),
                             self.on_threshold, self.off_threshold, self.hold_s)
            y = x.copy()  # gated frames follow the measured path
            # Each ungated run restarts the filter in steady state at its first sample.
            edges = np.flatnonzero(np.diff(np.concatenate([[True], g, [True]]).astype(np.int8)))
            for start, stop in zip(edges[::2], edges[1::2]):
                y[start:stop] = self._filter(x[start:stop], b, a)
            out[:, j] = y
        return out



def centred_moving_average(x: FloatArray, half: int) -> FloatArray:
    """Centred box average of ``2 h_k + 1`` samples, ``h_k = min(half, k, n-1-k)``.

    The window shrinks symmetrically at the ends, so a constant stays
    constant and a linear ramp stays the same ramp everywhere (the first and
    last samples are passed unchanged).

    Parameters
    ----------
    x : array, shape (n,) or (n, m)
    half : int
        Half width, samples.

    Returns
    -------
    array, same shape as ``x``
    """
    arr = np.asarray(x, dtype=np.float64)
    n = arr.shape[0]
    if n == 0 or half <= 0:
        return arr.copy()
    d = arr - arr[0]  # exact for constants, better conditioned cumulative sums
    csum = np.concatenate([np.zeros((1, *d.shape[1:])), np.cumsum(d, axis=0)], axis=0)
    k = np.arange(n)
    h = np.minimum(np.minimum(k, n - 1 - k), half)
    count = (2 * h + 1).reshape((n,) + (1,) * (arr.ndim - 1))
    return np.asarray(arr[0] + (csum[k + h + 1] - csum[k - h]) / count, dtype=np.float64)


class MovingAverageSmoother(SmootherBase):
    """``moving-average``: centred window of ``window_s`` seconds (offline).

    Window ``2 h + 1`` frames with ``h = round(window_s * fps / 2)``, shrunk
    symmetrically near the ends (:func:`centred_moving_average`): no padding,
    a constant stays constant, a ramp stays a ramp. Latency ``h`` frames.
    """

    causal = False

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = positive("window_s", window_s)
        self.latency_frames = self.latency_at(NOMINAL_FPS)
        self.description = f"centred moving average over {self.window_s:g} s (offline, window shrinks at the ends)"

    def latency_at(self, fps: float) -> int:
        return round(self.window_s * fps / 2.0)

    def smooth(self, track: MotionTrack) -> FloatArray:
        return centred_moving_average(track.poses, self.latency_at(track.fps))


class GaussianSmoother(SmootherBase):
    """``gaussian``: ``scipy.ndimage.gaussian_filter1d`` of each parameter (offline).

    ``sigma = sigma_s * fps`` frames, ``mode='nearest'`` (the ends are padded
    with the first / last pose, so a ramp flattens within a few sigma of the
    ends), kernel truncated at ``truncate`` sigma: latency
    ``int(truncate * sigma + 0.5)`` frames.
    """

    causal = False

    def __init__(self, sigma_s: float = 0.5, truncate: float = 4.0) -> None:
        self.sigma_s = positive("sigma_s", sigma_s)
        self.truncate = positive("truncate", truncate)
        self.latency_frames = self.latency_at(NOMINAL_FPS)
        self.description = f"Gaussian smoothing, sigma {self.sigma_s:g} s (offline)"

    def latency_at(self, fps: float) -> int:
        return int(self.truncate * self.sigma_s * fps + 0.5)

    def smooth(self, track: MotionTrack) -> FloatArray:
        x = track.poses
        d = x - x[0]
        y = gaussian_filter1d(d, self.sigma_s * track.fps, axis=0, mode="nearest", truncate=self.truncate)
        return np.asarray(x[0] + y, dtype=np.float64)
