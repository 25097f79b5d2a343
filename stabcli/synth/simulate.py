"""The intended and true camera path of a synthetic flight, from its commands.

:func:`simulate_flight` turns a command history (:mod:`stabcli.synth.commands`,
or one given) into the ground truth of a flight (:class:`FlightTruth`):

* the **intended** pose (:func:`intended_pose`) is the vehicle model's response
  to the commands: per input the static nonlinearity at the command samples,
  zero-order held (:func:`stabcli.intention.vehicle.hold_samples`) on a fine
  time grid (about 1 ms, aligned to the command samples), the FOPDT of
  :meth:`stabcli.intention.vehicle.Fopdt.simulate_continued` to a velocity,
  integrated to a position (the angle only where the model drives it: an acro FPV vehicle);
* the **true** camera pose adds band-limited jitter (:func:`jitter_pose`: roll
  vibration, translational and scale shake) in the camera frame.

Both are expressed, like every pose in stabcli, as
:class:`~stabcli.geometry.Similarity` parameters mapping frame ``k`` to
frame 0 (see :mod:`stabcli.geometry`).

Frame/world conventions: the *world* is the intended camera at ``t = 0``;
``N(t)`` is the intended camera pose and ``J(t)`` the jitter, so the true
camera is ``W(t) = N(t) J(t)`` (jitter acts in the camera frame, about the
image centre). Poses relative to frame 0 are ``true_k = W_0^{-1} W_k`` and
``intended_k = W_0^{-1} N_k``; since ``N_0`` is the identity,
``intended_0 = J_0^{-1}`` and ``intended_k^{-1} true_k = J_k``.

The jitter is a continuous function of time drawn from its own random stream
(:func:`stabcli.synth.config.random_streams`), so the same seed gives the same
jitter whatever the commands are, and a flight at 10 fps samples the very same
camera shake as the flight at 30 fps.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.errors import ConfigError
from stabcli.intention.vehicle import Fopdt, VehicleModel, channel_unit, hold_samples
from stabcli.io.models import synthetic_vehicle
from stabcli.synth.commands import generate_commands
from stabcli.synth.config import SynthConfig, random_streams
from stabcli.types import COMMAND_NAMES, COMMANDED_CHANNELS, POSE_COLUMN, FloatArray

logger = logging.getLogger(__name__)

#: Nominal jitter at ``jitter = 1``: RMS of each component.
ROLL_RMS_DEG = 0.5
SHAKE_RMS_WIDTHS = 0.004  # per axis, in frame widths
SCALE_RMS_LOG = 0.003
#: Frequency bands of the jitter, Hz.
ROLL_BAND_HZ = (2.0, 8.0)
SHAKE_BAND_HZ = (1.5, 8.0)
#: Share of the roll variance carried by the few discrete vibration lines.
_ROLL_LINES = 3
_ROLL_LINE_SHARE = 0.6
_NOISE_COMPONENTS = 48
_CHUNK = 1 << 16  # fine-grid samples processed at once


@dataclass(frozen=True)
class FlightTruth:
    """Ground truth of a synthetic flight.

    Attributes
    ----------
    time_s : array, shape (n,)
        Time of frame ``k``, ``k / fps`` s.
    control_times_s : array, shape (m,)
        Times of the command samples, s from the first frame (start at 0).
    controls : array, shape (m, 4)
        Commands roll, pitch, yaw, altitude in ``[-1, 1]`` (zero-order hold).
    true : array, shape (n, 4)
        Camera pose of each frame relative to frame 0, as
        ``[angle_rad, log_scale, tx_px, ty_px]`` of the similarity about the
        image centre mapping frame-``k`` pixels to frame-0 pixels;
        ``true[0] == 0``.
    intended : array, shape (n, 4)
        The pose the pilot intended (vehicle response, no jitter) in the same
        frame-0 coordinates; ``intended[0]`` is the inverse of frame 0's
        jitter, not exactly 0.
    """

    time_s: FloatArray
    control_times_s: FloatArray
    controls: FloatArray
    true: FloatArray
    intended: FloatArray


# --------------------------------------------------------------------------- intended path


def _fine_step(control_rate_hz: float, fps: float) -> float:
    """Fine simulation step: about 1 ms, at most a tenth of a frame, and an
    integer fraction of the command interval (so command edges fall on it)."""
    per_control = max(
        math.ceil(1.0 / (control_rate_hz * 1e-3) - 1e-9),
        math.ceil(10.0 * fps / control_rate_hz - 1e-9),
        1,
    )
    return 1.0 / (control_rate_hz * per_control)


def _default_step(control_times_s: FloatArray, time_s: FloatArray) -> float:
    """:func:`_fine_step` for the median command interval and frame rate."""
    interval = float(np.median(np.diff(control_times_s))) if control_times_s.shape[0] > 1 else 0.02
    fps = 1.0 / float(np.median(np.diff(time_s))) if time_s.shape[0] > 1 else 30.0
    return _fine_step(1.0 / interval if interval > 0 else 50.0, fps)



def intended_pose(
    control_times_s: FloatArray,
    controls: FloatArray,
    time_s: FloatArray,
    width: int,
    model: VehicleModel,
    dt_s: float | None = None,
) -> FloatArray:
    """Vehicle-model response to a command history, sampled at frame times.

    On a fine grid ``t_j = j dt_s`` (``j >= 0``) each input of each commanded
    channel of the model (paper Table 1: ``scale`` <- pitch, ``x`` <- roll + yaw, ``y`` <-
    altitude; an acro FPV vehicle also drives the angle) gets its static part evaluated at the command samples and
    zero-order held (:func:`stabcli.intention.vehicle.hold_samples`: zero
    before the first sample; a grid time within ``1e-6 dt_s`` of a sample
    already reads it). Its FOPDT response from rest at ``t = 0``
    (:meth:`stabcli.intention.vehicle.Fopdt.simulate_continued`, so commands
    before ``t = 0`` count only through the value held at ``t = 0``) gives a
    velocity; the channel's velocity is the sum over its inputs, integrated
    (trapezoid) to a position and linearly interpolated at ``time_s``. The
    grid is processed in chunks of ``_CHUNK`` samples with the filter states
    carried over, so memory does not grow with the flight's length.

    Parameters
    ----------
    control_times_s : array, shape (m,)
        Increasing command sample times, s.
    controls : array, shape (m, 4)
        Roll, pitch, yaw, altitude.
    time_s : array, shape (n,)
        Increasing frame times, s, ``>= 0``.
    width : int
        Frame width, px (x and y velocities are in frame widths per second).
    model : VehicleModel
    dt_s : float, optional
        Fine step, s; default about 1 ms aligned to the median command interval.

    Returns
    -------
    array, shape (n, 4)
        ``[0, log_scale, tx_px, ty_px]`` of the intended camera relative to
        its pose at ``t = 0`` (angle 0 unless the model drives it).
    """
    ctimes = np.asarray(control_times_s, dtype=np.float64)
    ctrl = np.asarray(controls, dtype=np.float64)
    times = np.asarray(time_s, dtype=np.float64)
    out = np.zeros((times.shape[0], 4))
    if times.shape[0] == 0:
        return out
    dt = _default_step(ctimes, times) if dt_s is None else float(dt_s)
    n_grid = math.ceil(float(times[-1]) / dt - 1e-9) + 1
    # Per input: pose column, static output at the command samples (px or
    # log-scale per unit of the model's velocity), and the FOPDT.
    inputs: list[tuple[int, FloatArray, Fopdt]] = []
    for name in COMMANDED_CHANNELS:
        channel = model.channels.get(name)
        if channel is None:
            continue
        unit = channel_unit(name, width)
        for inp in channel.inputs:
            u_ctrl = np.asarray(inp.static(ctrl[:, COMMAND_NAMES.index(inp.command)]), dtype=np.float64)
            inputs.append((POSE_COLUMN[name], u_ctrl * unit, inp.dynamics))
    states: list[FloatArray | None] = [None] * len(inputs)  # None: at rest
    pos_prev = np.zeros(4)
    vel_prev = np.zeros(4)
    t_prev = 0.0
    done = 0  # frames already sampled
    for start in range(0, n_grid, _CHUNK):
        j = np.arange(start, min(start + _CHUNK, n_grid), dtype=np.float64)
        vel = np.zeros((j.shape[0], 4))
        for i, (col, u_ctrl, dynamics) in enumerate(inputs):
            u = hold_samples(ctimes, u_ctrl, j * dt, tolerance_s=1e-6 * dt)
            v, states[i] = dynamics.simulate_continued(u, dt, states[i])
            vel[:, col] += v
        # Trapezoid integration continuing from the previous chunk.
        if start == 0:
            t_chunk = j * dt
            inc = np.zeros_like(vel)
            inc[1:] = 0.5 * dt * (vel[1:] + vel[:-1])
            pos = np.cumsum(inc, axis=0)
        else:
            t_chunk = np.concatenate(([t_prev], j * dt))
            vel_ext = np.vstack([vel_prev[None, :], vel])
            inc = np.zeros_like(vel_ext)
            inc[1:] = 0.5 * dt * (vel_ext[1:] + vel_ext[:-1])
            pos = pos_prev[None, :] + np.cumsum(inc, axis=0)
        stop = int(np.searchsorted(times, t_chunk[-1], side="right"))
        if start + j.shape[0] >= n_grid:
            stop = times.shape[0]
        if stop > done:
            for col in (0, 1, 2, 3):
                out[done:stop, col] = np.interp(times[done:stop], t_chunk, pos[:, col])
            done = stop
        pos_prev = pos[-1].copy()
        vel_prev = vel[-1].copy()
        t_prev = float(t_chunk[-1])
    return out


# --------------------------------------------------------------------------- jitter


@dataclass(frozen=True)
class _Tones:
    """A sum of sinusoids ``sum a_i cos(2 pi f_i t + phi_i)``."""

    freqs_hz: FloatArray
    amps: FloatArray
    phases: FloatArray

    def __call__(self, t: FloatArray) -> FloatArray:
        out = np.zeros(t.shape[0])
        step = 8192
        for s in range(0, t.shape[0], step):
            arg = 2.0 * np.pi * np.outer(t[s : s + step], self.freqs_hz) + self.phases
            out[s : s + step] = np.cos(arg) @ self.amps
        return out


def _band_noise(rng: np.random.Generator, band: tuple[float, float], rms: float, n: int) -> _Tones:
    """Band-limited Gaussian-like noise: ``n`` tones at random frequencies in
    ``band`` with Rayleigh amplitudes, scaled to the exact theoretical RMS."""
    freqs = rng.uniform(band[0], band[1], n)
    amps = np.hypot(rng.standard_normal(n), rng.standard_normal(n))
    phases = rng.uniform(0.0, 2.0 * np.pi, n)
    amps *= rms * math.sqrt(2.0) / math.sqrt(float(np.sum(amps**2)))
    return _Tones(freqs, amps, phases)


def _vibration(rng: np.random.Generator, band: tuple[float, float], rms: float, lines: int,
               line_share: float) -> _Tones:
    """``lines`` narrow vibration lines carrying ``line_share`` of the variance,
    plus band-limited noise for the rest."""
    if lines == 0 or line_share <= 0.0:
        return _band_noise(rng, band, rms, _NOISE_COMPONENTS)
    freqs = rng.uniform(band[0], band[1], lines)
    weights = rng.uniform(0.5, 1.0, lines)
    phases = rng.uniform(0.0, 2.0 * np.pi, lines)
    amps = weights * rms * math.sqrt(2.0 * line_share) / math.sqrt(float(np.sum(weights**2)))
    noise = _band_noise(rng, band, rms * math.sqrt(1.0 - line_share), _NOISE_COMPONENTS)
    return _Tones(
        np.concatenate([freqs, noise.freqs_hz]),
        np.concatenate([amps, noise.amps]),
        np.concatenate([phases, noise.phases]),
    )


@dataclass(frozen=True)
class ShakeComponent:
    """One jitter component: its RMS (at ``jitter = 1``), band (Hz) and vibration lines."""

    rms: float
    band_hz: tuple[float, float]
    lines: int = 0
    line_share: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {"rms": self.rms, "band_hz": list(self.band_hz), "lines": self.lines, "line_share": self.line_share}


@dataclass(frozen=True)
class ShakeSpec:
    """The jitter spectrum of a flight: roll (degrees), scale (log), x and y (frame widths)."""

    roll_deg: ShakeComponent
    scale_log: ShakeComponent
    x_widths: ShakeComponent
    y_widths: ShakeComponent

    def to_json(self) -> dict[str, Any]:
        return {"angle_deg": self.roll_deg.to_json(), "log_scale": self.scale_log.to_json(),
                "x_widths": self.x_widths.to_json(), "y_widths": self.y_widths.to_json()}


#: Ranges of ``shake="random"``: each level is the nominal times a log-uniform factor in
#: RANDOM_LEVEL, each band's low edge uniform in RANDOM_LOW_HZ and its width in RANDOM_WIDTH_HZ,
#: 0..RANDOM_MAX_LINES vibration lines carrying a uniform share in RANDOM_LINE_SHARE.
RANDOM_LEVEL = (0.4, 2.5)
RANDOM_LOW_HZ = (1.0, 4.0)
RANDOM_WIDTH_HZ = (3.0, 10.0)
RANDOM_MAX_LINES = 4
RANDOM_LINE_SHARE = (0.2, 0.9)


def shake_spec(cfg: SynthConfig) -> ShakeSpec:
    """The flight's jitter spectrum: the nominal one, or one drawn from the seed (``shake="random"``;
    its own random stream, so the commands, the tones and everything else stay those of the seed)."""
    nominal = ShakeSpec(
        roll_deg=ShakeComponent(ROLL_RMS_DEG, ROLL_BAND_HZ, _ROLL_LINES, _ROLL_LINE_SHARE),
        scale_log=ShakeComponent(SCALE_RMS_LOG, SHAKE_BAND_HZ),
        x_widths=ShakeComponent(SHAKE_RMS_WIDTHS, SHAKE_BAND_HZ),
        y_widths=ShakeComponent(SHAKE_RMS_WIDTHS, SHAKE_BAND_HZ),
    )
    if cfg.shake == "nominal":
        return nominal
    rng = np.random.default_rng([cfg.seed, 0x5AC3])

    def draw(base: ShakeComponent) -> ShakeComponent:
        level = math.exp(rng.uniform(math.log(RANDOM_LEVEL[0]), math.log(RANDOM_LEVEL[1])))
        low = float(rng.uniform(*RANDOM_LOW_HZ))
        width = float(rng.uniform(*RANDOM_WIDTH_HZ))
        lines = int(rng.integers(0, RANDOM_MAX_LINES + 1))
        share = float(rng.uniform(*RANDOM_LINE_SHARE)) if lines else 0.0
        return ShakeComponent(base.rms * level, (low, low + width), lines, share)

    return ShakeSpec(draw(nominal.roll_deg), draw(nominal.scale_log), draw(nominal.x_widths),
                     draw(nominal.y_widths))


def jitter_pose(cfg: SynthConfig, rng: np.random.Generator, time_s: FloatArray) -> FloatArray:
    """Camera jitter ``J(t)`` at the given times.

    The spectrum is :func:`shake_spec`'s. Nominal: roll vibration (3 lines +
    noise in 2-8 Hz, RMS 0.5 deg), translational shake per axis (1.5-8 Hz, RMS
    0.4 % of the width), scale shake (1.5-8 Hz, RMS 0.3 % in log-scale), all
    times ``cfg.jitter``. The random draws do not depend on ``cfg.jitter``, so
    the multiplier scales one realisation.

    Parameters
    ----------
    cfg : SynthConfig
    rng : numpy.random.Generator
    time_s : array, shape (n,)

    Returns
    -------
    array, shape (n, 4)
        ``[angle_rad, log_scale, tx_px, ty_px]`` of the jitter similarity
        (about the image centre, in camera pixels).
    """
    spec = shake_spec(cfg)

    def tones(c: ShakeComponent, unit: float) -> _Tones:
        return _vibration(rng, c.band_hz, c.rms * unit, c.lines, c.line_share)

    roll = tones(spec.roll_deg, math.radians(1.0))
    scale = tones(spec.scale_log, 1.0)
    shake_x = tones(spec.x_widths, float(cfg.width))
    shake_y = tones(spec.y_widths, float(cfg.width))
    t = np.asarray(time_s, dtype=np.float64)
    out = np.stack([roll(t), scale(t), shake_x(t), shake_y(t)], axis=1) * cfg.jitter
    return np.asarray(out, dtype=np.float64)


# --------------------------------------------------------------------------- pose algebra


def _to_complex(p: FloatArray) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """Similarity parameters (n, 4) as ``(z, t)``: ``p -> z (p - c) + c + t``
    in complex pixel coordinates ``x + i y`` (y down)."""
    z = np.exp(p[:, 1] + 1j * p[:, 0])
    t = p[:, 2] + 1j * p[:, 3]
    return z, t


def _from_complex(z: NDArray[np.complex128], t: NDArray[np.complex128]) -> FloatArray:
    return np.stack([np.angle(z), np.log(np.abs(z)), t.real, t.imag], axis=1).astype(np.float64)


def compose_poses(first: FloatArray, second: FloatArray) -> FloatArray:
    """Parameters of ``first @ second`` (apply ``second`` then ``first``) for
    arrays of similarities about the same centre.

    Parameters
    ----------
    first, second : array, shape (n, 4) or (4,)
        ``[angle_rad, log_scale, tx_px, ty_px]``.

    Returns
    -------
    array, shape (n, 4)
    """
    z1, t1 = _to_complex(np.atleast_2d(np.asarray(first, dtype=np.float64)))
    z2, t2 = _to_complex(np.atleast_2d(np.asarray(second, dtype=np.float64)))
    return _from_complex(z1 * z2, z1 * t2 + t1)


def invert_poses(poses: FloatArray) -> FloatArray:
    """Parameters of the inverse similarities, shape (n, 4)."""
    z, t = _to_complex(np.atleast_2d(np.asarray(poses, dtype=np.float64)))
    return _from_complex(1.0 / z, -t / z)


# --------------------------------------------------------------------------- flight


def frame_times(cfg: SynthConfig) -> FloatArray:
    """Times of the frames, ``k / fps`` s, shape (n_frames,)."""
    rate = cfg.frame_rate
    return np.arange(cfg.n_frames, dtype=np.float64) * rate.denominator / rate.numerator


def simulate_flight(
    cfg: SynthConfig,
    model: VehicleModel | None = None,
    *,
    commands: tuple[FloatArray, FloatArray] | None = None,
) -> FlightTruth:
    """Commands, intended and true poses of a synthetic flight.

    Parameters
    ----------
    cfg : SynthConfig
    model : VehicleModel, optional
        Vehicle model; default :func:`stabcli.io.models.synthetic_vehicle`.
    commands : (times_s (m,), values (m, 4)), optional
        Use this command history instead of generating one (e.g. a single
        step for a test, or a real control log). Values are clipped to
        ``[-1, 1]``; times must be increasing.

    Returns
    -------
    FlightTruth
    """
    vehicle = synthetic_vehicle() if model is None else model
    rng_commands, rng_jitter, _, _ = random_streams(cfg.seed)
    if commands is None:
        ctimes, ctrl = generate_commands(cfg, rng_commands)
    else:
        ctimes = np.asarray(commands[0], dtype=np.float64).reshape(-1)
        ctrl = np.clip(np.asarray(commands[1], dtype=np.float64), -1.0, 1.0)
        if ctrl.shape != (ctimes.shape[0], 4) or ctimes.shape[0] == 0:
            raise ConfigError(
                f"synthetic flight: commands must be times (m,) and values (m, 4), got {ctimes.shape} and {ctrl.shape}"
            )
        if not (np.all(np.isfinite(ctimes)) and np.all(np.isfinite(ctrl)) and np.all(np.diff(ctimes) > 0)):
            raise ConfigError("synthetic flight: command times must be finite and increasing, values finite")
    times = frame_times(cfg)
    if commands is None:
        dt = _fine_step(cfg.control_rate_hz, float(cfg.frame_rate))
    else:
        dt = _default_step(ctimes, times)
    intended_world = intended_pose(ctimes, ctrl, times, cfg.width, vehicle, dt_s=dt)
    jitter = jitter_pose(cfg, rng_jitter, times)
    true_world = compose_poses(intended_world, jitter)
    to_frame0 = invert_poses(true_world[:1])  # W_0^{-1}
    true = compose_poses(np.repeat(to_frame0, times.shape[0], axis=0), true_world)
    true[0] = 0.0
    intended = compose_poses(np.repeat(to_frame0, times.shape[0], axis=0), intended_world)
    logger.debug(
        "simulated %d frames, %d command samples, fine step %.3g ms", times.shape[0], ctimes.shape[0], 1e3 * dt
    )
    return FlightTruth(time_s=times, control_times_s=ctimes, controls=ctrl, true=true, intended=intended)

