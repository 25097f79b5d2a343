"""Synthetic MAV flights with ground truth, for tests and benchmarks.

A flight is built in three steps:

1. **Commands** (:func:`generate_commands`): roll, pitch, yaw and altitude in
   ``[-1, 1]`` sampled at ``control_rate_hz`` from ``t = 0`` (the first frame).
2. **Poses** (:func:`simulate_flight`): the *intended* pose is the vehicle
   model's response to the commands (static nonlinearity, then FOPDT to a
   velocity, integrated to a position) simulated on a fine time grid (about
   1 ms, aligned to the command samples), with no intentional roll. The *true*
   camera pose adds band-limited jitter (roll vibration, translational and
   scale shake) in the camera frame. Both are expressed, like every pose in
   stabcli, as :class:`~stabcli.motion.geometry.Similarity` parameters mapping frame
   ``k`` to frame 0 (see :mod:`stabcli.motion.geometry`).
3. **Frames** (:func:`render_frames`): a planar scene (the shipped photo,
   tiled without end by ``BORDER_WRAP``) seen through the true pose,
   optional moving textured patches, and Gaussian sensor noise.

:func:`write_synthetic_flight` writes ``flight.mp4``, ``controls.csv``,
``truth.csv`` and ``synth.json`` atomically into a folder.

Frame/world conventions used here: the *world* is the intended camera at
``t = 0``; ``N(t)`` is the intended camera pose and ``J(t)`` the jitter, so the
true camera is ``W(t) = N(t) J(t)`` (jitter acts in the camera frame, about
the image centre). Poses relative to frame 0 are ``true_k = W_0^{-1} W_k`` and
``intended_k = W_0^{-1} N_k``; since ``N_0`` is the identity,
``intended_0 = J_0^{-1}`` and ``intended_k^{-1} true_k = J_k``.

All randomness comes from ``numpy.random.default_rng(cfg.seed)``, split with
``Generator.spawn`` into independent streams (commands, jitter, moving
objects, sensor noise), so e.g. the same seed gives the same jitter whatever
the commands are, and the jitter is a continuous function of time: a flight at
10 fps samples the very same camera shake as the flight at 30 fps.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import secrets
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from importlib import resources
from pathlib import Path
from statistics import NormalDist
from typing import Any, Literal, TextIO

import av
import cv2
import numpy as np
from av.video.reformatter import Interpolation
from numpy.typing import NDArray

from stabcli.errors import ConfigError, InputError, OutputError
from stabcli.types import COMMAND_NAMES
from stabcli.motion.geometry import Similarity, image_centre, invert_similarity, similarity_matrix
from stabcli.intention.vehicle import VehicleModel, synthetic_vehicle

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Matrix = NDArray[np.float64]  # shape (3, 3)
CommandKind = Literal["pilot", "rich", "none"]

#: Column order of the command arrays and of ``controls.csv``.
CONTROLS_HEADER = "time,roll,pitch,yaw,altitude"
TRUTH_HEADER = (
    "frame,time_s,true_angle_deg,true_scale,true_x_px,true_y_px,"
    "intended_angle_deg,intended_scale,intended_x_px,intended_y_px"
)
SYNTH_FORMAT = "stabcli-synth"
SYNTH_VERSION = 1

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

#: Frame 0 shows a central crop of the scene this much narrower than the scene.
SCENE_MARGIN = 1.25
#: Moving objects: per-object area as a fraction of the frame, and the total cap.
OBJECT_AREA_RANGE = (0.08, 0.15)
OBJECT_TOTAL_AREA = 0.18

_MAX_SECONDS = 3600.0
_MAX_RATE_HZ = 1000.0
_MAX_SIDE = 8192
_MAX_OBJECTS = 20
_CHUNK = 1 << 16  # fine-grid samples processed at once


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a synthetic flight.

    Attributes
    ----------
    seconds : float
        Duration, s. The flight has ``floor(seconds * fps)`` frames.
    fps : float
        Frame rate, Hz. Non-integer rates are stored in the video as a
        fraction with denominator <= 1001 (29.97 -> 30000/1001, see
        :attr:`frame_rate`), and frame times use that exact rate.
    width, height : int
        Frame size, pixels; even (H.264 4:2:0) and at least 32.
    seed : int
        Seed of every random choice (commands, jitter, objects, noise).
    moving_objects : int
        Number of independently moving textured patches (0-20).
    jitter : float
        Multiplier on the nominal jitter amplitudes (0 = no jitter).
    commands : {"pilot", "rich", "none"}
        Command profile (see :func:`generate_commands`).
    control_rate_hz : float
        Sample rate of the commands, Hz.
    crf : int
        libx264 constant rate factor of ``flight.mp4`` (0-51).
    noise : float
        Standard deviation of per-pixel sensor noise, grey levels (0 = none).
    """

    seconds: float = 10.0
    fps: float = 30.0
    width: int = 640
    height: int = 360
    seed: int = 0
    moving_objects: int = 0
    jitter: float = 1.0
    commands: CommandKind = "pilot"
    control_rate_hz: float = 50.0
    crf: int = 18
    noise: float = 2.0

    def __post_init__(self) -> None:
        _check_real("seconds", self.seconds, 0.0, _MAX_SECONDS, low_open=True)
        _check_real("fps", self.fps, 0.0, _MAX_RATE_HZ, low_open=True)
        _check_real("control_rate_hz", self.control_rate_hz, 0.0, _MAX_RATE_HZ, low_open=True)
        _check_real("jitter", self.jitter, 0.0, 50.0)
        _check_real("noise", self.noise, 0.0, 64.0)
        for name, value in (("width", self.width), ("height", self.height)):
            _check_int(name, value, 32, _MAX_SIDE)
            if value % 2:
                raise ConfigError(
                    f"synthetic flight: {name} must be even (H.264 yuv420p needs even frame sizes), got {value}"
                )
        _check_int("seed", self.seed, 0, None)
        _check_int("moving_objects", self.moving_objects, 0, _MAX_OBJECTS)
        _check_int("crf", self.crf, 0, 51)
        if self.commands not in ("pilot", "rich", "none"):
            raise ConfigError(f"synthetic flight: commands must be 'pilot', 'rich' or 'none', got {self.commands!r}")
        if self.n_frames < 2:
            raise ConfigError(
                f"synthetic flight: {self.seconds} s at {self.fps} fps gives {self.n_frames} frame(s); need at least 2"
            )

    @property
    def frame_rate(self) -> Fraction:
        """The frame rate as stored in the video (denominator <= 1001).

        Integers stay integers; NTSC-style rates (``fps * 1.001`` within
        0.005 of an integer ``N``: 23.976, 29.97, 59.94 ...) become
        ``1000 N / 1001``; anything else is the nearest fraction with
        denominator <= 1001 (12.5 -> 25/2).
        """
        fps = float(self.fps)
        if fps == round(fps):
            return Fraction(round(fps))
        ntsc = round(fps * 1.001)
        if ntsc >= 1 and abs(fps * 1.001 - ntsc) < 0.005:
            return Fraction(1000 * ntsc, 1001)
        return Fraction(fps).limit_denominator(1001)

    @property
    def n_frames(self) -> int:
        """Number of frames, ``floor(seconds * fps)``."""
        return math.floor(self.seconds * float(self.frame_rate) + 1e-9)


def _check_real(name: str, value: object, low: float, high: float, low_open: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"synthetic flight: {name} must be a number, got {type(value).__name__}")
    v = float(value)
    ok = math.isfinite(v) and (v > low if low_open else v >= low) and v <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ConfigError(f"synthetic flight: {name} must be in {bracket}{low:g}, {high:g}], got {value!r}")


def _check_int(name: str, value: object, low: int, high: int | None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"synthetic flight: {name} must be an integer, got {type(value).__name__}")
    if value < low or (high is not None and value > high):
        limits = f"[{low}, {high}]" if high is not None else f">= {low}"
        raise ConfigError(f"synthetic flight: {name} must be {limits}, got {value}")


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


@dataclass(frozen=True)
class SynthOutputs:
    """Files written by :func:`write_synthetic_flight`.

    Attributes
    ----------
    video : Path
        ``flight.mp4`` (H.264, yuv420p).
    controls : Path
        ``controls.csv``.
    truth : Path
        ``truth.csv``.
    metadata : Path
        ``synth.json`` (config and vehicle model used).
    """

    video: Path
    controls: Path
    truth: Path
    metadata: Path


# --------------------------------------------------------------------------- randomness


def _streams(seed: int) -> list[np.random.Generator]:
    """Independent generators: commands, jitter, moving objects, sensor noise."""
    return np.random.default_rng(seed).spawn(4)


# --------------------------------------------------------------------------- commands


def generate_commands(cfg: SynthConfig, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Command history of a flight.

    Profiles (``cfg.commands``):

    * ``"pilot"``: teleoperation. Manoeuvres separated by idle gaps of
      0.3-2 s (the first starts after 0.3-1 s); each holds one command (70 %)
      or two overlapping ones (30 %), never more, at an amplitude of 0.2-0.9
      for 0.5-3 s, with raised-cosine edges of 0.05-0.15 s. Signs are drawn
      with a bias back towards the start, so the camera does not drift off.
    * ``"rich"``: identification excitation on all four commands at once:
      piecewise-constant levels held 0.15-3 s (log-uniform), 20 % zero, 15 %
      saturated at +-1, the rest uniform in magnitude 0.1-1, with sharp steps
      or (25 %) ramps of 0.05-0.5 s; signs biased back towards the start.
    * ``"none"``: all zero.

    Parameters
    ----------
    cfg : SynthConfig
    rng : numpy.random.Generator
        Source of the random choices.

    Returns
    -------
    times_s : array, shape (m,)
        ``j / control_rate_hz`` for ``j = 0 .. floor(seconds * rate)``.
    values : array, shape (m, 4)
        Roll, pitch, yaw, altitude in ``[-1, 1]``, rounded to 4 decimals
        (exactly what ``controls.csv`` holds).
    """
    m = math.floor(cfg.seconds * cfg.control_rate_hz + 1e-9) + 1
    times = np.arange(m, dtype=np.float64) / cfg.control_rate_hz
    values = np.zeros((m, 4))
    if cfg.commands == "pilot":
        _pilot_commands(times, cfg.seconds, rng, values)
    elif cfg.commands == "rich":
        _rich_commands(times, cfg.seconds, rng, values)
    rounded = np.asarray(np.round(np.clip(values, -1.0, 1.0), 4) + 0.0, dtype=np.float64)  # -0.0 -> 0.0
    return times, rounded


def _biased_sign(rng: np.random.Generator, proxy: float, spread: float) -> float:
    """Random sign, more likely opposite to ``proxy`` (mean reversion)."""
    p_negative = 0.5 + 0.4 * math.tanh(proxy / spread)
    return -1.0 if rng.random() < p_negative else 1.0


def _pilot_commands(times: FloatArray, end_s: float, rng: np.random.Generator, out: FloatArray) -> None:
    weights = np.array([0.35, 0.3, 0.2, 0.15])
    proxy = np.zeros(4)
    t = float(rng.uniform(0.3, 1.0))
    while t < end_s:
        n_channels = 1 if rng.random() < 0.7 else 2
        channels = rng.choice(4, size=n_channels, replace=False, p=weights)
        last_end = t
        for i, ch in enumerate(int(c) for c in channels):
            start = t if i == 0 else t + float(rng.uniform(0.0, 1.0))
            duration = float(rng.uniform(0.5, 3.0))
            amplitude = float(rng.uniform(0.2, 0.9)) * _biased_sign(rng, float(proxy[ch]), 1.5)
            ramp = min(float(rng.uniform(0.05, 0.15)), 0.5 * duration)
            proxy[ch] += amplitude * duration
            out[:, ch] += amplitude * _hold_envelope(times, start, start + duration, ramp)
            last_end = max(last_end, start + duration)
        t = last_end + float(rng.uniform(0.3, 2.0))


def _hold_envelope(times: FloatArray, start: float, end: float, ramp: float) -> FloatArray:
    """1 on ``[start + ramp, end - ramp]``, raised-cosine edges, 0 outside."""
    rise = np.clip((times - start) / ramp, 0.0, 1.0)
    fall = np.clip((end - times) / ramp, 0.0, 1.0)
    env = np.minimum(rise, fall)
    return np.asarray(0.5 - 0.5 * np.cos(np.pi * env), dtype=np.float64)


def _rich_commands(times: FloatArray, end_s: float, rng: np.random.Generator, out: FloatArray) -> None:
    for ch in range(4):
        proxy = 0.0
        level = 0.0
        t = float(rng.uniform(0.0, 0.5))
        while t < end_s:
            duration = math.exp(float(rng.uniform(math.log(0.15), math.log(3.0))))
            kind = rng.random()
            sign = _biased_sign(rng, proxy, 1.0)
            if kind < 0.2:
                new = 0.0
            elif kind < 0.35:
                new = sign
            else:
                new = sign * float(rng.uniform(0.1, 1.0))
            ramp = float(rng.uniform(0.05, 0.5)) if rng.random() < 0.25 else 0.0
            ramp = min(ramp, duration)
            sel = (times >= t) & (times < t + duration)
            if ramp > 0.0:
                frac = np.clip((times[sel] - t) / ramp, 0.0, 1.0)
                out[sel, ch] = level + (new - level) * frac
            else:
                out[sel, ch] = new
            proxy += new * duration
            level = new
            t += duration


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


def _linear_recurrence(a: float, w: FloatArray, v_prev: float) -> FloatArray:
    """``v[k] = a v[k-1] + w[k]`` with ``v[-1] = v_prev``, vectorised.

    Parameters
    ----------
    a : float
        Pole, ``0 <= a < 1``.
    w : array, shape (n,)
    v_prev : float

    Returns
    -------
    array, shape (n,)

    Notes
    -----
    Fast poles (``a < 1/e``) use the impulse response truncated where it falls
    below ``exp(-40)``. Slow poles split ``w`` into blocks of ``L`` samples with
    ``a**L ~ exp(-10)``: each block is solved from rest with a scaled cumulative
    sum (factors at most ``e**10``, so no precision is lost), and the block-end
    states, a recurrence with pole ``a**L``, by the same truncated response.
    """
    n = int(w.shape[0])
    if n == 0 or a <= 0.0:
        return np.array(w, dtype=np.float64)
    lam = -math.log(a)
    if lam >= 1.0:
        taps = math.ceil(40.0 / lam) + 1
        v = np.array(w, dtype=np.float64)
        for i in range(1, min(taps, n)):
            v[i:] += a**i * w[:-i]
        powers_next = np.exp(-lam * np.arange(1, n + 1, dtype=np.float64))  # a^(k+1)
        return np.asarray(v + v_prev * powers_next, dtype=np.float64)
    block = max(1, int(10.0 / lam))
    n_blocks = -(-n // block)
    padded = np.zeros(n_blocks * block)
    padded[:n] = w
    wb = padded.reshape(n_blocks, block)
    pw = np.exp(-lam * np.arange(block, dtype=np.float64))  # a^i, i < L
    local = pw * np.cumsum(wb / pw, axis=1)  # from rest within each block
    ends = local[:, -1]
    a_block = a**block
    states = np.array(ends)
    for i in range(1, min(6, n_blocks)):  # a_block^6 < e^-54: negligible
        states[i:] += a_block**i * ends[:-i]
    states += v_prev * np.exp(-lam * block * np.arange(1, n_blocks + 1, dtype=np.float64))
    before = np.concatenate(([v_prev], states[:-1]))  # state entering each block
    full = local + before[:, None] * (pw * a)[None, :]
    return np.asarray(full.reshape(-1)[:n], dtype=np.float64)


def intended_pose(
    control_times_s: FloatArray,
    controls: FloatArray,
    time_s: FloatArray,
    width: int,
    model: VehicleModel,
    dt_s: float | None = None,
) -> FloatArray:
    """Vehicle-model response to a command history, sampled at frame times.

    Commands are held (zero-order) from each sample to the next and are zero
    before the first. Per channel (paper Table 1: ``scale`` <- pitch, ``x`` <-
    roll + yaw, ``y`` <- altitude) the velocity is the sum over the channel's
    inputs of ``FOPDT(static(q))``, simulated from rest on a fine grid of step
    ``dt_s`` (exact zero-order-hold discretisation, the recursion of
    :meth:`stabcli.intention.vehicle.Fopdt.simulate`) and integrated (trapezoid) to a
    position, then linearly interpolated at ``time_s``.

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
        its pose at ``t = 0`` (no intentional roll).
    """
    ctimes = np.asarray(control_times_s, dtype=np.float64)
    ctrl = np.asarray(controls, dtype=np.float64)
    times = np.asarray(time_s, dtype=np.float64)
    out = np.zeros((times.shape[0], 4))
    if times.shape[0] == 0:
        return out
    dt = _default_step(ctimes, times) if dt_s is None else float(dt_s)
    n_grid = math.ceil(float(times[-1]) / dt - 1e-9) + 1
    # Per input: static part at the command samples and the FOPDT coefficients.
    chan_col = {"scale": 1, "x": 2, "y": 3}
    units = {"scale": 1.0, "x": float(width), "y": float(width)}
    inputs: list[tuple[int, FloatArray, float, float, float, int]] = []
    for name, channel in model.channels.items():
        if name not in chan_col:
            continue
        for inp in channel.inputs:
            u_ctrl = np.asarray(inp.static(ctrl[:, COMMAND_NAMES.index(inp.command)]), dtype=np.float64)
            a, g0, g1, d = inp.dynamics.discretise(dt)
            inputs.append((chan_col[name], u_ctrl * units[name], a, g0, g1, d))
    state = [0.0] * len(inputs)
    pos_prev = np.zeros(4)
    vel_prev = np.zeros(4)
    t_prev = 0.0
    done = 0  # frames already sampled
    for start in range(0, n_grid, _CHUNK):
        j = np.arange(start, min(start + _CHUNK, n_grid), dtype=np.float64)
        vel = np.zeros((j.shape[0], 4))
        for i, (col, u_ctrl, a, g0, g1, d) in enumerate(inputs):
            w = g0 * _held(ctimes, u_ctrl, (j - 1 - d) * dt, dt) + g1 * _held(ctimes, u_ctrl, (j - 2 - d) * dt, dt)
            if start == 0:
                w[0] = 0.0  # the recursion starts at rest: v[0] = 0
            v = _linear_recurrence(a, w, state[i])
            state[i] = float(v[-1])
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
            for col in (1, 2, 3):
                out[done:stop, col] = np.interp(times[done:stop], t_chunk, pos[:, col])
            done = stop
        pos_prev = pos[-1].copy()
        vel_prev = vel[-1].copy()
        t_prev = float(t_chunk[-1])
    return out


def _held(ctimes: FloatArray, values: FloatArray, t: FloatArray, dt: float) -> FloatArray:
    """Zero-order hold of ``values`` (sampled at ``ctimes``) at times ``t``;
    0 before the first sample and at negative times."""
    idx = np.searchsorted(ctimes, t + 1e-6 * dt, side="right") - 1
    held = np.where(idx >= 0, values[np.clip(idx, 0, None)], 0.0)
    return np.asarray(np.where(t > -0.5 * dt, held, 0.0), dtype=np.float64)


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


def _roll_vibration(rng: np.random.Generator, rms: float) -> _Tones:
    """A few vibration lines carrying ``_ROLL_LINE_SHARE`` of the variance,
    plus band-limited noise for the rest."""
    freqs = rng.uniform(ROLL_BAND_HZ[0], ROLL_BAND_HZ[1], _ROLL_LINES)
    weights = rng.uniform(0.5, 1.0, _ROLL_LINES)
    phases = rng.uniform(0.0, 2.0 * np.pi, _ROLL_LINES)
    amps = weights * rms * math.sqrt(2.0 * _ROLL_LINE_SHARE) / math.sqrt(float(np.sum(weights**2)))
    noise = _band_noise(rng, ROLL_BAND_HZ, rms * math.sqrt(1.0 - _ROLL_LINE_SHARE), _NOISE_COMPONENTS)
    return _Tones(
        np.concatenate([freqs, noise.freqs_hz]),
        np.concatenate([amps, noise.amps]),
        np.concatenate([phases, noise.phases]),
    )


def jitter_pose(cfg: SynthConfig, rng: np.random.Generator, time_s: FloatArray) -> FloatArray:
    """Camera jitter ``J(t)`` at the given times.

    Roll vibration (3 lines + noise in 2-8 Hz, RMS 0.5 deg), translational
    shake per axis (1.5-8 Hz, RMS 0.4 % of the width), scale shake (1.5-8 Hz,
    RMS 0.3 % in log-scale), all times ``cfg.jitter``. The random draws do not
    depend on ``cfg.jitter``, so the multiplier scales one realisation.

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
    roll = _roll_vibration(rng, math.radians(ROLL_RMS_DEG))
    scale = _band_noise(rng, SHAKE_BAND_HZ, SCALE_RMS_LOG, _NOISE_COMPONENTS)
    shake_x = _band_noise(rng, SHAKE_BAND_HZ, SHAKE_RMS_WIDTHS * cfg.width, _NOISE_COMPONENTS)
    shake_y = _band_noise(rng, SHAKE_BAND_HZ, SHAKE_RMS_WIDTHS * cfg.width, _NOISE_COMPONENTS)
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
        Vehicle model; default :func:`stabcli.intention.vehicle.synthetic_vehicle`.
    commands : (times_s (m,), values (m, 4)), optional
        Use this command history instead of generating one (e.g. a single
        step for a test, or a real control log). Values are clipped to
        ``[-1, 1]``; times must be increasing.

    Returns
    -------
    FlightTruth
    """
    vehicle = synthetic_vehicle() if model is None else model
    rng_commands, rng_jitter, _, _ = _streams(cfg.seed)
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


# --------------------------------------------------------------------------- rendering


def load_scene_photo() -> NDArray[np.uint8]:
    """The shipped scene photo ``stabcli/data/scene.jpg``, BGR, shape (480, 848, 3)."""
    data = resources.files("stabcli").joinpath("data/scene.jpg").read_bytes()
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("stabcli/data/scene.jpg cannot be decoded (broken installation)")
    return np.asarray(img, dtype=np.uint8)


def scene_for(cfg: SynthConfig) -> tuple[NDArray[np.uint8], Matrix]:
    """The scene image for ``cfg`` and the base placement of frame 0.

    The photo is resized so that frame 0 is a central crop of it, the photo
    being ``SCENE_MARGIN`` (1.25) times wider (or taller, whichever binds)
    than the frame.

    Returns
    -------
    scene : array, shape (Hs, Ws, 3), uint8
    base : array, shape (3, 3)
        Maps frame-0 pixels to scene pixels (a translation, centres aligned).
    """
    photo = load_scene_photo()
    ph, pw = photo.shape[:2]
    factor = SCENE_MARGIN * max(cfg.width / pw, cfg.height / ph)
    size = (max(2, round(pw * factor)), max(2, round(ph * factor)))
    interp = cv2.INTER_AREA if factor < 1.0 else cv2.INTER_CUBIC
    scene = np.asarray(cv2.resize(photo, size, interpolation=interp), dtype=np.uint8)
    sc = image_centre(size[0], size[1])
    oc = image_centre(cfg.width, cfg.height)
    base = np.eye(3)
    base[0, 2] = sc[0] - oc[0]
    base[1, 2] = sc[1] - oc[1]
    return scene, base


@dataclass(frozen=True)
class _MovingObject:
    patch: NDArray[np.uint8]
    position: Callable[[float], tuple[float, float]]  # centre in scene pixels at time t


def _triangle(u: float, length: float) -> float:
    """Bounce ``u`` into ``[0, length]``."""
    if length <= 0.0:
        return 0.0
    r = u % (2.0 * length)
    return length - abs(r - length)


def _make_objects(
    cfg: SynthConfig, truth: FlightTruth, scene: NDArray[np.uint8], rng: np.random.Generator
) -> list[_MovingObject]:
    """Moving patches: crops of the scene, turned over and framed in a
    saturated colour; even ones bounce on straight lines, odd ones circle.
    They move inside the box swept by the camera footprint."""
    n = cfg.moving_objects
    if n == 0:
        return []
    frame_area = float(cfg.width * cfg.height)
    areas = rng.uniform(OBJECT_AREA_RANGE[0], OBJECT_AREA_RANGE[1], n)
    if areas.sum() > OBJECT_TOTAL_AREA:
        areas *= OBJECT_TOTAL_AREA / areas.sum()
    # Footprint box of the flight in scene pixels.
    centres = np.array(image_centre(scene.shape[1], scene.shape[0])) + truth.true[:, 2:4]
    half = 0.5 * np.array([cfg.width, cfg.height])[None, :] * np.exp(truth.true[:, 1:2])
    box_lo = (centres - half).min(axis=0)
    box_hi = (centres + half).max(axis=0)
    objects: list[_MovingObject] = []
    for i in range(n):
        aspect = float(rng.uniform(0.7, 1.4))
        w = int(np.clip(round(math.sqrt(areas[i] * frame_area * aspect)), 4, cfg.width // 2))
        h = int(np.clip(round(math.sqrt(areas[i] * frame_area / aspect)), 4, cfg.height // 2))
        x0 = int(rng.integers(0, scene.shape[1] - w + 1))
        y0 = int(rng.integers(0, scene.shape[0] - h + 1))
        patch = np.ascontiguousarray(scene[y0 : y0 + h, x0 : x0 + w][::-1, ::-1])
        hue = int(rng.integers(0, 180))
        colour = cv2.cvtColor(np.array([[[hue, 255, 255]]], dtype=np.uint8), cv2.COLOR_HSV2BGR)[0, 0]
        border = max(1, round(0.08 * min(w, h)))
        patch[:border, :] = colour
        patch[-border:, :] = colour
        patch[:, :border] = colour
        patch[:, -border:] = colour
        lo = box_lo + 0.5 * np.array([w, h])
        hi = np.maximum(box_hi - 0.5 * np.array([w, h]), lo)
        start = lo + rng.uniform(0.0, 1.0, 2) * (hi - lo)
        if i % 2 == 0:
            speed = float(rng.uniform(0.1, 0.35)) * cfg.width
            heading = float(rng.uniform(0.0, 2.0 * np.pi))
            vel = speed * np.array([math.cos(heading), math.sin(heading)])
            objects.append(_MovingObject(patch, _bounce_path(lo, hi, start, vel)))
        else:
            radius = float(rng.uniform(0.05, 0.15)) * cfg.width
            omega = float(rng.choice([-1.0, 1.0])) * 2.0 * np.pi / float(rng.uniform(3.0, 8.0))
            phase = float(rng.uniform(0.0, 2.0 * np.pi))
            objects.append(_MovingObject(patch, _circle_path(start, radius, omega, phase)))
    return objects


def _bounce_path(
    lo: FloatArray, hi: FloatArray, start: FloatArray, vel: FloatArray
) -> Callable[[float], tuple[float, float]]:
    lo_x, lo_y = float(lo[0]), float(lo[1])
    len_x, len_y = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    s_x, s_y = float(start[0] - lo[0]), float(start[1] - lo[1])
    v_x, v_y = float(vel[0]), float(vel[1])

    def position(t: float) -> tuple[float, float]:
        return lo_x + _triangle(s_x + v_x * t, len_x), lo_y + _triangle(s_y + v_y * t, len_y)

    return position


def _circle_path(
    centre: FloatArray, radius: float, omega: float, phase: float
) -> Callable[[float], tuple[float, float]]:
    cx, cy = float(centre[0]), float(centre[1])

    def position(t: float) -> tuple[float, float]:
        return cx + radius * math.cos(omega * t + phase), cy + radius * math.sin(omega * t + phase)

    return position


def _paste(frame: NDArray[np.uint8], patch: NDArray[np.uint8], cx: float, cy: float) -> None:
    """Draw ``patch`` centred at ``(cx, cy)`` (nearest pixel), clipped."""
    h, w = patch.shape[:2]
    x0 = math.floor(cx - (w - 1) / 2.0 + 0.5)
    y0 = math.floor(cy - (h - 1) / 2.0 + 0.5)
    fx0, fy0 = max(x0, 0), max(y0, 0)
    fx1, fy1 = min(x0 + w, frame.shape[1]), min(y0 + h, frame.shape[0])
    if fx1 <= fx0 or fy1 <= fy0:
        return
    frame[fy0:fy1, fx0:fx1] = patch[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0]


def _noise_table(std: float) -> NDArray[np.float32]:
    """256 Gaussian quantiles (unit variance after normalisation) times
    ``std``: a random byte through this table is a Gaussian sample, truncated
    at +-2.9 std and quantised to 1/256 of probability (ample for 8-bit
    pixels, and several times faster than drawing normals)."""
    nd = NormalDist()
    q = np.array([nd.inv_cdf((i + 0.5) / 256.0) for i in range(256)])
    q /= math.sqrt(float(np.mean(q**2)))
    return np.asarray(q * std, dtype=np.float32).reshape(256, 1)


def render_frames(cfg: SynthConfig, truth: FlightTruth) -> Iterator[NDArray[np.uint8]]:
    """Render the frames of a flight, one at a time.

    Frame ``k`` shows the scene through ``base @ M_k`` (``M_k`` the similarity
    matrix of ``truth.true[k]`` about the frame centre, ``base`` the frame-0
    placement of :func:`scene_for`): one ``cv2.warpAffine`` with bilinear
    interpolation and ``BORDER_WRAP``, so the scene never ends and the picture
    always moves the way the camera does (a mirrored scene would reverse the
    apparent motion past its edge and corrupt the ground truth). Moving
    objects are drawn at ``(base M_k)^{-1}`` of their scene positions, then
    Gaussian noise of ``cfg.noise`` grey levels is added per pixel and
    channel. Memory use does not depend on the flight length.

    Parameters
    ----------
    cfg : SynthConfig
    truth : FlightTruth
        From :func:`simulate_flight` with the same ``cfg``.

    Yields
    ------
    array, shape (height, width, 3), uint8
        BGR frames.
    """
    n = cfg.n_frames
    if truth.true.shape != (n, 4) or truth.time_s.shape != (n,):
        raise ConfigError(
            f"synthetic flight: truth has {truth.true.shape[0]} frames but the config gives {n}; "
            "render with the config the truth was simulated from"
        )
    _, _, rng_objects, rng_noise = _streams(cfg.seed)
    scene, base = scene_for(cfg)
    objects = _make_objects(cfg, truth, scene, rng_objects)
    table = _noise_table(cfg.noise) if cfg.noise > 0 else None
    centre = image_centre(cfg.width, cfg.height)
    size = (cfg.width, cfg.height)
    n_bytes = cfg.width * cfg.height * 3
    for k in range(n):
        pose = base @ similarity_matrix(Similarity.from_array(truth.true[k]), centre)
        frame = np.asarray(
            cv2.warpAffine(
                scene,
                pose[:2],
                size,
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_WRAP,
            ),
            dtype=np.uint8,
        )
        if objects:
            to_frame = invert_similarity(pose)
            t = float(truth.time_s[k])
            for obj in objects:
                sx, sy = obj.position(t)
                fx = to_frame[0, 0] * sx + to_frame[0, 1] * sy + to_frame[0, 2]
                fy = to_frame[1, 0] * sx + to_frame[1, 1] * sy + to_frame[1, 2]
                _paste(frame, obj.patch, float(fx), float(fy))
        if table is not None:
            raw = np.frombuffer(rng_noise.bytes(n_bytes), dtype=np.uint8).reshape(cfg.height, cfg.width, 3)
            noise = cv2.LUT(raw, table)
            frame = np.asarray(cv2.add(frame, noise, dtype=cv2.CV_8U), dtype=np.uint8)
        yield frame


# --------------------------------------------------------------------------- files


def _fmt(value: float, decimals: int) -> str:
    s = f"{value:.{decimals}f}"
    if s.startswith("-") and not s.strip("-0."):
        s = s[1:]
    return s


def _temp_path(outdir: Path, name: str) -> Path:
    return outdir / f".{name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


def _open_text(path: Path) -> TextIO:
    return open(path, "x", encoding="utf-8", newline="\n")


def _write_controls(path: Path, truth: FlightTruth) -> None:
    with _open_text(path) as fh:
        fh.write(CONTROLS_HEADER + "\n")
        for t, row in zip(truth.control_times_s, truth.controls):
            fh.write(_fmt(float(t), 6) + "," + ",".join(_fmt(float(v), 4) for v in row) + "\n")


def _write_truth(path: Path, truth: FlightTruth) -> None:
    with _open_text(path) as fh:
        fh.write(TRUTH_HEADER + "\n")
        for k in range(truth.time_s.shape[0]):
            cells = [str(k), _fmt(float(truth.time_s[k]), 6)]
            for pose in (truth.true[k], truth.intended[k]):
                cells += [
                    _fmt(math.degrees(float(pose[0])), 6),
                    _fmt(math.exp(float(pose[1])), 8),
                    _fmt(float(pose[2]), 4),
                    _fmt(float(pose[3]), 4),
                ]
            fh.write(",".join(cells) + "\n")


def _write_metadata(path: Path, cfg: SynthConfig, model: VehicleModel) -> None:
    doc: dict[str, Any] = {
        "format": SYNTH_FORMAT,
        "version": SYNTH_VERSION,
        "config": dataclasses.asdict(cfg),
        "frames": cfg.n_frames,
        "frame_rate": str(cfg.frame_rate),
        "files": {"video": "flight.mp4", "controls": "controls.csv", "truth": "truth.csv"},
        "jitter_rms": {
            "angle_deg": ROLL_RMS_DEG * cfg.jitter,
            "x_px": SHAKE_RMS_WIDTHS * cfg.width * cfg.jitter,
            "y_px": SHAKE_RMS_WIDTHS * cfg.width * cfg.jitter,
            "log_scale": SCALE_RMS_LOG * cfg.jitter,
        },
        "scene": {"image": "stabcli/data/scene.jpg", "margin": SCENE_MARGIN},
        "model": model.to_json(),
    }
    with _open_text(path) as fh:
        fh.write(json.dumps(doc, indent=2) + "\n")


#: swscale flags for BGR -> yuv420p: the default (inexact rounding) darkens
#: by about 1.5 grey levels and tints; accurate rounding is unbiased.
_ACCURATE_SWS = int(Interpolation.BILINEAR | Interpolation.ACCURATE_RND)


def _write_video(path: Path, cfg: SynthConfig, frames: Iterator[NDArray[np.uint8]]) -> None:
    """Encode ``frames`` (BGR, (height, width, 3) uint8) as H.264 into ``path``."""
    rate = cfg.frame_rate
    time_base = Fraction(rate.denominator, rate.numerator)
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=rate, options={"crf": str(cfg.crf), "preset": "veryfast"})
        stream.width = cfg.width
        stream.height = cfg.height
        stream.pix_fmt = "yuv420p"
        stream.codec_context.time_base = time_base
        # BT.601 limited range, what the conversion below produces.
        stream.codec_context.color_range = 1  # MPEG (limited)
        stream.codec_context.colorspace = 6  # SMPTE 170M (BT.601)
        stream.codec_context.color_primaries = 6
        stream.codec_context.color_trc = 6
        for k, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(img, format="bgr24").reformat(
                format="yuv420p", interpolation=_ACCURATE_SWS
            )
            frame.pts = k
            frame.time_base = time_base
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def write_synthetic_flight(outdir: Path, cfg: SynthConfig, model: VehicleModel | None = None) -> SynthOutputs:
    """Simulate, render and write a synthetic flight into ``outdir``.

    Writes ``flight.mp4`` (H.264 libx264, yuv420p, ``crf = cfg.crf``, preset
    veryfast, frame ``k`` at pts ``k`` in time base ``1 / fps``),
    ``controls.csv`` (``time,roll,pitch,yaw,altitude``; s from the first
    frame with 6 decimals, commands with 4), ``truth.csv`` (see
    :data:`TRUTH_HEADER`; angles in degrees, scale ``exp(log_scale)``, x/y the
    centre displacement in px) and ``synth.json`` (config and vehicle model).
    Each file is written under a temporary name (``.NAME.*.tmp``) and renamed
    when all four are complete; on any error the temporaries are removed.

    Parameters
    ----------
    outdir : Path
        Folder, created if missing. Existing files of the same names are replaced.
    cfg : SynthConfig
    model : VehicleModel, optional
        Default :func:`stabcli.intention.vehicle.synthetic_vehicle`.

    Returns
    -------
    SynthOutputs

    Raises
    ------
    OutputError
        If the folder or a file cannot be written.
    """
    vehicle = synthetic_vehicle() if model is None else model
    truth = simulate_flight(cfg, vehicle)
    outputs = SynthOutputs(
        video=outdir / "flight.mp4",
        controls=outdir / "controls.csv",
        truth=outdir / "truth.csv",
        metadata=outdir / "synth.json",
    )
    temps: list[tuple[Path, Path]] = []
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        steps: list[tuple[Path, Callable[[Path], None]]] = [
            (outputs.video, lambda p: _write_video(p, cfg, render_frames(cfg, truth))),
            (outputs.controls, lambda p: _write_controls(p, truth)),
            (outputs.truth, lambda p: _write_truth(p, truth)),
            (outputs.metadata, lambda p: _write_metadata(p, cfg, vehicle)),
        ]
        for final, write in steps:
            tmp = _temp_path(outdir, final.name)
            temps.append((tmp, final))
            write(tmp)
        for tmp, final in temps:
            os.replace(tmp, final)
        temps.clear()
    except (OSError, av.FFmpegError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise OutputError(f"{outdir}: cannot write the synthetic flight ({reason})") from exc
    finally:
        for tmp, _ in temps:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                logger.warning("could not remove temporary file %s", tmp)
    logger.info("wrote synthetic flight (%d frames) to %s", cfg.n_frames, outdir)
    return outputs
