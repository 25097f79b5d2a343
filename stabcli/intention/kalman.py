"""Motion intention: Kalman filters per motion channel (paper section 3.5).

This module holds the channels' state models, :class:`ChannelFilter` (one
channel's streaming filter), :func:`run_filter` (its whole-array reference)
and :class:`IntentionEstimator`, which runs all channels. The blend of the
commanded and no-input filters is in :mod:`stabcli.intention.fallback`, the
replay of a recorded filter with other noise levels in
:mod:`stabcli.intention.replay`, the horizon of a whole path in
:mod:`stabcli.intention.horizon`.

Channels and their states (all causal, one frame at a time):

* **Commanded channels** (``scale`` <- pitch, ``x`` <- roll and yaw, ``y`` <-
  altitude, Table 1) use :func:`control_model`: the state-space form of the
  MAV model ``x_k = A x_{k-1} + B u_{k-1}``, ``z_k = C x_k`` with

  - ``p``: intended pose from the commands (integral of the velocity),
  - ``b``: a slowly varying drift / unmodelled-motion state (random walk), so
    the intended path follows the slow drift of the measured path (estimation
    errors add up, the model does not know the wind) instead of showing it,
  - per command ``i``: its velocity ``v_i`` (the FOPDT output) and ``s_i``,
    the delayed input it took last (``u_{k-1-d}`` after step ``k``, needed
    once more as ``u_{k-2-d}`` by the fractional part of the dead time),

  measured as ``z = p + b``; the intended pose is ``p + b`` after the update.
  ``u = f(q)`` is the command ``q`` passed through the static nonlinearity.
  The rest of the dead time is not in the state: the delayed inputs are past
  commands, known exactly, so :class:`DelayedInputs` keeps the past inputs in
  a ring buffer and feeds ``u_{k-1-d}`` as the known input of step ``k``
  (exact for whole and fractional frame delays). The inputs from before the
  first frame are not known: they are taken as 0 with the variance of the
  initial state (:func:`step_noise`), as a delay line of ``d + 1`` such
  states would hold them. The filter equals that delay-line filter
  (``tests/test_kalman.py``) with ``2 + 2 m`` states whatever the dead
  time: a dead time of ``d`` frames costs a ring buffer of ``d + 1`` numbers
  per input, not ``d`` states.
* The **no-input filter** (:func:`free_model`) for the same channels is a
  constant-velocity model (what Kalman stabilizers without commands do); it is
  used when no commands are given and as the fallback.
* The **angle** has no command in Table 1, but the camera's roll does wander
  (banked turns, a hand): it runs the same constant-velocity no-input filter
  (:func:`free_model`, acceleration noise ``free_accel_angle_deg``), so a slow
  rotation is followed instead of saturating the rotation budget
  (``horizon="follow"``), or the level filter (:func:`level_model`,
  ``horizon="level"``). A model that drives the angle (acro FPV: the roll
  stick rotates the image; units rad/s) makes it a commanded channel like the
  others, its constant-velocity filter the fallback, unless ``horizon="level"``
  (then the horizon is held level and the model's angle part is not used).

Pure functions build the matrices and run a whole array (the reference the
streaming class is tested against); :class:`ChannelFilter` runs the same
equations frame by frame (:mod:`stabcli.intention.gaussian`: filterpy's
equations, tested against filterpy).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.config import FilterConfig
from stabcli.errors import ModelError
from stabcli.geometry import Similarity
from stabcli.intention.fallback import ModelFallback
from stabcli.intention.gaussian import LinearKalman
from stabcli.intention.lookahead import History
from stabcli.intention.state_space import (
    MAX_DELAY_FRAMES,
    REFERENCE_DT_S,
    DelayedInputs,
    InputDynamics,
    StateModel,
    control_model,
    free_model,
    initial_covariance,
    level_model,
    step_noise,
)
from stabcli.intention.vehicle import VehicleModel, channel_unit
from stabcli.types import CHANNEL_NAMES, COMMAND_NAMES

Array = NDArray[np.float64]


#: One call a :class:`ChannelFilter` was given: ``("start", z0)``, ``("predict", dt_s, u_prev)``,
#: ``("shift", delta)`` or ``("update", z)``.
Event = tuple[Any, ...]


class ChannelFilter:
    """Streaming Kalman filter of one channel (:class:`~stabcli.intention.gaussian.LinearKalman`).

    The matrices are rebuilt when the frame interval changes by more than
    0.5 % (variable frame rate), otherwise reused.

    Parameters
    ----------
    model_at : callable
        ``dt_s -> StateModel``.
    jitter : float
        The channel's jitter level (channel units): the initial variance (:func:`initial_variance`).
    nominal_dt_s : float
        The nominal frame interval, s.
    trace : list of Event, optional
        Where to append every :meth:`start`, :meth:`predict`, :meth:`shift` and
        :meth:`update` the filter is given (:mod:`stabcli.intention.replay` replays them).
    history : History, optional
        Where to keep every frame's filtered and predicted state
        (:mod:`stabcli.intention.lookahead` smooths them).
    """

    def __init__(self, model_at: Callable[[float], StateModel], jitter: float, nominal_dt_s: float,
                 trace: list[Event] | None = None, history: History | None = None) -> None:
        self._model_at = model_at
        self._trace = trace
        self._history = history
        self._jitter = jitter
        self._dt: float | None = None
        self._model = model_at(nominal_dt_s)
        n, m = self._model.F.shape[0], self._model.B.shape[1]
        if m != len(self._model.delays):
            raise ValueError("StateModel.delays must give the dead time of each input (column of B)")
        self.kf = LinearKalman(dim_x=n)
        self.n_inputs = len(self._model.delays)
        self._inputs = DelayedInputs(self._model.delays)
        #: Between a predict and its update.
        self._pending = False
        self._set_dt(nominal_dt_s)

    def _set_dt(self, dt_s: float) -> None:
        if self._dt is None or abs(dt_s - self._dt) > 0.005 * self._dt:
            model = self._model_at(dt_s)
            if model.delays != self._model.delays:
                raise ValueError("the dead time in frames must not change with the interval")
            self._dt = dt_s
            self._model = model
            self.kf.F, self.kf.H, self.kf.Q, self.kf.R = self._model.F, self._model.H, self._model.Q, self._model.R
            self.kf.B = self._model.B if self.n_inputs else None

    def start(self, z0: float) -> float:
        """Initialise on the first frame's measurement (no input before it)."""
        self.kf.x = np.zeros((self._model.F.shape[0], 1))
        self.kf.x[0, 0] = z0
        self.kf.P = initial_covariance(self._model, self._jitter)
        self._inputs = DelayedInputs(self._model.delays)
        self._pending = False
        if self._trace is not None:
            self._trace.append(("start", z0))
        if self._history is not None:
            self._history.start(self.kf.H)
            self._history.filtered(self.kf.x, self.kf.P)
        return self.value()

    def predict(self, dt_s: float, u_prev: Array) -> float:
        """Time update from the previous frame using its inputs ``u_{k-1}`` (one per input)."""
        self._set_dt(dt_s)
        if self.n_inputs:
            w, before_start = self._inputs.push(np.asarray(u_prev, dtype=np.float64))
            self.kf.predict(u=w.reshape(-1, 1), Q=step_noise(self._model, before_start, self._jitter))
        else:
            self.kf.predict()
        self._pending = True
        if self._trace is not None:
            self._trace.append(("predict", dt_s, u_prev))
        if self._history is not None:
            self._history.predicted(self.kf.F, self.kf.x, self.kf.P)
        return self.value()

    def update(self, z: float, extra_r: float = 0.0) -> float:
        """Measurement update; returns the innovation ``z - H x_prior`` (its predicted variance: :attr:`S`).

        ``extra_r``: this frame's own measurement variance on top of the
        model's ``R`` (the estimate's uncertainty, :attr:`~stabcli.types.MotionEstimate.variances`).
        """
        if extra_r > 0.0:
            base = self.kf.R
            self.kf.R = base + extra_r
            try:
                self.kf.update(z)
            finally:
                self.kf.R = base
        else:
            self.kf.update(z)
        self._pending = False
        if self._trace is not None:
            self._trace.append(("update", z) if extra_r <= 0.0 else ("update", z, extra_r))
        if self._history is not None:
            self._history.filtered(self.kf.x, self.kf.P)
        return self.kf.y

    @property
    def S(self) -> float:
        """The predicted variance of the last update's innovation, ``H P_prior H' + R``."""
        return float(self.kf.S)

    def value(self) -> float:
        return float((self.kf.H @ self.kf.x)[0, 0])

    def shift(self, delta: float) -> None:
        """Move the filtered position (the state's first element, which every model measures
        with weight 1) by ``delta``; velocities, inputs and covariance are kept.

        Between a :meth:`predict` and its :meth:`update` (the commanded motion turned into frame
        0's axes) the shift is a known input of the step: the look-ahead's history moves the
        prediction with it, so the smoother does not take it for news of the frame's measurement.
        After the update (the crop window's projection) it moves the filtered state only.
        """
        self.kf.x[0, 0] += delta
        if self._trace is not None:
            self._trace.append(("shift", delta))
        if self._history is not None:
            self._history.filtered(self.kf.x, self.kf.P, shift_prediction=delta if self._pending else 0.0)


class IntentionEstimator:
    """All four channels; per commanded channel the commanded filter blended with the no-input one.

    Per commanded channel both filters run on the same measurements, and its
    :class:`~stabcli.intention.fallback.ModelFallback` (:attr:`fallback`) sets
    how far the intended pose follows the commanded one (``w * model + (1 - w)
    * free``) from how well each filter predicts the measurements; the other
    channels run their no-input filter alone. The commanded motion is turned
    from the level axes it is in into those of the first frame
    (:meth:`_rotate_commanded_motion`). ``record``: every commanded filter
    keeps what it was given in :attr:`trace`, for
    :mod:`stabcli.intention.replay` to replay with other noise levels.
    """

    def __init__(
        self,
        config: FilterConfig,
        width: int,
        nominal_dt_s: float,
        model: VehicleModel | None,
        model_noise_factor: Mapping[str, float] | None = None,
        record: bool = False,
        model_jitter_factor: Mapping[str, float] | None = None,
        keep_history: bool = False,
    ) -> None:
        self.config = config
        self.width = width
        self.model = model
        c = config
        w = float(width)
        self._jitter = {
            "angle": math.radians(c.jitter_angle_deg), "scale": c.jitter_log_scale,
            "x": c.jitter_xy * w, "y": c.jitter_xy * w,
        }
        self._drift = {
            "angle": math.radians(c.drift_angle_deg), "scale": c.drift_log_scale,
            "x": c.drift_xy * w, "y": c.drift_xy * w,
        }
        self._accel = {"scale": c.free_accel_log_scale, "x": c.free_accel_xy * w, "y": c.free_accel_xy * w}
        self._accel_angle = math.radians(c.free_accel_angle_deg)
        if c.smoothness_s is not None:
            # --smoothness tau: the no-input filter's natural frequency 1 / tau, from its measurement
            # noise density r = jitter^2 / 30 (per s): accel = sqrt(r) / tau^2, drift = sqrt(r) / tau.
            tau = c.smoothness_s
            root_r = {ch: j / math.sqrt(1.0 / REFERENCE_DT_S) for ch, j in self._jitter.items()}
            self._accel = {ch: root_r[ch] / tau**2 for ch in ("scale", "x", "y")}
            self._accel_angle = root_r["angle"] / tau**2
            self._drift = {ch: root_r[ch] / tau for ch in self._drift}
        #: The configured model noise; ``model_noise_factor`` (per channel, from
        #: :func:`~stabcli.intention.noise.choose_model_noise`) multiplies it.
        self.configured_model_noise = {"angle": math.radians(c.model_angle_deg), "scale": c.model_log_scale,
                                       "x": c.model_xy * w, "y": c.model_xy * w}
        noise_factor = dict(model_noise_factor or {})
        self._model_noise = {ch: v * noise_factor.get(ch, 1.0)
                             for ch, v in self.configured_model_noise.items()}
        #: The configured jitter (measurement noise) per channel; the commanded filters' is
        #: ``model_jitter_factor`` times it.
        self.configured_jitter = dict(self._jitter)
        jitter_factor = dict(model_jitter_factor or {})
        self._model_jitter = {ch: v * jitter_factor.get(ch, 1.0) for ch, v in self._jitter.items()}
        #: ``record``: what each commanded filter was given, per channel (:class:`ChannelFilter`'s ``trace``).
        self.trace: dict[str, list[Event]] | None = {} if record else None
        #: ``keep_history``: each filter's states frame by frame, keyed ``("free", channel)`` and
        #: ``("model", channel)``, across restarts (:mod:`stabcli.intention.lookahead` smooths them).
        self.histories: dict[tuple[str, str], History] | None = {} if keep_history else None
        self.nominal_dt_s = nominal_dt_s
        self.reset()

    def _dynamics(self, channel: str, dt_s: float) -> list[InputDynamics]:
        assert self.model is not None
        unit = channel_unit(channel, self.width)
        out = []
        for inp in self.model.channels[channel].inputs:
            fo = inp.dynamics
            # Whole frames of delay at the nominal interval (the delay line's
            # length); the remainder at the actual interval (variable frame rate).
            d = fo.discretise(self.nominal_dt_s)[3]
            if d > MAX_DELAY_FRAMES:
                raise ModelError(
                    f"vehicle model: channels.{channel} input {inp.command}: td_s = {fo.td_s:g} s is {d} frames "
                    f"at {1.0 / self.nominal_dt_s:.6g} fps, more than {MAX_DELAY_FRAMES} (an implausible frame rate?)"
                )
            theta = min(max(0.0, fo.td_s - d * dt_s), dt_s * (1.0 - 1e-9))
            a, g0, g1, _ = fo.discretise(dt_s, theta)
            out.append(InputDynamics(a, g0 * unit, g1 * unit, d))
        return out

    def commanded_model(self, channel: str, dt_s: float, model_noise: float | None = None,
                        jitter: float | None = None) -> StateModel:
        """The commanded channel's state-space model at interval ``dt_s`` (``model_noise``,
        ``jitter``: instead of its own)."""
        j = self._model_jitter[channel] if jitter is None else jitter
        noise = self._model_noise[channel] if model_noise is None else model_noise
        return control_model(dt_s, self._dynamics(channel, dt_s), self._drift[channel], noise, j)

    def reset(self) -> None:
        """Start over (the next :meth:`start` defines the origin)."""
        self.filters_free: dict[str, ChannelFilter] = {}
        self.filters_model: dict[str, ChannelFilter] = {}
        self.inputs: dict[str, tuple[str, ...]] = {}
        dt0 = self.nominal_dt_s
        for ch in CHANNEL_NAMES:
            j = self._jitter[ch]
            # The angle has no command in Table 1, but the camera's roll does
            # wander (banked turns, a hand): constant velocity, so a slow
            # rotation is followed without lag instead of saturating the
            # rotation budget; or held level. A model that drives the angle
            # (acro FPV) replaces "follow"; "level" keeps the horizon level.
            if ch == "angle":
                if self.config.horizon == "level":
                    model_at = partial(level_model, drift=self._drift["angle"], jitter=j)
                    self.filters_free[ch] = ChannelFilter(model_at, j, dt0, history=self._history("free", ch))
                    continue
                model_at = partial(free_model, accel=self._accel_angle, jitter=j)
            else:
                model_at = partial(free_model, accel=self._accel[ch], jitter=j)
            self.filters_free[ch] = ChannelFilter(model_at, j, dt0, history=self._history("free", ch))
            if self.model is not None and ch in self.model.channels and self.model.channels[ch].inputs:
                self.inputs[ch] = tuple(i.command for i in self.model.channels[ch].inputs)
                trace = None if self.trace is None else self.trace.setdefault(ch, [])
                self.filters_model[ch] = ChannelFilter(partial(self.commanded_model, ch), j, dt0, trace=trace,
                                                       history=self._history("model", ch))
        # The axes the commanded motion is in (:meth:`_rotate_commanded_motion`): the level roll
        # (a slow random walk, as ``horizon="level"``), whatever the horizon shown.
        self.axes = ChannelFilter(partial(level_model, drift=self._drift["angle"], jitter=self._jitter["angle"]),
                                  self._jitter["angle"], dt0)
        # Not turned where the model drives the angle (acro FPV, see predict) or nothing is commanded.
        self._turns_motion = bool(self.filters_model) and "angle" not in self.filters_model
        #: Per commanded channel, the blend of its commanded and no-input filters.
        self.fallback = {ch: ModelFallback(self.config, self._jitter[ch], REFERENCE_DT_S / dt0)
                         for ch in self.filters_model}
        self._u_prev: NDArray[np.float64] | None = None
        self._k = 0

    def _history(self, kind: str, channel: str) -> History | None:
        return None if self.histories is None else self.histories.setdefault((kind, channel), History())

    def weights(self) -> dict[str, float]:
        """The commanded filter's weight in the intended pose, per commanded channel."""
        return {ch: fb.weight for ch, fb in self.fallback.items()}

    def _static_inputs(self, command: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
        assert self.model is not None
        out = {}
        for ch in self.inputs:
            vals = [
                float(inp.static(np.array(command[COMMAND_NAMES.index(inp.command)])))
                for inp in self.model.channels[ch].inputs
            ]
            out[ch] = np.array(vals)
        return out

    def start(self, pose: Similarity, command: NDArray[np.float64]) -> Similarity:
        """First frame: the measured pose is the origin."""
        z = _pose_values(pose)
        for ch, f in self.filters_free.items():
            f.start(z[ch])
        for ch, f in self.filters_model.items():
            f.start(z[ch])
        self.axes.start(z["angle"])
        self._u_prev = command.copy()
        self._k = 0
        return self._output()

    def restart(self, pose: Similarity, command: NDArray[np.float64]) -> Similarity:
        """Start over at ``pose`` (a scene cut), keeping the fallback weights."""
        fallback, k = self.fallback, self._k
        for h in (self.histories or {}).values():
            h.drop_pending()  # this frame starts a new segment instead of following the last one
        self.reset()
        for fb in fallback.values():
            fb.restart()
        self.fallback = fallback
        out = self.start(pose, command)
        self._k = k
        return out

    def predict(self, dt_s: float, command: NDArray[np.float64] | None = None) -> Similarity:
        """Time update to the current frame; returns the predicted intended pose.

        ``command``: the commands over the interval just ended (their time
        average from the log samples at their own times,
        :meth:`~stabcli.io.logs.series.ControlSeries.mean_between`); None: the
        command given at the previous frame, held over the interval.
        """
        assert self._u_prev is not None, "start() first"
        self._k += 1
        held = self._u_prev if command is None else command
        u = self._static_inputs(held) if self.model is not None else {}
        # The axes the model's motion is in, before this step (frame k-1's): the level roll. Not
        # where the model drives the angle (acro FPV: the roll stick turns the camera on purpose,
        # far from level; docs/decisions.md: IntentionEstimator._turns_motion), nor without
        # commanded channels (nothing to turn; the level filter is then not run).
        angle = self.axes.value() if self._turns_motion else 0.0
        if self._turns_motion:
            self.axes.predict(dt_s, np.zeros(0))
        for ch, f in self.filters_free.items():
            f.predict(dt_s, np.zeros(0))
        moved = {}
        for ch, f in self.filters_model.items():
            before = f.value()
            f.predict(dt_s, u[ch])
            moved[ch] = f.value() - before
        self._rotate_commanded_motion(angle, moved)
        return self._output()

    def _rotate_commanded_motion(self, angle: float, moved: dict[str, float]) -> None:
        """Turn this step's commanded translation into the axes of frame 0 (the path's coordinates).

        The model moves the camera along the level (intended) axes; the path is measured in the
        axes of the first frame, which that frame's roll jitter turns by ``angle`` (the level
        roll in frame 0's axes, :attr:`axes`: it converges to minus the first frame's jitter).
        Unturned, a commanded sideways motion leaks into the other axis by ``sin(angle)`` of it,
        which the filter then follows as model error (docs/decisions.md:
        IntentionEstimator._rotate_commanded_motion). Applied to the commanded filters' positions
        as a known shift (in their :attr:`trace`, so :mod:`stabcli.intention.replay` replays it).
        """
        if not angle or not ({"x", "y"} & moved.keys()):
            return
        dx, dy = moved.get("x", 0.0), moved.get("y", 0.0)
        c, s = math.cos(angle), math.sin(angle)
        for ch, delta in (("x", (c - 1.0) * dx - s * dy), ("y", s * dx + (c - 1.0) * dy)):
            if ch in self.filters_model and delta:
                self.filters_model[ch].shift(delta)

    def update(self, pose: Similarity | None, command: NDArray[np.float64], dt_s: float,
               variances: tuple[float, float, float, float] | None = None) -> Similarity:
        """Measurement update with the measured pose (None: no measurement).

        ``variances``: the pose's own measurement variances (``angle_rad, log_scale,
        tx_px, ty_px``, the estimate's), added to each channel's ``R`` for this frame:
        a frame measured from few or scattered points counts less.
        """
        if pose is not None:
            z = _pose_values(pose)
            extra: dict[str, float] = dict(zip(CHANNEL_NAMES, variances)) if variances is not None else {}
            if self._turns_motion:
                self.axes.update(z["angle"], extra.get("angle", 0.0))
            for ch, f in self.filters_free.items():
                e_free = f.update(z[ch], extra.get(ch, 0.0))
                if ch in self.filters_model:
                    fm = self.filters_model[ch]
                    e_model = fm.update(z[ch], extra.get(ch, 0.0))
                    self.fallback[ch].update(e_model, fm.S, e_free, f.S, abs(fm.value() - f.value()), dt_s, self._k)
        self._u_prev = command.copy()
        return self._output()

    def shift(self, delta: Similarity) -> Similarity:
        """Move every channel's no-input filter by ``delta``; returns the intended pose after it.

        The crop window's projection (:class:`~stabcli.stabilizer.CausalStabilizer`): where the
        correction reached its bound, the no-input filter continues from the pose that was
        shown instead of the one that could not be, so its lag never grows beyond the window.
        The commanded filters keep their state: their pose is the pilot's intention, which the
        crop window limits on screen but does not change (a good model's path is right even
        where the window cannot show it all). So does a level horizon (``horizon="level"``):
        moved, its random walk would stay where the roll took it instead of level.
        """
        d = _pose_values(delta)
        for ch, f in self.filters_free.items():
            if ch == "angle" and self.config.horizon == "level":
                continue  # a level horizon is an intention too: it stays level, the window limits the view
            if d[ch]:
                f.shift(d[ch])
        return self._output()

    def _output(self) -> Similarity:
        vals = {}
        for ch in CHANNEL_NAMES:
            free = self.filters_free[ch].value()
            if ch in self.filters_model:
                vals[ch] = self.fallback[ch].blend(self.filters_model[ch].value(), free)
            else:
                vals[ch] = free
        return Similarity(vals["angle"], vals["scale"], vals["x"], vals["y"])


def _pose_values(pose: Similarity) -> dict[str, float]:
    return {"angle": pose.angle_rad, "scale": pose.log_scale, "x": pose.tx_px, "y": pose.ty_px}
