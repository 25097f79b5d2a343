"""The smoother interface: a measured path in, an intended path out.

Every method of the registry (:mod:`stabcli.smoothers.registry`) implements
:class:`Smoother`. It gets the measured motion of a whole video as a
:class:`~stabcli.types.MotionTrack` and returns the intended path ``N_k`` of the
same shape; the correction ``C_k = N_k^{-1} M_k`` and its bound are applied by
:mod:`stabcli.compensation.warping`, the same for every method.

``latency_frames`` is the *look-ahead*: the output at frame ``k`` depends on
inputs up to frame ``k + latency_frames`` (0 for causal methods; causal
filters still have a group delay, stated in their ``description``). Methods
whose window is given in seconds report it at :data:`~stabcli.types.NOMINAL_FPS`;
``latency_at(fps)`` gives it at another frame rate. Whole-clip methods report
:data:`WHOLE_SEQUENCE` (their output may depend on every frame of the clip).

Frames with ``valid`` False carry a substitute pose (the estimator's
prediction or the previous pose). The Kalman methods skip their measurement
update there (prediction only, as in the causal pipeline); every other method
smooths the substitute as if it were measured.
"""

from __future__ import annotations

import math
import sys
from typing import Protocol, runtime_checkable

from stabcli.errors import ConfigError
from stabcli.types import FloatArray, MotionTrack

#: ``latency_frames`` of methods whose output can depend on the whole clip.
WHOLE_SEQUENCE: int = sys.maxsize


@runtime_checkable
class Smoother(Protocol):
    """A motion-smoothing method: measured path in, intended path out.

    Attributes
    ----------
    name : str
        Registry name.
    causal : bool
        True if output ``k`` depends on frames ``0..k`` only.
    latency_frames : int
        Look-ahead in frames at :data:`~stabcli.types.NOMINAL_FPS` (:data:`WHOLE_SEQUENCE`
        for whole-clip methods).
    needs_commands : bool
        :meth:`smooth` raises :class:`~stabcli.errors.ConfigError` without
        ``track.commands``.
    needs_tracks : bool
        :meth:`smooth` raises without ``track.tracks``.
    description : str
        One line for reports.
    """

    name: str
    causal: bool
    latency_frames: int
    needs_commands: bool
    needs_tracks: bool
    description: str

    def latency_at(self, fps: float) -> int:
        """Look-ahead in frames at frame rate ``fps``."""
        ...

    def smooth(self, track: MotionTrack) -> FloatArray:
        """Intended path, shape (n, 4), same units as ``track.poses``."""
        ...


class SmootherBase:
    name: str = ""
    causal: bool = True
    latency_frames: int = 0
    needs_commands: bool = False
    needs_tracks: bool = False
    description: str = ""

    def latency_at(self, fps: float) -> int:
        return self.latency_frames

    def __repr__(self) -> str:
        return f"<smoother {self.name}: {self.description}>"


def positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be a positive number, got {value!r}")
    return v
