"""The record of a run's decisions, and what the encoding loop steps through.

:class:`RunDecisions` holds every automatic decision of one run, each a
:class:`Decided` (its value, why, and what the summary reports of it); the
plan's steps (:mod:`stabcli.analysis.plan`) fill it in. A :class:`FrameStepper`
is what the encoding loop steps through: the causal stabilizer of a one-pass
run, or the :class:`Replay` of a first pass's outputs.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from stabcli.compensation.crop import Corrections
from stabcli.compensation.warping import Bounds, output_matrix
from stabcli.errors import InputError
from stabcli.geometry import Similarity
from stabcli.intention.vehicle import VehicleModel
from stabcli.stabilizer import StepOutput
from stabcli.types import FloatArray, FrameResult

if TYPE_CHECKING:
    from stabcli.intention.auto import AutoModel

T = TypeVar("T")

#: How the summary names the model of ``--model auto``.
AUTO_SOURCE = "auto (identified from this flight)"
AUTO_NONE_SOURCE = "auto: no channel's fit validated on this flight (no-input filter)"
NO_MODEL_SOURCE = "none (no-input filter)"


@dataclass(frozen=True)
class Decided(Generic[T]):
    """One decision: its value, why, and what the summary reports of it.

    Attributes
    ----------
    value
        What was decided.
    reason : str
        Why, in a sentence (``"set"``, ``"auto in one pass: the roll is followed"``, ...).
    details : mapping
        The evidence, JSON-ready, as the summary reports it.
    """

    value: T
    reason: str
    details: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RunDecisions:
    """Every automatic decision of one run, each with its reason.

    Attributes
    ----------
    offset : Decided[float] or None
        Seconds added to the log's times (None: no log).
    model : Decided[VehicleModel or None]
        The model the filter runs (None: the no-input filter); the reason is the summary's ``model.source``.
    auto : AutoModel or None
        ``--model auto``'s outcome per channel.
    noise : Decided[dict]
        The summary's ``noise`` (jitter levels, and the model noise when chosen).
    horizon : Decided[str]
        ``level``, ``follow`` or ``method's own``.
    shake : Decided[dict]
        Per channel, the factor on its correction (1: all of it); its details are the summary's ``shake``.
    rolling_shutter : Decided[float]
        The rolling shutter's readout the analysis pass found (0: none told apart, or no pass) and
        whether the angles were corrected by it (:mod:`stabcli.motion.rolling_shutter`).
    gyro : Decided[dict]
        ``--gyro``: the summary's ``gyro`` (``used`` None: no gyro given).
    bounds : Decided[Bounds]
        The correction bounds (the budget, or those fitted to the video).
    zoom : Decided[float]
        The fixed crop zoom (1 without ``--border crop``).
    analysis_scale : float
        Scale of the frames the features are computed on.
    warnings : tuple of str
        What a step wants the user to hear (the run adds its own).
    """

    offset: Decided[float] | None = None
    model: Decided[VehicleModel | None] = Decided(None, NO_MODEL_SOURCE)
    auto: AutoModel | None = None
    noise: Decided[dict[str, Any]] = Decided({}, "not chosen yet")
    horizon: Decided[str] = Decided("follow", "not chosen yet")
    shake: Decided[dict[str, float]] = Decided({}, "not chosen yet")
    rolling_shutter: Decided[float] = Decided(0.0, "not measured: one pass (no analysis pass to measure it on)")
    gyro: Decided[dict[str, Any]] = Decided({"used": None}, "off")
    bounds: Decided[Bounds] | None = None
    zoom: Decided[float] = Decided(1.0, "not chosen yet")
    analysis_scale: float = 1.0
    warnings: tuple[str, ...] = ()


class FrameStepper(Protocol):
    """What the encoding loop steps through: :class:`CausalStabilizer` or a :class:`Replay`."""

    def fallback_report(self) -> dict[str, dict[str, Any]]: ...

    def step(self, grey: NDArray[np.uint8], timestamp_us: int, command: NDArray[np.float64] | None = None,
             command_in_log: bool = True) -> StepOutput: ...


def with_command(out: StepOutput, command: NDArray[np.float64] | None, in_log: bool) -> StepOutput:
    """``out`` with the command actually looked up for the frame (recorded, not used)."""
    cmd = np.zeros(4) if command is None else np.asarray(command, dtype=np.float64)
    return StepOutput(replace(out.result, command=cmd.copy(), command_in_log=in_log), out.matrix)


class Replay:
    """Precomputed outputs handed out frame by frame with the interface of :class:`CausalStabilizer`.

    Parameters
    ----------
    results : sequence of FrameResult
        The first pass's record of every frame.
    intended : array, shape (n, 4)
        The intended path.
    corrections : Corrections
        The bounded corrections and the zoom (or each frame's).
    width, height : int
    fallback : dict
        The command model's fallback report of the first pass (empty without a model).
    keep_weights : bool
        Keep the first pass's per-frame command-model weights in the results.
    """

    def __init__(self, results: Iterable[FrameResult], intended: FloatArray, corrections: Corrections, width: int,
                 height: int, fallback: dict[str, dict[str, Any]], keep_weights: bool) -> None:
        corr = corrections
        self._outputs = [
            StepOutput(
                replace(r, intended=Similarity.from_array(it), correction=Similarity.from_array(c),
                        control_weight=r.control_weight if keep_weights else {}, bounded=bool(b),
                        zoom=corr.zoom_at(k)),
                output_matrix(Similarity.from_array(c), width, height, corr.zoom_at(k)),
            )
            for k, (r, it, c, b) in enumerate(zip(results, intended, corr.values, corr.limited))
        ]
        self._fallback = fallback
        self._k = 0

    @property
    def outputs(self) -> tuple[StepOutput, ...]:
        """Every frame's precomputed output, in order (what :meth:`step` hands out)."""
        return tuple(self._outputs)

    def fallback_report(self) -> dict[str, dict[str, Any]]:
        """The command model's fallback report of the first pass (the same as a one-pass run's)."""
        return self._fallback

    def step(self, grey: NDArray[np.uint8], timestamp_us: int, command: NDArray[np.float64] | None = None,
             command_in_log: bool = True) -> StepOutput:
        """The precomputed output of the next frame (``grey`` is not looked at again)."""
        if self._k >= len(self._outputs):
            raise InputError("the video decoded differently on the second pass")
        out = self._outputs[self._k]
        self._k += 1
        return with_command(out, command, command_in_log)
