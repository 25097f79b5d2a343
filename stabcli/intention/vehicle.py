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
those of the CSV (README): roll > 0 moves right, pitch > 0 forward, yaw > 0
turns right (clockwise seen from above), altitude > 0 climbs.

Sampled signals: :meth:`Fopdt.discretise` is the one discretisation of the
FOPDT (the Kalman filter's state model uses it too), and :meth:`Fopdt.simulate`
/ :meth:`Fopdt.simulate_continued` the one simulation of it
(``scipy.signal.lfilter``), used by identification, log synchronisation and
the synthetic flights. :func:`hold_samples` is the zero-order hold with which
identification and the synthetic flights read command samples at any time.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from stabcli.config import MODEL_NAMES
from stabcli.errors import ModelError
from stabcli.io.files import atomic_write, describe_os_error
from stabcli.types import COMMAND_NAMES, COMMANDED_CHANNELS, FloatArray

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
    (files written before it existed): not clipped.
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


#: Limits of the numbers in a model file, far beyond what a real vehicle needs
#: (the identified models have |kp| < 1, network weights < 25); a number beyond
#: them is refused by name instead of overflowing the filter.
MAX_ABS_KP = 1e3
"""``|kp|``: frame widths (x, y) or log-scale (scale) per second per unit input."""
MAX_ABS_WEIGHT = 1e3
"""``|w1|``, ``|b1|``, ``|w2|``, ``|b2|`` of a static network."""
MAX_ABS_COEFFICIENT = 1e6
"""``|coefficient|`` of a static polynomial (eq. 6)."""
MAX_IDENTIFIED_FPS = 1e6
"""``identified_at.fps`` is in ``(0, MAX_IDENTIFIED_FPS]``."""
MAX_IDENTIFIED_SIZE = 1_000_000
"""``identified_at.width`` and ``height`` are in ``[1, MAX_IDENTIFIED_SIZE]`` pixels."""
MAX_INPUTS_PER_CHANNEL = len(COMMAND_NAMES)
"""A channel has at most one input per command."""
MAX_TP_S = 60.0
"""``tp_s`` is in ``(0, MAX_TP_S]`` seconds."""
MAX_TD_S = 10.0
"""``td_s`` is in ``[0, MAX_TD_S]`` seconds."""


def _shown(value: Any) -> str:
    """A number for a message: an integer too long to print is described by its length."""
    if isinstance(value, int) and not isinstance(value, bool):
        if abs(value) >= 10**4000:  # str() of a much longer integer raises
            return "an integer of more than 4000 digits"
        digits = len(str(abs(value)))
        sign = "a negative" if value < 0 else "an"
        return f"{sign} integer of {digits} digits" if digits > 20 else str(value)
    return f"{value:g}" if isinstance(value, float) else repr(value)


def _number(value: Any, where: str, source: str) -> float:
    """A JSON number as a float (an integer beyond the float range: +-inf); NaN and inf refused."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ModelError(f"{source}: {where} must be a number, got {type(value).__name__}")
    try:
        f = float(value)
    except OverflowError:  # an integer written with hundreds of digits
        return math.inf if value > 0 else -math.inf
    if not math.isfinite(f):
        raise ModelError(f"{source}: {where} is not finite")
    return f


def _finite(value: Any, where: str, source: str, bound: tuple[float, str] | None = None) -> float:
    """A finite number; ``bound`` = (limit, what it is): ``|value| <= limit``."""
    f = _number(value, where, source)
    if bound is not None and not abs(f) <= bound[0]:
        raise ModelError(f"{source}: {where} must be within ±{bound[0]:g} ({bound[1]}), got {_shown(value)}")
    if math.isinf(f):
        raise ModelError(f"{source}: {where} is out of range, got {_shown(value)}")
    return f


def _in_range(value: Any, where: str, source: str, low: float, high: float, text: str, *,
              open_low: bool = False) -> float:
    """A number in ``[low, high]`` (``(low, high]`` with ``open_low``); ``text`` names the range."""
    f = _number(value, where, source)
    if not ((low < f) if open_low else (low <= f)) or not f <= high:
        raise ModelError(f"{source}: {where} must be in {text}, got {_shown(value)}")
    return f


def _numbers(
    value: Any, where: str, source: str, max_len: int = 64, bound: tuple[float, str] | None = None
) -> tuple[float, ...]:
    if not isinstance(value, list) or not value or len(value) > max_len:
        raise ModelError(f"{source}: {where} must be a non-empty list of at most {max_len} numbers")
    return tuple(_finite(v, f"{where}[{i}]", source, bound) for i, v in enumerate(value))


MAX_TANH_LIMIT = 1e3
"""``limit`` of a ``tanh`` static part is in ``(0, MAX_TANH_LIMIT]``."""


def _q_range(obj: dict[str, Any], where: str, source: str) -> tuple[float, float] | None:
    """The optional ``q_range`` ``[low, high]`` of a static part (commands, ``-1 <= low < high <= 1``)."""
    if "q_range" not in obj or obj["q_range"] is None:
        return None
    lo_hi = _numbers(obj["q_range"], f"{where}.q_range", source, max_len=2)
    if len(lo_hi) != 2 or not -1.0 <= lo_hi[0] < lo_hi[1] <= 1.0:
        raise ModelError(f"{source}: {where}.q_range must be [low, high] with -1 <= low < high <= 1")
    return lo_hi[0], lo_hi[1]


def _static_from_json(obj: Any, where: str, source: str) -> Static:
    if not isinstance(obj, dict) or "type" not in obj:
        raise ModelError(f"{source}: {where} must be an object with a 'type'")
    kind = obj["type"]
    if kind == "mlp":
        for key in ("w1", "b1", "w2", "b2"):
            if key not in obj:
                raise ModelError(f"{source}: {where} lacks '{key}'")
        weight = (MAX_ABS_WEIGHT, "network weights")
        w1 = _numbers(obj["w1"], f"{where}.w1", source, bound=weight)
        b1 = _numbers(obj["b1"], f"{where}.b1", source, bound=weight)
        w2 = _numbers(obj["w2"], f"{where}.w2", source, bound=weight)
        if not len(w1) == len(b1) == len(w2):
            raise ModelError(f"{source}: {where}: w1, b1 and w2 must have the same length")
        return MlpStatic(w1, b1, w2, _finite(obj["b2"], f"{where}.b2", source, weight), _q_range(obj, where, source))
    if kind == "polynomial":
        if "coefficients" not in obj:
            raise ModelError(f"{source}: {where} lacks 'coefficients'")
        coefficients = _numbers(obj["coefficients"], f"{where}.coefficients", source, max_len=16,
                                bound=(MAX_ABS_COEFFICIENT, "polynomial coefficients"))
        return PolynomialStatic(coefficients, _q_range(obj, where, source))
    if kind == "tanh":
        if "limit" not in obj:
            raise ModelError(f"{source}: {where} lacks 'limit'")
        return TanhStatic(_in_range(obj["limit"], f"{where}.limit", source, 0.0, MAX_TANH_LIMIT,
                                    f"(0, {MAX_TANH_LIMIT:g}]", open_low=True))
    raise ModelError(f"{source}: {where}.type must be 'tanh', 'mlp' or 'polynomial', got {kind!r}")


def model_from_json(obj: Any, source: str = "model") -> VehicleModel:
    """Validate a parsed model JSON document and build a :class:`VehicleModel`.

    Only plain JSON data is read: nothing is executed or unpickled. Every
    number must be finite and within limits no real vehicle comes near
    (:data:`MAX_ABS_KP`, :data:`MAX_ABS_WEIGHT`, :data:`MAX_ABS_COEFFICIENT`,
    ``tp_s`` in ``(0, 60]``, ``td_s`` in ``[0, 10]``, and the
    ``identified_at`` metadata), and a channel has at most one input per
    command; anything else raises :class:`~stabcli.errors.ModelError` naming
    the key.
    """
    if not isinstance(obj, dict):
        raise ModelError(f"{source}: top level must be a JSON object")
    if obj.get("format") != MODEL_FORMAT:
        raise ModelError(f"{source}: not a stabcli model (\"format\" must be {MODEL_FORMAT!r})")
    version = obj.get("version")
    if version != MODEL_VERSION:
        raise ModelError(f"{source}: unsupported model version {version!r} (this stabcli reads version {MODEL_VERSION})")
    chans = obj.get("channels")
    if not isinstance(chans, dict):
        raise ModelError(f"{source}: 'channels' must be an object")
    channels: dict[str, ChannelModel] = {}
    for name, ch in chans.items():
        if name not in COMMANDED_CHANNELS:
            raise ModelError(f"{source}: unknown channel {name!r} (expected one of {', '.join(COMMANDED_CHANNELS)})")
        if not isinstance(ch, dict) or not isinstance(ch.get("inputs"), list):
            raise ModelError(f"{source}: channels.{name}.inputs must be a list")
        if len(ch["inputs"]) > MAX_INPUTS_PER_CHANNEL:
            raise ModelError(f"{source}: channels.{name}.inputs has {len(ch['inputs'])} inputs; "
                             f"at most {MAX_INPUTS_PER_CHANNEL} (one per command)")
        inputs = []
        first: dict[str, int] = {}  # command -> its input's index
        for i, inp in enumerate(ch["inputs"]):
            where = f"channels.{name}.inputs[{i}]"
            if not isinstance(inp, dict):
                raise ModelError(f"{source}: {where} must be an object")
            for key in ("command", "static", "kp", "tp_s", "td_s"):
                if key not in inp:
                    raise ModelError(f"{source}: {where} lacks '{key}'")
            cmd = inp["command"]
            if cmd not in COMMAND_NAMES:
                raise ModelError(f"{source}: {where}.command must be one of {', '.join(COMMAND_NAMES)}, got {cmd!r}")
            if cmd in first:
                raise ModelError(f"{source}: {where}.command: {cmd!r} already drives channel {name} "
                                 f"(inputs[{first[cmd]}]); one input per command")
            first[cmd] = i
            kp = _finite(inp["kp"], f"{where}.kp", source,
                         (MAX_ABS_KP, "frame widths or log-scale per second per unit input"))
            tp = _in_range(inp["tp_s"], f"{where}.tp_s", source, 0.0, MAX_TP_S, f"(0, {MAX_TP_S:g}] s", open_low=True)
            td = _in_range(inp["td_s"], f"{where}.td_s", source, 0.0, MAX_TD_S, f"[0, {MAX_TD_S:g}] s")
            validation = inp.get("validation")
            if validation is not None and not isinstance(validation, dict):
                raise ModelError(f"{source}: {where}.validation must be an object")
            inputs.append(InputModel(cmd, _static_from_json(inp["static"], f"{where}.static", source),
                                     Fopdt(kp, tp, td), validation))
        channels[name] = ChannelModel(name, tuple(inputs))
    ident = obj.get("identified_at", {}) or {}
    if not isinstance(ident, dict):
        raise ModelError(f"{source}: 'identified_at' must be an object")
    fps = ident.get("fps")
    width = ident.get("width")
    height = ident.get("height")
    desc = obj.get("description", "")
    if not isinstance(desc, str):
        raise ModelError(f"{source}: 'description' must be a string")
    extra = obj.get("extra", {})
    fps_text = f"(0, {MAX_IDENTIFIED_FPS:.0f}] frames per second"
    size_text = f"[1, {MAX_IDENTIFIED_SIZE}] pixels"
    return VehicleModel(
        channels=channels,
        description=desc,
        identified_fps=None if fps is None else _in_range(fps, "identified_at.fps", source, 0.0,
                                                          MAX_IDENTIFIED_FPS, fps_text, open_low=True),
        identified_width=None if width is None else int(_in_range(width, "identified_at.width", source, 1,
                                                                  MAX_IDENTIFIED_SIZE, size_text)),
        identified_height=None if height is None else int(_in_range(height, "identified_at.height", source, 1,
                                                                    MAX_IDENTIFIED_SIZE, size_text)),
        extra=extra if isinstance(extra, dict) else {},
    )


MAX_MODEL_BYTES = 4 * 1024 * 1024


def load_model(path: Path) -> VehicleModel:
    """Read and validate a model JSON file (see :func:`model_from_json`)."""
    try:
        if path.is_dir():
            raise ModelError(f"{path}: is a directory, not a model JSON file")
        size = path.stat().st_size
        if size > MAX_MODEL_BYTES:
            raise ModelError(f"{path}: too large for a model file ({size} bytes)")
        with open(path, "rb") as fh:  # bounded: a FIFO or device has no size to check first
            raw = fh.read(MAX_MODEL_BYTES + 1)
        if len(raw) > MAX_MODEL_BYTES:
            raise ModelError(f"{path}: too large for a model file (more than {MAX_MODEL_BYTES} bytes)")
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise ModelError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise ModelError(f"{path}: not valid UTF-8 text") from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot read ({describe_os_error(exc)})") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
    except (ValueError, RecursionError) as exc:
        raise ModelError(f"{path}: invalid JSON ({exc})") from None
    return model_from_json(obj, str(path))


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed in a model file")


def save_model(model: VehicleModel, path: Path) -> None:
    """Write ``model`` as indented JSON (whole or not at all: a temporary file, then a rename)."""
    with atomic_write(path) as fh:
        fh.write(json.dumps(_finite_or_null(model.to_json()), indent=2, allow_nan=False) + "\n")


def _finite_or_null(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by None (JSON has no NaN; the loader refuses it).

    Only the fit report in ``extra`` can hold such values (a standard error that
    could not be computed); the model's own numbers are validated finite.
    """
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    return obj


#: The models shipped with stabcli, by the name ``--model`` takes: ``default`` (a quadrotor in
#: angle mode with a forward camera, paper Table 1) and ``fpv`` (acro mode, hard-mounted camera).
BUILTIN_MODELS: dict[str, str] = {name: f"data/{name}_model.json" for name in MODEL_NAMES}
#: The vehicles ``stabcli synth --vehicle`` flies by name (the ground truth the shipped models were
#: identified from).
SYNTHETIC_VEHICLES: dict[str, str] = {
    name: "data/synthetic_vehicle.json" if name == "default" else f"data/synthetic_{name}_vehicle.json"
    for name in MODEL_NAMES
}


def _packaged(name: str, table: dict[str, str], what: str) -> VehicleModel:
    text = resources.files("stabcli").joinpath(table[name]).read_text(encoding="utf-8")
    return model_from_json(json.loads(text), f"{what} {name}")


def builtin_model(name: str) -> VehicleModel:
    """A shipped model by name (:data:`BUILTIN_MODELS`)."""
    if name not in BUILTIN_MODELS:
        raise ModelError(f"unknown model name {name!r} (shipped models: {', '.join(BUILTIN_MODELS)}; or a model JSON file)")
    return _packaged(name, BUILTIN_MODELS, "shipped model")


def default_model() -> VehicleModel:
    """The generic model shipped with stabcli (``stabcli/data/default_model.json``).

    It was identified by ``stabcli identify`` from a long synthetic excitation
    flight of :func:`synthetic_vehicle` (README: "Default model"); it is not
    the model of any real drone.
    """
    return builtin_model("default")


def synthetic_vehicle(kind: str = "default") -> VehicleModel:
    """The vehicle ``stabcli synth`` flies (``default``: ``data/synthetic_vehicle.json``, angle mode;
    ``fpv``: ``data/synthetic_fpv_vehicle.json``, acro mode)."""
    if kind not in SYNTHETIC_VEHICLES:
        raise ModelError(f"unknown synthetic vehicle {kind!r} (choose from {', '.join(SYNTHETIC_VEHICLES)}, or a model JSON file)")
    return _packaged(kind, SYNTHETIC_VEHICLES, "synthetic vehicle")


#: How the summary names the generic model.
DEFAULT_MODEL_SOURCE = "default (generic, not identified)"
#: How the summary names the other shipped models.
BUILTIN_MODEL_SOURCE = {"default": DEFAULT_MODEL_SOURCE, "fpv": "fpv (generic acro FPV, not identified)"}

@dataclass(frozen=True)
class ModelChoice:
    """A model (file, shipped name or None: the default) and which commands drive which channels
    (``--map angle=roll,x=yaw``): each listed channel keeps exactly the model's inputs of those
    commands (none: the channel has no command model); the other channels are the model's."""

    source: Path | str | None
    channels: dict[str, tuple[str, ...]]


#: What ``--model`` / ``--vehicle`` take: a model file, or the name of a shipped model (and with
#: ``--map`` channel items, a :class:`ModelChoice`).
ModelSpec = Path | str | ModelChoice | None


def model_file(spec: ModelSpec) -> Path | None:
    """The model file a spec reads, if any (an input the run must never write over)."""
    if isinstance(spec, ModelChoice):
        return model_file(spec.source)
    return spec if isinstance(spec, Path) else None


def resolve_model(spec: ModelSpec) -> tuple[VehicleModel, str]:
    """The model a run uses and how the summary names it.

    ``spec``: a model JSON file, a shipped model's name (:data:`BUILTIN_MODELS`:
    ``"default"``, ``"fpv"``), None (the generic default), or a
    :class:`ModelChoice` (one of those, with channels rerouted).
    """
    if isinstance(spec, ModelChoice):
        model, name = resolve_model(spec.source)
        return route_channels(model, spec.channels, name), name + " with " + ", ".join(
            f"{ch}={'+'.join(c) or 'none'}" for ch, c in spec.channels.items())
    if spec is None:
        spec = "default"
    if isinstance(spec, str):
        return builtin_model(spec), BUILTIN_MODEL_SOURCE.get(spec, spec)
    return load_model(spec), str(spec)


def route_channels(model: VehicleModel, channels: dict[str, tuple[str, ...]], name: str) -> VehicleModel:
    """``model`` with each channel of ``channels`` driven by exactly those commands (``--map`` channel items).

    The dynamics of a pair come from the model: a pair the model does not
    have is a :class:`ModelError` naming it (a model that has it: ``--model
    fpv``, one written by ``stabcli identify``, or a model JSON with that input).
    """
    out = dict(model.channels)
    for ch, cmds in channels.items():
        if ch not in COMMANDED_CHANNELS:
            raise ModelError(f"--map {ch}=...: unknown channel (expected one of {', '.join(COMMANDED_CHANNELS)})")
        have = {i.command: i for i in model.channels[ch].inputs} if ch in model.channels else {}
        missing = [c for c in cmds if c not in have]
        if missing:
            raise ModelError(
                f"--map {ch}={'+'.join(cmds)}: the model ({name}) has no {' or '.join(missing)} -> {ch} input "
                f"(it has: {', '.join(f'{c} <- ' + '+'.join(i.command for i in cm.inputs) for c, cm in model.channels.items())}); "
                f"use a model that has it: --model fpv (angle <- roll, x <- yaw, y <- pitch), a model written by "
                f"stabcli identify, or a model JSON with that input")
        if cmds:
            out[ch] = ChannelModel(ch, tuple(have[c] for c in cmds))
        else:
            out.pop(ch, None)
    return VehicleModel(out, model.description, model.identified_fps, model.identified_width,
                        model.identified_height, model.extra)


def model_kind(channels: dict[str, tuple[str, ...]]) -> str:
    """Which known kind a channel mapping looks like: ``default`` (angle mode, forward camera,
    Table 1), ``fpv`` (acro, hard-mounted camera) or ``other``.

    A mapping is of a kind when every pair it has belongs to that kind and it
    has most (at least two thirds) of the kind's pairs.
    """
    pairs = {(ch, c) for ch, cmds in channels.items() for c in cmds}
    best, share = "other", 0.0
    for name, table in VEHICLE_KINDS.items():
        kind_pairs = {(ch, c) for ch, cmds in table.items() for c in cmds}
        if pairs and pairs <= kind_pairs:
            got = len(pairs) / len(kind_pairs)
            if got >= 2 / 3 and got > share:
                best, share = name, got
    return best
