"""The MAV model of the paper (section 3): static nonlinearity + FOPDT per input.

Each intentional motion channel of Table 1 (``scale`` <- pitch, ``x`` <- roll
and yaw, ``y`` <- altitude) is driven by one or more commands. For each command:

1. A static nonlinear part (section 3.3), ``u = f(q)``: the command amplitude
   ``q`` in [-1, 1] mapped to the steady-state motion it produces, as a small
   feed-forward network (one hidden layer, tanh) or the fifth-degree
   polynomial of eq. 6. Its output is dimensionless (``f(q) ~ q`` for small q).
2. A dynamic linear part (section 3.4, eq. 7),
   ``G(s) = Kp exp(-Td s) / (1 + Tp s)``, from ``u`` to the **rate** of the
   channel (the camera velocity). The channel's pose is its integral.

Units of ``Kp`` (resolution- and frame-rate-free, so a model transfers):

* ``x``, ``y``: frame widths per second per unit ``u`` (multiply by the frame
  width in pixels for px/s),
* ``scale``: natural-log scale per second per unit ``u``.

``Tp`` and ``Td`` are in seconds. The sign conventions of the commands are
those of the CSV (docs/guide.md): roll > 0 moves right, pitch > 0 forward, yaw > 0
turns right (clockwise seen from above), altitude > 0 climbs.

Sampled signals: :meth:`Fopdt.discretise` is the one discretisation of the
FOPDT (the Kalman filter's state model uses it too), and :meth:`Fopdt.simulate`
/ :meth:`Fopdt.simulate_continued` the one simulation of it
(``scipy.signal.lfilter``), used by identification, log synchronisation and
the synthetic flights. :func:`hold_samples` is the zero-order hold with which
identification and the synthetic flights read command samples at any time.

Model files (the JSON schema, reading, writing, the shipped models) are
:mod:`stabcli.io.models`; which model a run uses (``--model``, ``--map``),
:mod:`stabcli.intention.model_choice`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from stabcli.types import COMMAND_NAMES, FloatArray

#: The ``format`` and ``version`` of the document :meth:`VehicleModel.to_json` writes (and
#: :func:`stabcli.io.models.model_from_json` reads).
MODEL_FORMAT = "stabcli-model"
MODEL_VERSION = 1
#: Channel -> commands that drive it intentionally (paper Table 1): a quadrotor
#: in angle mode with a forward camera. The default, not a law: a model file may
#: attach any command to any channel (:data:`FPV_CHANNEL_INPUTS`, ``stabcli identify``).
CHANNEL_INPUTS: dict[str, tuple[str, ...]] = {
    "scale": ("pitch",),
    "x": ("roll", "yaw"),
    "y": ("altitude",),
}
#: An FPV quad in acro mode with a hard-mounted camera: the roll stick rotates
#: the image, pitch moves it vertically, yaw horizontally.
FPV_CHANNEL_INPUTS: dict[str, tuple[str, ...]] = {
    "angle": ("roll",),
    "x": ("yaw",),
    "y": ("pitch",),
}
#: The kinds of vehicle stabcli knows by name, and their channel mappings.
VEHICLE_KINDS: dict[str, dict[str, tuple[str, ...]]] = {"default": CHANNEL_INPUTS, "fpv": FPV_CHANNEL_INPUTS}
#: Units of each channel's velocity per unit static output (the model's ``kp``).
CHANNEL_UNITS: dict[str, str] = {
    "angle": "rad per second", "scale": "log-scale per second",
    "x": "frame widths per second", "y": "frame widths per second",
}


def channel_unit(channel: str, width: float) -> float:
    """Pixels (x, y) or radians / log-scale (angle, scale) per model unit of ``channel``.

    ``x`` and ``y`` are in frame widths, so their unit is the frame width in
    pixels; ``angle`` (rad) and ``scale`` (log-scale) are resolution-free.
    """
    return float(width) if channel in ("x", "y") else 1.0


class StaticNonlinearity(Protocol):
    """``u = f(q)``: command amplitude to dimensionless steady-state motion."""

    def __call__(self, q: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def to_json(self) -> dict[str, Any]: ...


def _clipped(q: NDArray[np.float64], q_range: tuple[float, float] | None) -> NDArray[np.float64]:
    qa = np.asarray(q, dtype=np.float64)
    return qa if q_range is None else np.clip(qa, q_range[0], q_range[1])


def _range_json(q_range: tuple[float, float] | None) -> dict[str, Any]:
    return {} if q_range is None else {"q_range": list(q_range)}


@dataclass(frozen=True)
class MlpStatic:
    """One hidden layer of tanh neurons: ``f(q) = w2 . tanh(w1 q + b1) + b2``.

    ``q_range``: the command is clipped to it first, so the curve is flat
    outside the commands it was fitted on (no extrapolated bends); ``None``
    (a model file without ``q_range``): not clipped.
    """

    w1: tuple[float, ...]
    b1: tuple[float, ...]
    w2: tuple[float, ...]
    b2: float
    q_range: tuple[float, float] | None = None

    def __call__(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        qa = _clipped(q, self.q_range)
        hidden = np.tanh(np.multiply.outer(qa, np.asarray(self.w1)) + np.asarray(self.b1))
        return np.asarray(hidden @ np.asarray(self.w2) + self.b2, dtype=np.float64)

    def to_json(self) -> dict[str, Any]:
        return {"type": "mlp", "w1": list(self.w1), "b1": list(self.b1), "w2": list(self.w2), "b2": self.b2,
                **_range_json(self.q_range)}


@dataclass(frozen=True)
class PolynomialStatic:
    """Eq. 6: ``P(q) = a q^5 + b q^4 + c q^3 + d q^2 + e q + f`` (highest first); ``q_range`` as for
    :class:`MlpStatic`."""

    coefficients: tuple[float, ...]
    q_range: tuple[float, float] | None = None

    def __call__(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(np.polyval(np.asarray(self.coefficients), _clipped(q, self.q_range)))

    def to_json(self) -> dict[str, Any]:
        return {"type": "polynomial", "coefficients": list(self.coefficients), **_range_json(self.q_range)}


@dataclass(frozen=True)
class TanhStatic:
    """The saturation of the attitude controller (3.3): ``f(q) = L tanh(q / L)``.

    Unit slope at 0 (so the input's ``kp`` is its small-signal gain),
    monotone, saturating at ``+-L``.
    """

    limit: float

    def __call__(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        lim = self.limit
        return np.asarray(lim * np.tanh(np.asarray(q, dtype=np.float64) / lim), dtype=np.float64)

    def to_json(self) -> dict[str, Any]:
        return {"type": "tanh", "limit": self.limit}


Static = MlpStatic | PolynomialStatic | TanhStatic


def saturation_mlp(limit: float) -> MlpStatic:
    """A single-neuron network ``limit * tanh(q / limit)``: unit slope at 0,
    saturating at ``+-limit`` (the saturation of the angle controller, 3.3)."""
    return MlpStatic(w1=(1.0 / limit,), b1=(0.0,), w2=(limit,), b2=0.0)


@dataclass(frozen=True)
class Fopdt:
    """First order plus dead time, eq. 7: ``Kp exp(-Td s) / (1 + Tp s)``."""

    kp: float
    tp_s: float
    td_s: float

    def discretise(self, dt_s: float, theta_s: float | None = None) -> tuple[float, float, float, int]:
        """Exact zero-order-hold discretisation at sample interval ``dt_s``.

        With ``Td = d dt + theta`` (``0 <= theta < dt``) and ``a = exp(-dt/Tp)``
        the output (velocity) obeys the modified z-transform recursion

        ``v_{k+1} = a v_k + g0 u_{k-d} + g1 u_{k-d-1}``,
        ``g0 = Kp (1 - exp(-(dt - theta)/Tp))``, ``g1 = Kp (exp(-(dt - theta)/Tp) - a)``.

        Parameters
        ----------
        dt_s : float
            Sample interval, s (positive).
        theta_s : float, optional
            ``theta``, the part of the dead time within the sample (``0 <= theta_s < dt_s``),
            where the caller holds the rest of it in whole samples of another interval (a
            delay line whose length is set at the nominal frame rate). None: ``Td - d dt``.

        Returns
        -------
        a, g0, g1 : float
        d : int
            Whole samples of ``Td`` at ``dt_s`` (whatever ``theta_s``).
        """
        if dt_s <= 0:
            raise ValueError("dt_s must be positive")
        d = math.floor(self.td_s / dt_s + 1e-9)
        theta = max(0.0, self.td_s - d * dt_s) if theta_s is None else theta_s
        tp = max(self.tp_s, 1e-6)
        a = math.exp(-dt_s / tp)
        e = math.exp(-(dt_s - theta) / tp)
        return a, self.kp * (1.0 - e), self.kp * (e - a), d

    def filter_coefficients(self, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """The recursion of :meth:`discretise` as ``scipy.signal.lfilter`` coefficients.

        Returns
        -------
        b : array, shape (d + 3,)
            ``d + 1`` zeros (the whole-sample delay and the one-step lag of the
            hold), then ``g0, g1``.
        a : array, shape (2,)
            ``[1, -a]``.
        """
        a, g0, g1, d = self.discretise(dt_s)
        b = np.zeros(d + 3)
        b[d + 1] = g0
        b[d + 2] = g1
        return b, np.array([1.0, -a])

    def simulate(self, u: FloatArray, dt_s: float) -> FloatArray:
        """Response ``v`` (shape like ``u``) from rest to the sampled input ``u``.

        ``v[0] = 0`` and the input is zero before ``u[0]`` (the recursion of
        :meth:`discretise`, run by ``scipy.signal.lfilter``).
        """
        return self.simulate_continued(u, dt_s, None)[0]

    def simulate_continued(
        self, u: FloatArray, dt_s: float, state: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        """Response to ``u`` continuing from ``state``, and the state after ``u``.

        ``state`` is the ``lfilter`` state (``zi``, shape ``(d + 2,)``: the
        pending delayed inputs and the pole's memory) returned by the previous
        call, or ``None`` to start from rest as :meth:`simulate` does. Feeding
        consecutive pieces of a long input through this, each with the state
        of the one before, gives the response of one call on the whole input.
        """
        b, a = self.filter_coefficients(dt_s)
        zi = np.zeros(b.shape[0] - 1) if state is None else state
        from scipy import signal  # imported here: the streaming filter never needs it (start-up)

        v, zf = signal.lfilter(b, a, np.asarray(u, dtype=np.float64), zi=zi)
        return np.asarray(v, dtype=np.float64), np.asarray(zf, dtype=np.float64)


def hold_samples(times_s: FloatArray, values: FloatArray, t_s: FloatArray, *, tolerance_s: float = 0.0) -> FloatArray:
    """Zero-order hold: samples ``values`` taken at ``times_s``, read at ``t_s``.

    Each time in ``t_s`` gets the value of the last sample taken at or before
    it, and 0 before the first sample.

    Parameters
    ----------
    times_s : array, shape (m,)
        Increasing sample times, s.
    values : array, shape (m,) or (m, c)
        Samples (one row per sample time).
    t_s : array, shape (n,)
        Times to read at, s.
    tolerance_s : float
        A sample counts from ``tolerance_s`` before its time on, so a grid time
        computed as ``j * dt`` that rounds to just below a sample time still
        reads that sample.

    Returns
    -------
    array, shape (n,) or (n, c)
    """
    idx = np.searchsorted(times_s, np.asarray(t_s, dtype=np.float64) + tolerance_s, side="right") - 1
    before = idx < 0
    picked = values[np.clip(idx, 0, None)]
    return np.asarray(np.where(before[:, None] if values.ndim == 2 else before, 0.0, picked), dtype=np.float64)


@dataclass(frozen=True)
class InputModel:
    """How one command drives one channel."""

    command: str
    static: Static
    dynamics: Fopdt
    #: How the input was validated when identified (held-out errors, the static
    #: forms compared); kept as read, written back unchanged; ``None``: not recorded.
    validation: dict[str, Any] | None = None


@dataclass(frozen=True)
class ChannelModel:
    """All commands that drive one channel (their velocities add)."""

    name: str
    inputs: tuple[InputModel, ...]


@dataclass(frozen=True)
class VehicleModel:
    """A versioned vehicle model (what ``--model`` reads)."""

    channels: dict[str, ChannelModel]
    description: str = ""
    identified_fps: float | None = None
    identified_width: int | None = None
    identified_height: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def channel_rate(self, channel: str, commands: NDArray[np.float64], dt_s: float) -> NDArray[np.float64]:
        """Open-loop channel velocity for a sampled command history.

        Parameters
        ----------
        commands : array, shape (n, 4)
            Columns roll, pitch, yaw, altitude; one row per sample.
        Returns
        -------
        array, shape (n,)
            Velocity in model units per second (see module docstring).
        """
        cm = self.channels[channel]
        out = np.zeros(commands.shape[0])
        for inp in cm.inputs:
            u = inp.static(commands[:, COMMAND_NAMES.index(inp.command)])
            out += inp.dynamics.simulate(u, dt_s)
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "description": self.description,
            "identified_at": {
                "fps": self.identified_fps,
                "width": self.identified_width,
                "height": self.identified_height,
            },
            "units": {**CHANNEL_UNITS, "tp_s": "s", "td_s": "s"},
            "channels": {
                name: {
                    "inputs": [
                        {
                            "command": i.command,
                            "static": i.static.to_json(),
                            "kp": i.dynamics.kp,
                            "tp_s": i.dynamics.tp_s,
                            "td_s": i.dynamics.td_s,
                            **({"validation": i.validation} if i.validation is not None else {}),
                        }
                        for i in ch.inputs
                    ]
                }
                for name, ch in self.channels.items()
            },
            **({"extra": self.extra} if self.extra else {}),
        }
