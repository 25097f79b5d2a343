"""Vehicle model files: the JSON schema, its validation, reading and writing, the packaged models.

:func:`model_from_json` validates a parsed model document (only plain JSON
data: nothing is executed or unpickled; every number finite and within the
limits below) and builds a :class:`~stabcli.intention.vehicle.VehicleModel`;
:func:`load_model` reads a file (bounded in size) through it, and
:func:`save_model` writes a model whole or not at all
(:func:`stabcli.io.files.atomic_write`: a temporary in the target folder,
then a rename). The models shipped in ``stabcli/data`` (:data:`BUILTIN_MODELS`)
and the vehicles the synthetic flights fly (:data:`SYNTHETIC_VEHICLES`) are
read through the same validation. The maths of the model (statics, FOPDT) is
:mod:`stabcli.intention.vehicle`, which writes its own document
(:meth:`~stabcli.intention.vehicle.VehicleModel.to_json`).
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path
from typing import Any

from stabcli.config import MODEL_NAMES
from stabcli.errors import ModelError
from stabcli.intention.vehicle import (
    MODEL_FORMAT,
    MODEL_VERSION,
    ChannelModel,
    Fopdt,
    InputModel,
    MlpStatic,
    PolynomialStatic,
    Static,
    TanhStatic,
    VehicleModel,
)
from stabcli.io.files import atomic_write, describe_os_error
from stabcli.io.reports import finite_or_null
from stabcli.types import COMMAND_NAMES, COMMANDED_CHANNELS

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
        fh.write(json.dumps(finite_or_null(model.to_json()), indent=2, allow_nan=False) + "\n")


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
    flight of :func:`synthetic_vehicle` (docs/guide.md: "The shipped models"); it is not
    the model of any real drone.
    """
    return builtin_model("default")


def synthetic_vehicle(kind: str = "default") -> VehicleModel:
    """The vehicle ``stabcli synth`` flies (``default``: ``data/synthetic_vehicle.json``, angle mode;
    ``fpv``: ``data/synthetic_fpv_vehicle.json``, acro mode)."""
    if kind not in SYNTHETIC_VEHICLES:
        raise ModelError(f"unknown synthetic vehicle {kind!r} (choose from {', '.join(SYNTHETIC_VEHICLES)}, or a model JSON file)")
    return _packaged(kind, SYNTHETIC_VEHICLES, "synthetic vehicle")
