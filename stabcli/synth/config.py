"""Settings of a synthetic flight, and the random streams its seed gives.

:class:`SynthConfig` is what every step of :mod:`stabcli.synth` reads; it
lives in a module of its own so that the steps (commands, simulate, render)
and the writer of the files (:mod:`stabcli.synth.flight`) can all import it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Literal

import numpy as np

from stabcli.errors import ConfigError

CommandKind = Literal["pilot", "rich", "none"]
ShakeKind = Literal["nominal", "random"]
SHAKE_KINDS: tuple[str, ...] = ("nominal", "random")

_MAX_SECONDS = 3600.0
_MAX_RATE_HZ = 1000.0
_MAX_SIDE = 8192
_MAX_OBJECTS = 20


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
        Command profile (see :func:`stabcli.synth.commands.generate_commands`).
    control_rate_hz : float
        Sample rate of the commands, Hz.
    crf : int
        libx264 constant rate factor of ``flight.mp4`` (0-51).
    noise : float
        Standard deviation of per-pixel sensor noise, grey levels (0 = none).
    shake : {"nominal", "random"}
        ``nominal``: the fixed jitter spectrum and levels of
        :func:`stabcli.synth.simulate.shake_spec`; ``random``: levels, bands
        and vibration lines drawn per flight (from the seed), so that no
        filter default can match one constant (``jitter`` still multiplies them).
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
    shake: ShakeKind = "nominal"
    #: ``(start_s, seconds)``: frames in that stretch show a textureless sky (a faint gradient, no
    #: noise: the estimator's blank test), as when the camera turns to a clear sky or over water.
    textureless: tuple[float, float] | None = None
    #: A rolling shutter: the sensor reads its rows top to bottom over this share of the frame
    #: interval (0: a global shutter, every row at the frame's instant).
    readout: float = 0.0

    def __post_init__(self) -> None:
        if self.textureless is not None:
            _check_real("textureless start", self.textureless[0], 0.0, _MAX_SECONDS)
            _check_real("textureless seconds", self.textureless[1], 0.0, _MAX_SECONDS, low_open=True)
        _check_real("seconds", self.seconds, 0.0, _MAX_SECONDS, low_open=True)
        _check_real("fps", self.fps, 0.0, _MAX_RATE_HZ, low_open=True)
        _check_real("control_rate_hz", self.control_rate_hz, 0.0, _MAX_RATE_HZ, low_open=True)
        _check_real("jitter", self.jitter, 0.0, 50.0)
        _check_real("noise", self.noise, 0.0, 64.0)
        _check_real("readout", self.readout, 0.0, 1.0)
        for name, value in (("width", self.width), ("height", self.height)):
            _check_int(name, value, 32, _MAX_SIDE)
            if value % 2:
                raise ConfigError(
                    f"synthetic flight: {name} must be even (H.264 yuv420p needs even frame sizes), got {value}"
                )
        _check_int("seed", self.seed, 0, None)
        _check_int("moving_objects", self.moving_objects, 0, _MAX_OBJECTS)
        _check_int("crf", self.crf, 0, 51)
        if self.shake not in SHAKE_KINDS:
            raise ConfigError(f"synthetic flight: unknown shake {self.shake!r} (choose from {', '.join(SHAKE_KINDS)})")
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


def random_streams(seed: int) -> list[np.random.Generator]:
    """Independent generators of a flight: commands, jitter, moving objects, sensor noise.

    ``numpy.random.default_rng(seed)`` split with ``Generator.spawn``, so each
    stream's draws do not depend on how many the others make.
    """
    return np.random.default_rng(seed).spawn(4)
