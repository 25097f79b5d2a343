"""A synthetic flight's flight-controller log, on the flight controller's own clock.

:func:`simulate_fc_log` turns a flight (:class:`~stabcli.synth.simulate.FlightTruth`
and the vehicle model it was flown with) into what a flight controller would
have logged (:class:`FcLog`): the pilot's sticks as RC values and the body
rotation rates of its gyro, sampled at ``gyro_rate_hz`` on its own clock;
:mod:`stabcli.synth.fclog_files` writes them as a ``blackbox_decode`` CSV and
as the CSV pair PX4's ``ulog2csv`` writes.

Timeline
--------
The flight controller's *log time* ``tau`` counts from the log's first sample
(``tau = i / gyro_rate_hz``). The video's time ``v`` counts from its first
frame. With ``d = drift_ms_per_min / 60000``::

    tau = -offset_s + (1 + d) v        v = (tau + offset_s) / (1 + d)

so ``offset_s`` is the ``--controls-offset`` that puts the log on the video's
clock at the video's start (video time = log time + offset_s there), and the
flight controller's clock runs fast by ``drift_ms_per_min`` (it advances
``1 + d`` s per video second). The log holds, in order:

1. **idle on the ground**, ``tau`` in ``[0, idle_s)``: sticks centred, throttle
   at idle (1000-1050, drawn per flight), the vehicle still, the gyro only
   bias and noise;
2. **hover before the video** (when ``-offset_s > idle_s``): take-off at
   ``tau = idle_s``, sticks centred, throttle at the hover point; the vehicle
   rests where the video will start, the camera shakes (the flight's jitter,
   a continuous function of time, taken before ``v = 0``);
3. **the flight of the video**, the commands of ``controls.csv`` zero-order
   held, and one more second after the last frame (the commands held), so
   the log covers the whole video when ``offset_s <= 0``.

The video never records the ground idle (it would have to show a still
vehicle, and the default flight's frames must not change), so the take-off
is at or before the video's start: ``idle_s <= -offset_s``. A positive
offset (the log starts after the video) is a log started in flight
(``idle_s`` must be 0): it covers the video from ``v = offset_s / (1 + d)`` on.

Sticks
------
A stabcli command ``c`` in ``[-1, 1]`` becomes ``rcCommand`` as Betaflight
logs it: roll ``round(500 c)`` (+ right), pitch ``round(500 c)`` (+ forward),
yaw ``-round(500 c)`` (Betaflight's yaw is + = stick left), throttle
``round(hover + k c)`` around the hover point with
``k = min(500, hover - 1000, 2000 - hover)`` RC units per unit command (the
altitude command's full range fits in 1000-2000 without clipping). The
``setpoint`` fields are the rates of a 670 deg/s full scale (stabcli's
:data:`~stabcli.io.logs.blackbox.FULL_SCALE_DEG_S`) with the same signs, and
throttle ``rcCommand[3] - 1000``.

Gyro
----
The camera's true pose is the flight's ``W(t) = N(t) J(t)``
(:mod:`stabcli.synth.simulate`: intended pose times jitter, an image-plane
similarity ``z = s e^{i angle}``, translation ``t = x + i y``, y down),
evaluated at every log sample (the intended pose on the simulation's fine
grid, the jitter exactly) and differentiated numerically at the samples.
The camera's rates, in the camera's FLU axes (x along the optical axis, y
left, z up), with ``f = focal_px`` and ``u = z^{-1} dt/dv`` the image's
velocity at the centre in the current frame's pixels:

* roll ``= d(angle)/dv`` (the picture's content turns counter-clockwise when
  the camera rolls right side down: + = right side down);
* pitch ``= +u_y / f`` (the content moves up when the camera pitches nose
  down; + = nose down);
* yaw ``= -u_x / f`` (the content moves left when the camera turns right;
  + = counter-clockwise seen from above, a left turn).

The camera is tilted up by ``uptilt_deg`` (``a``) about the flight
controller's y axis, so the flight controller's rates are
``roll_fc = cos a roll_cam - sin a yaw_cam``, ``pitch_fc = pitch_cam``,
``yaw_fc = sin a roll_cam + cos a yaw_cam`` (a left turn of the vehicle rolls
the uptilted camera right side down). The gyro's columns read those axes in
its ``gyro_orientation`` (a signed permutation; ``XYZ``: as they are).
``gyroADC`` adds a bias per axis (drawn
uniformly in ``+-gyro_bias_deg_s``) and white Gaussian noise of
``gyro_noise_deg_s`` per sample, in deg/s rounded to integers (one LSB per
deg/s); rates are per second of the video's (true) clock. PX4's
``sensor_combined.gyro_rad`` holds the same rates in rad/s, FRD axes
(``x, -y, -z`` of FLU), unrounded.

All draws (boot time, idle throttle, bias, noise) come from
``numpy.random.default_rng([seed, 0xFC10])``, so the flight's own streams,
files and frames are those of the seed with or without the log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from stabcli.errors import ConfigError
from stabcli.intention.vehicle import VehicleModel, hold_samples
from stabcli.motion.gyro_fusion import ORIENTATIONS, orientation_matrix, uptilt_matrix
from stabcli.synth.config import SynthConfig, random_streams
from stabcli.synth.simulate import FlightTruth, _fine_step, compose_poses, intended_pose, jitter_pose
from stabcli.types import FloatArray

FC_FORMATS: tuple[str, ...] = ("blackbox", "ulog", "both")
"""Values of ``stabcli synth --fc-log``: which files of the log to write."""

MAX_OFFSET_S = 60.0
MAX_IDLE_S = 60.0
MAX_DRIFT_MS_PER_MIN = 50.0
HOVER_RANGE = (1100.0, 1900.0)
GYRO_RATE_RANGE = (500.0, 8000.0)
MAX_NOISE_DEG_S = 20.0
MAX_BIAS_DEG_S = 10.0
UPTILT_RANGE = (-30.0, 70.0)
HFOV_RANGE = (30.0, 160.0)
IDLE_THROTTLE_RANGE = (1000, 1050)
#: Seconds logged after the video's last frame (the commands held).
TAIL_S = 1.0
#: Full scale of the ``setpoint`` fields, deg/s (as :data:`stabcli.io.logs.blackbox.FULL_SCALE_DEG_S`).
SETPOINT_FULL_SCALE_DEG_S = 670.0
RC_HALF_RANGE = 500
_STREAM_KEY = 0xFC10
_MIN_OVERLAP_S = 1.0

SIGN_CONVENTION = {
    "clock": "video_time = (log_time + offset_s) / (1 + drift_ms_per_min / 60000); log_time in s from the "
             "log's first sample (the CSV's first 'time (us)' or 'timestamp' is boot_time_us)",
    "gyro_frame": "gyroADC: FLU (x forward, y left, z up), deg/s; roll + right side down, pitch + nose down, "
                  "yaw + counter-clockwise seen from above. sensor_combined.gyro_rad: FRD = (x, -y, -z) of FLU, rad/s",
    "image_to_camera": "truth pose z = scale*exp(i*angle), t = x + i*y (y down), u = z^-1 dt/dt (px/s in the "
                       "current frame): roll_cam = d(angle)/dt, pitch_cam = +u_y/focal_px, "
                       "yaw_cam = -u_x/focal_px",
    "camera_to_fc": "camera tilted up by uptilt_deg (a) about the FC's y axis: roll_fc = cos(a) roll_cam - "
                    "sin(a) yaw_cam, pitch_fc = pitch_cam, yaw_fc = sin(a) roll_cam + cos(a) yaw_cam",
    "gyro_value": "gyroADC = round(deg(rate_fc) + bias + noise); rates per second of the video's clock",
    "rcCommand": "roll = round(500 c), pitch = round(500 c), yaw = -round(500 c) (+ = stick left), throttle = "
                 "round(hover_throttle + throttle_per_unit * altitude) in flight, idle_throttle on the ground",
    "setpoint": "roll/pitch = round(670 c), yaw = -round(670 c) deg/s, setpoint[3] = rcCommand[3] - 1000",
    "ulog_manual_control_setpoint": "roll, pitch, yaw = rcCommand/500 with yaw + = clockwise (stick right), "
                                    "throttle = (rcCommand[3] - 1500) / 500 in [-1, 1] (PX4 >= 1.14)",
}
"""How every value of the log follows from the flight (also in ``synth.json``'s ``fc_log``)."""


@dataclass(frozen=True)
class FcLogConfig:
    """Settings of a synthetic flight-controller log.

    Attributes
    ----------
    formats : tuple of str
        Files to write: ``"blackbox"`` (``fc_log.csv``), ``"ulog"`` (the
        ``ulog2csv`` pair).
    offset_s : float
        ``--controls-offset`` that puts the log on the video's clock at the
        video's start, s, in ``[-60, 60]`` (negative: the log starts first).
    idle_s : float
        Time on the ground at the log's start, s of log time, in ``[0, 60]``
        and at most ``-offset_s``.
    hover_throttle : float
        Throttle (RC units) at which the vehicle hovers, in ``[1100, 1900]``.
    drift_ms_per_min : float
        The flight controller's clock runs fast by this much, in ``[-50, 50]``.
    gyro_rate_hz : float
        Log (and gyro) sample rate, Hz, in ``[500, 8000]``.
    gyro_noise_deg_s : float
        Standard deviation of the gyro's white noise per sample, deg/s.
    gyro_bias_deg_s : float
        Largest gyro bias per axis, deg/s (each axis's drawn in ``+-`` this).
    uptilt_deg : float
        Camera tilted up relative to the flight controller, degrees, in ``[-30, 70]``.
    hfov_deg : float
        The camera's horizontal field of view, degrees (gives ``focal_px``).
    gyro_orientation : str
        Which flight-controller axis each gyro column reads (:func:`~stabcli.motion.gyro_fusion.orientation_matrix`:
        ``"XYZ"`` FLU; lower case negated): a sensor mounted turned or flipped.
    """

    formats: tuple[str, ...] = ("blackbox",)
    offset_s: float = -15.0
    idle_s: float = 10.0
    hover_throttle: float = 1350.0
    drift_ms_per_min: float = 0.0
    gyro_rate_hz: float = 1000.0
    gyro_noise_deg_s: float = 0.5
    gyro_bias_deg_s: float = 0.5
    uptilt_deg: float = 0.0
    hfov_deg: float = 90.0
    gyro_orientation: str = "XYZ"

    def __post_init__(self) -> None:
        if self.gyro_orientation not in ORIENTATIONS:
            raise ConfigError(f"synthetic FC log: gyro_orientation must name X, Y and Z once each (lower case: "
                              f"negated), got {self.gyro_orientation!r}")
        if not self.formats or any(f not in ("blackbox", "ulog") for f in self.formats):
            raise ConfigError(f"synthetic FC log: formats must be among blackbox, ulog, got {self.formats!r}")
        for name, low, high in (
            ("offset_s", -MAX_OFFSET_S, MAX_OFFSET_S), ("idle_s", 0.0, MAX_IDLE_S),
            ("hover_throttle", *HOVER_RANGE), ("drift_ms_per_min", -MAX_DRIFT_MS_PER_MIN, MAX_DRIFT_MS_PER_MIN),
            ("gyro_rate_hz", *GYRO_RATE_RANGE), ("gyro_noise_deg_s", 0.0, MAX_NOISE_DEG_S),
            ("gyro_bias_deg_s", 0.0, MAX_BIAS_DEG_S), ("uptilt_deg", *UPTILT_RANGE), ("hfov_deg", *HFOV_RANGE),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and low <= value <= high):
                raise ConfigError(f"synthetic FC log: {name} must be in [{low:g}, {high:g}], got {value!r}")
        if self.idle_s > max(0.0, -self.offset_s) + 1e-9:
            raise ConfigError(
                f"synthetic FC log: {self.idle_s:g} s idle on the ground would be inside the video (the log starts "
                f"{-self.offset_s:g} s before it); the video starts in flight: give an idle time <= "
                f"{max(0.0, -self.offset_s):g} s or an offset <= {-self.idle_s:g} s")

    @property
    def drift(self) -> float:
        """Relative clock rate error ``d``: log time advances ``1 + d`` s per video second."""
        return self.drift_ms_per_min / 60000.0

    def focal_px(self, width: int) -> float:
        """Focal length in pixels of a ``width``-pixel frame with this horizontal field of view."""
        return 0.5 * width / math.tan(math.radians(0.5 * self.hfov_deg))

    def throttle_per_unit(self) -> float:
        """RC units of throttle per unit of altitude command around the hover point."""
        return float(min(RC_HALF_RANGE, self.hover_throttle - 1000.0, 2000.0 - self.hover_throttle))


@dataclass(frozen=True)
class FcLog:
    """What the flight controller logged.

    Attributes
    ----------
    log_time_s : array, shape (n,)
        Log time of each sample, s from the first (``i / gyro_rate_hz``).
    video_time_s : array, shape (n,)
        The same instants on the video's clock.
    boot_time_us : int
        The flight controller's boot clock at the first sample.
    on_ground : array of bool, shape (n,)
        Idle on the ground (before take-off).
    rc : array of int64, shape (n, 4)
        ``rcCommand[0..3]``.
    setpoint : array of int64, shape (n, 4)
        ``setpoint[0..3]``.
    camera_rates : array, shape (n, 3)
        The camera's true rates (roll, pitch, yaw), FLU camera axes, rad/s.
    fc_rates : array, shape (n, 3)
        The flight controller's true rates (uptilt applied), FLU, rad/s, no bias or noise.
    gyro_rates : array, shape (n, 3)
        What the gyro measured: ``fc_rates`` in the gyro's orientation, plus bias and noise (per gyro
        column), rad/s.
    bias_deg_s : array, shape (3,)
    idle_throttle : int
    focal_px : float
    rate_hz : float
        Sample rate on the log's clock, Hz.
    """

    log_time_s: FloatArray
    video_time_s: FloatArray
    boot_time_us: int
    on_ground: np.ndarray[Any, np.dtype[np.bool_]]
    rc: np.ndarray[Any, np.dtype[np.int64]]
    setpoint: np.ndarray[Any, np.dtype[np.int64]]
    camera_rates: FloatArray
    fc_rates: FloatArray
    gyro_rates: FloatArray
    bias_deg_s: FloatArray
    idle_throttle: int
    focal_px: float
    rate_hz: float

    @property
    def time_us(self) -> np.ndarray[Any, np.dtype[np.int64]]:
        """The boot clock of each sample, us (the CSVs' ``time (us)`` / ``timestamp``)."""
        return self.boot_time_us + np.round(self.log_time_s * 1e6).astype(np.int64)


def check_fc_log(cfg: SynthConfig, fc: FcLogConfig) -> None:
    """Refuse a log that would not overlap the video by at least a second (a positive offset past the end)."""
    video_s = cfg.n_frames / float(cfg.frame_rate)
    start_v = fc.offset_s / (1.0 + fc.drift)
    if start_v > video_s - _MIN_OVERLAP_S:
        raise ConfigError(
            f"synthetic FC log: an offset of {fc.offset_s:g} s starts the log {start_v:.3g} s into a "
            f"{video_s:.3g} s video; it must start at least {_MIN_OVERLAP_S:g} s before the video ends")


def _camera_rates(cfg: SynthConfig, truth: FlightTruth, model: VehicleModel, v: FloatArray,
                  focal: float) -> FloatArray:
    """The camera's FLU rates (rad/s) at video times ``v`` (increasing), from ``W = N J``."""
    dt = _fine_step(cfg.control_rate_hz, float(cfg.frame_rate))
    n_world = intended_pose(truth.control_times_s, truth.controls, np.maximum(v, 0.0), cfg.width, model, dt_s=dt)
    _, rng_jitter, _, _ = random_streams(cfg.seed)
    world = compose_poses(n_world, jitter_pose(cfg, rng_jitter, v))
    angle = np.unwrap(world[:, 0])
    z = np.exp(world[:, 1] + 1j * angle)
    shift = world[:, 2] + 1j * world[:, 3]
    if v.shape[0] < 2:
        return np.zeros((v.shape[0], 3))
    u = np.gradient(shift, v) / z
    roll = np.gradient(angle, v)
    return np.stack([roll, u.imag / focal, -u.real / focal], axis=1).astype(np.float64)


def simulate_fc_log(cfg: SynthConfig, truth: FlightTruth, model: VehicleModel, fc: FcLogConfig) -> FcLog:
    """The flight controller's log of a flight (timeline, sticks and gyro: module docstring).

    Parameters
    ----------
    cfg : SynthConfig
    truth : FlightTruth
        The flight, from :func:`stabcli.synth.simulate.simulate_flight` with ``cfg`` and ``model``.
    model : VehicleModel
        The vehicle flown.
    fc : FcLogConfig

    Returns
    -------
    FcLog

    Raises
    ------
    ConfigError
        If the log would not overlap the video (:func:`check_fc_log`).
    """
    check_fc_log(cfg, fc)
    rng = np.random.default_rng([cfg.seed, _STREAM_KEY])
    boot_us = int(rng.integers(2_000_000, 30_000_000))
    idle_throttle = int(rng.integers(IDLE_THROTTLE_RANGE[0], IDLE_THROTTLE_RANGE[1] + 1))
    bias = rng.uniform(-fc.gyro_bias_deg_s, fc.gyro_bias_deg_s, 3)
    d = fc.drift
    video_end = cfg.n_frames / float(cfg.frame_rate) + TAIL_S
    log_end = -fc.offset_s + (1.0 + d) * video_end
    n = math.floor(log_end * fc.gyro_rate_hz + 1e-9) + 1
    tau = np.arange(n, dtype=np.float64) / fc.gyro_rate_hz
    v = (tau + fc.offset_s) / (1.0 + d)
    ground = tau < fc.idle_s - 1e-9
    focal = fc.focal_px(cfg.width)
    cam = np.zeros((n, 3))
    fly = ~ground
    cam[fly] = _camera_rates(cfg, truth, model, v[fly], focal)
    fc_rates = cam @ uptilt_matrix(fc.uptilt_deg).T
    noise = rng.standard_normal((n, 3)) * fc.gyro_noise_deg_s
    gyro = fc_rates @ orientation_matrix(fc.gyro_orientation).T + np.radians(bias[None, :] + noise)
    # Sticks: held commands in the video (and its tail), centred before it and on the ground.
    cmd = hold_samples(truth.control_times_s, truth.controls, np.maximum(v, 0.0), tolerance_s=1e-9)
    cmd[(v < 0.0) | ground] = 0.0
    rc = np.zeros((n, 4), dtype=np.int64)
    rc[:, 0] = np.round(RC_HALF_RANGE * cmd[:, 0])
    rc[:, 1] = np.round(RC_HALF_RANGE * cmd[:, 1])
    rc[:, 2] = -np.round(RC_HALF_RANGE * cmd[:, 2])
    rc[:, 3] = np.round(fc.hover_throttle + fc.throttle_per_unit() * cmd[:, 3])
    rc[ground, 3] = idle_throttle
    setpoint = np.zeros((n, 4), dtype=np.int64)
    setpoint[:, 0] = np.round(SETPOINT_FULL_SCALE_DEG_S * cmd[:, 0])
    setpoint[:, 1] = np.round(SETPOINT_FULL_SCALE_DEG_S * cmd[:, 1])
    setpoint[:, 2] = -np.round(SETPOINT_FULL_SCALE_DEG_S * cmd[:, 2])
    setpoint[:, 3] = rc[:, 3] - 1000
    return FcLog(log_time_s=tau, video_time_s=v, boot_time_us=boot_us, on_ground=ground, rc=rc, setpoint=setpoint,
                 camera_rates=cam, fc_rates=fc_rates, gyro_rates=gyro, bias_deg_s=bias, idle_throttle=idle_throttle,
                 focal_px=focal, rate_hz=fc.gyro_rate_hz)


def fc_log_json(fc: FcLogConfig, log: FcLog, files: dict[str, str]) -> dict[str, Any]:
    """The ``fc_log`` entry of ``synth.json``: the log's true clock, settings and sign conventions."""
    return {
        "files": files,
        "offset_s": fc.offset_s,
        "drift_ms_per_min": fc.drift_ms_per_min,
        "idle_s": fc.idle_s,
        "hover_throttle": fc.hover_throttle,
        "throttle_per_unit": fc.throttle_per_unit(),
        "idle_throttle": log.idle_throttle,
        "gyro_rate_hz": fc.gyro_rate_hz,
        "gyro_noise_deg_s": fc.gyro_noise_deg_s,
        "gyro_bias_deg_s": [float(b) for b in log.bias_deg_s],
        "gyro_bias_max_deg_s": fc.gyro_bias_deg_s,
        "uptilt_deg": fc.uptilt_deg,
        "gyro_orientation": fc.gyro_orientation,
        "hfov_deg": fc.hfov_deg,
        "focal_px": log.focal_px,
        "gyro_frame": "FLU",
        "ulog_gyro_frame": "FRD",
        "boot_time_us": log.boot_time_us,
        "samples": int(log.log_time_s.shape[0]),
        "duration_s": float(log.log_time_s[-1]),
        "takeoff_log_s": fc.idle_s,
        "video_start_log_s": -fc.offset_s,
        "tail_s": TAIL_S,
        "sign_convention": dict(SIGN_CONVENTION),
    }
