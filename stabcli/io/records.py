"""Per-frame records: the params CSV columns (defined once) and their writer.

Angles are written in degrees and scales as factors (1 = no zoom) for people
reading the CSV; the library works in radians and log-scale.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from stabcli.errors import InputError
from stabcli.geometry import Similarity
from stabcli.io.files import describe_os_error
from stabcli.types import COMMANDED_CHANNELS, FloatArray, FrameResult


@dataclass(frozen=True)
class Column:
    """One CSV column: its name, unit and meaning, and how to get it."""

    name: str
    unit: str
    doc: str
    get: Callable[[FrameResult], object]


def _sim_columns(prefix: str, what: str, get: Callable[[FrameResult], Similarity]) -> list[Column]:
    return [
        Column(f"{prefix}_angle_deg", "deg", f"{what}: rotation, positive clockwise on screen", lambda r: _f(math.degrees(get(r).angle_rad))),
        Column(f"{prefix}_scale", "factor", f"{what}: scale factor (1 = none)", lambda r: _f(math.exp(get(r).log_scale), 6)),
        Column(f"{prefix}_x_px", "px", f"{what}: x translation of the image centre (right +)", lambda r: _f(get(r).tx_px)),
        Column(f"{prefix}_y_px", "px", f"{what}: y translation of the image centre (down +)", lambda r: _f(get(r).ty_px)),
    ]


def _f(value: float, digits: int = 4) -> str:
    if not math.isfinite(value):
        return "nan"
    text = f"{value:.{digits}f}"
    return "0" + text[2:] if text.startswith("-0") and float(text) == 0 else text


def _weight_getter(channel: str) -> Callable[[FrameResult], object]:
    # Empty where no command model drives the channel (no commands, offline methods).
    return lambda r: _f(r.control_weight[channel], 3) if channel in r.control_weight else ""


PARAMS_COLUMNS: list[Column] = [
    Column("frame", "", "frame index in decoding order, from 0", lambda r: r.index),
    Column("time_s", "s", "presentation time from the container's pts, from the first frame", lambda r: f"{r.timestamp_us / 1e6:.6f}"),
    Column("status", "", "motion estimation outcome: ok, reference, blank, few_features, few_matches, degenerate, cut, duplicate", lambda r: r.status.value),
    Column("features", "count", "features detected (or tracked) in the analysis frame", lambda r: r.estimate.features),
    Column("matches", "count", "matched feature pairs with the previous frame", lambda r: r.estimate.matches),
    Column("inliers", "count", "matches consistent with the selected homography", lambda r: r.estimate.inliers),
    Column("cost", "grey level", "photometric cost of the selected homography (mean |difference|, 0-255)", lambda r: _f(r.estimate.cost, 3)),
    *_sim_columns("raw", "inter-frame motion, current -> previous frame (substitute when status is a failure)", lambda r: r.raw),
    *_sim_columns("acc", "accumulated path: camera pose in frame-0 pixels", lambda r: r.accumulated),
    *_sim_columns("intended", "intended pose (motion intention) in frame-0 pixels", lambda r: r.intended),
    *_sim_columns("corr", "correction applied to the frame (after the crop budget)", lambda r: r.correction),
    Column("bounded", "0/1", "1 when the crop budget limited the correction", lambda r: int(r.bounded)),
    Column("zoom", "factor", "crop zoom applied to the frame about its centre after the correction (1 = none; "
           "constant unless the zoom is dynamic)", lambda r: _f(r.zoom, 6)),
    Column("cmd_roll", "[-1,1]", "roll command used for this frame (zero-order hold)", lambda r: _f(float(r.command[0]))),
    Column("cmd_pitch", "[-1,1]", "pitch command used", lambda r: _f(float(r.command[1]))),
    Column("cmd_yaw", "[-1,1]", "yaw command used", lambda r: _f(float(r.command[2]))),
    Column("cmd_altitude", "[-1,1]", "altitude command used", lambda r: _f(float(r.command[3]))),
    Column("cmd_in_log", "0/1", "0 when the frame's time is outside the control log (zeros used)", lambda r: int(r.command_in_log)),
    *[
        Column(f"weight_{ch}", "[0,1]", f"weight of the command model on the {ch} channel (0 = no-input filter; empty where no command model drives it)",
               _weight_getter(ch))
        for ch in COMMANDED_CHANNELS
    ],
]

PARAMS_HEADER = [c.name for c in PARAMS_COLUMNS]


def params_row(result: FrameResult) -> list[object]:
    """The CSV row of one frame."""
    return [c.get(result) for c in PARAMS_COLUMNS]


#: Per-run columns appended to every row (the same value on each).
RUN_COLUMNS: list[tuple[str, str, str]] = [
    ("controls_offset_s", "s", "offset added to the control log's times (empty without commands)"),
    ("offset_method", "", "how the offset was found: given, auto (cross-correlation) or creation-time"),
]


class ParamsWriter:
    """Writes the params CSV row by row (streaming) to an open text file.

    ``constants`` fills the :data:`RUN_COLUMNS` (one value per run).
    """

    def __init__(self, stream: TextIO, constants: dict[str, str] | None = None) -> None:
        self._w = csv.writer(stream, lineterminator="\n")
        consts = constants or {}
        self._tail = [consts.get(name, "") for name, _, _ in RUN_COLUMNS]
        self._w.writerow(PARAMS_HEADER + [name for name, _, _ in RUN_COLUMNS])

    def write(self, result: FrameResult) -> None:
        self._w.writerow(params_row(result) + self._tail)


def read_params_csv(path: Path) -> list[dict[str, str]]:
    """Read a params CSV back (tests, ``metrics`` and ``compare``).

    Raises
    ------
    InputError
        The file is not UTF-8 text or cannot be read.
    """
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a stabcli CSV (not UTF-8 text)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({describe_os_error(exc)})") from None


def _poses(rows: list[dict[str, str]], prefix: str, source: Path) -> FloatArray:
    cols = [f"{prefix}_angle_deg", f"{prefix}_scale", f"{prefix}_x_px", f"{prefix}_y_px"]
    out = np.empty((len(rows), 4))
    try:
        for k, r in enumerate(rows):
            values = [r[c] for c in cols]
            if any(v is None for v in values):
                raise ValueError(f"row {k + 1} has too few fields")
            angle, scale, x, y = (float(v) for v in values)
            out[k] = (math.radians(angle), math.log(scale), x, y)
    except (KeyError, ValueError) as exc:
        raise InputError(f"{source}: not a stabcli {prefix} CSV ({exc})") from None
    return out


def read_params_poses(path: Path, prefix: str = "corr") -> FloatArray:
    """Poses of one kind (``corr``, ``acc``, ``intended``, ``raw``) from a params CSV,
    as an (n, 4) array ``[angle_rad, log_scale, tx_px, ty_px]``."""
    return _poses(read_params_csv(path), prefix, path)


def read_truth_csv(path: Path) -> tuple[FloatArray, FloatArray]:
    """``(true, intended)`` poses, each (n, 4), from a ``stabcli synth`` truth.csv."""
    rows = read_params_csv(path)
    return _poses(rows, "true", path), _poses(rows, "intended", path)
