"""The summary of a finished run: ``<stem>.summary.json``, its final line and its warnings.

:class:`Summary` is the record the CLI, the batch runner and ``--skip-existing``
read; :func:`build_summary` makes it from the run's :class:`~stabcli.analysis.plan.RunDecisions`
(every automatic decision and its reason) and the per-frame tally. The
summary section of docs/guide.md describes each key.
"""

from __future__ import annotations

import math
import platform
import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import av
import cv2
import numpy as np

from stabcli import __version__
from stabcli.analysis.decisions import NO_MODEL_SOURCE, RunDecisions
from stabcli.config import EncoderConfig, StabilizerConfig
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.logs.series import ControlSeries

#: A channel whose command model was dropped for more of the flight than this is worth a warning.
DROPPED_WARNING_SHARE = 0.2


@dataclass(frozen=True)
class FrameCounts:
    """The summary's ``frames``."""

    total: int
    failed: int
    by_status: dict[str, int]
    bounded_by_crop_budget: int
    #: Frames whose time lies outside the control log (None: no log).
    commands_outside_log: int | None


@dataclass(frozen=True)
class Summary:
    """What one run did, as ``<stem>.summary.json`` records it (one attribute per top-level key)."""

    input: str
    outputs: dict[str, str | None]
    complete: bool
    decode_error: str | None
    video: dict[str, Any]
    frames: FrameCounts
    controls: dict[str, Any] | None
    model: dict[str, Any]
    method: str
    crop_factor: float
    crop: dict[str, Any]
    warnings: list[str]
    horizon: dict[str, str]
    shake: dict[str, Any]
    rolling_shutter: dict[str, Any]
    noise: dict[str, Any]
    analysis_scale: float
    settings: dict[str, Any]
    versions: dict[str, str]
    timings: dict[str, float]
    #: ``--gyro``: source, sync, calibration and fusion (None: no gyro asked for).
    gyro: dict[str, Any] | None = None
    #: The shake of the measured path and of the path shown (:func:`shake_before_after`).
    shake_before_after: dict[str, Any] | None = None
    output_bytes: dict[str, int | None] | None = None

    def to_json(self) -> dict[str, Any]:
        """The JSON document (keys in the order of the attributes; no ``output_bytes`` until known)."""
        out = asdict(self)
        if self.output_bytes is None:
            del out["output_bytes"]
        return out

    @property
    def incomplete(self) -> bool:
        """Whether an input was cut short: the video (``complete``) or the control log (``controls.complete``)."""
        return not self.complete or (self.controls or {}).get("complete") is False

    def final_line(self) -> str:
        """The CLI's line for a finished input: frames, failures, the shake before and after, the crop, the
        model used (``--model auto``'s choice), the offset and its source, the gyro."""
        line = f"{self.input}: {self.frames.total} frames, {self.frames.failed} failed, "
        if self.shake_before_after:
            b, a = self.shake_before_after["input"], self.shake_before_after["output"]
            line += (f"shake {b['xy_px']:.2f} px {b['angle_deg']:.2f} deg -> "
                     f"{a['xy_px']:.2f} px {a['angle_deg']:.2f} deg, ")
        line += f"{zoom_words(self.crop_factor, self.crop.get('dynamic'))} -> {self.outputs['stabilized']}"
        line += f"; {model_words(self.model, self.controls)}"
        synced = sync_words(self.controls) or offset_words(self.controls)
        if synced:
            line += f"; {synced}"
        if self.gyro and self.gyro.get("used"):
            cal = self.gyro.get("calibration") or {}
            line += (f"; gyro fused ({cal.get('orientation')}, uptilt {cal.get('uptilt_deg')} deg, "
                     f"focal {cal.get('focal_px')} px, validated correlation {cal.get('correlation')})")
        return line

    def warning_lines(self) -> list[str]:
        """What the CLI prints after the final line (each begins with ``warning:``)."""
        out = [f"warning: {self.input}: {w}" for w in self.warnings]
        if not self.complete:
            out.append(f"warning: {self.input}: incomplete input, only the good part was written "
                       f"({self.decode_error})")
        if self.frames.commands_outside_log:
            out.append(f"warning: {self.frames.commands_outside_log} frames outside the control log used zero "
                       f"commands")
        return out


def model_words(model: dict[str, Any], controls: dict[str, Any] | None) -> str:
    """The model for the final line: ``--model auto``'s choice per channel, ``model fpv (generic acro FPV,
    not identified)``, ``model my_quad.json``, or ``no commands``."""
    if controls is None:
        return "no commands"
    auto = model.get("auto")
    if auto:
        from stabcli.intention.auto import auto_line

        return auto_line(auto)
    return f"model {model.get('source')}"


def offset_words(controls: dict[str, Any] | None) -> str:
    """An offset that was not searched for, for the final line: ``offset +0.000 s (given)``."""
    if not controls or controls.get("offset_s") is None:
        return ""
    return f"offset {controls['offset_s']:+.3f} s ({controls.get('offset_method', 'given')})"


def shake_before_after(measured: list[tuple[float, float, float]], shown: list[tuple[float, float, float]],
                       valid: list[bool], fps: float) -> dict[str, Any]:
    """The summary's ``shake_before_after``: the shake (:func:`~stabcli.intention.noise.path_shake`: the
    high-passed path's robust RMS, px and degrees) of the measured camera path and of the path the output
    shows (measured minus the correction), over the frames whose motion was measured."""
    from stabcli.intention.noise import HIGH_PASS_S, path_shake

    m, o = np.asarray(measured, dtype=np.float64).reshape(-1, 3), np.asarray(shown, dtype=np.float64).reshape(-1, 3)
    ok = np.asarray(valid, dtype=bool)
    before = path_shake(m[:, 0], m[:, 1], m[:, 2], fps, ok)
    after = path_shake(o[:, 0], o[:, 1], o[:, 2], fps, ok)
    return {"input": {"xy_px": round(before[0], 4), "angle_deg": round(before[1], 4)},
            "output": {"xy_px": round(after[0], 4), "angle_deg": round(after[1], 4)},
            "how": f"robust RMS of the path minus its {HIGH_PASS_S:.2f} s Gaussian smoothing (x and y together, "
                   f"px; roll, degrees), measured path (input) and path shown (output: measured minus the "
                   f"correction), frames whose motion was measured"}


def sync_words(controls: dict[str, Any] | None) -> str:
    """The found offset for the final line: ``offset -14.997 s by gyro (confidence 0.93, drift +21.8 ms/min)``;
    empty unless ``--controls-offset auto`` found it."""
    if not controls or "offset_confidence" not in controls:
        return ""
    source = controls.get("offset_source", "commands")
    drift = controls.get("drift_ms_per_min")
    extra = f", drift {drift:+.1f} ms/min" if drift is not None and len(controls.get("sync_windows", ())) > 1 else ""
    return (f"offset {controls['offset_s']:+.3f} s by {source} "
            f"(confidence {controls['offset_confidence']:.2f}{extra})")


def zoom_words(zoom: float, dynamic: dict[str, Any] | None = None) -> str:
    """The crop in plain words for the final line: ``zoom 1.050: 4.8 % of the width and height cropped``
    (the summary's ``crop.cropped_fraction``); a dynamic zoom's spread: ``dynamic zoom 1.004-1.050 (median
    1.021): at most 4.8 % ...``."""
    cropped = 100.0 * (1.0 - 1.0 / zoom) if zoom > 0 else 0.0
    if dynamic:
        return (f"dynamic zoom {dynamic['min']:.3f}-{dynamic['max']:.3f} (median {dynamic['median']:.3f}): at most "
                f"{cropped:.1f} % of the width and height cropped")
    if cropped < 0.05:
        return f"zoom {zoom:.3f}: nothing cropped"
    return f"zoom {zoom:.3f}: {cropped:.1f} % of the width and height cropped"


def run_warnings(controls: ControlSeries | None, video_span_s: float, frames: int,
                 fallback: dict[str, dict[str, Any]], *, offset_found: bool = False) -> list[str]:
    """What a user should hear about a finished run (the summary's ``warnings``; the CLI prints them).

    * The log's time span does not fit the video's: times in milliseconds (the
      span is about a thousand times the video's), or the log of a longer (or
      another) flight (unless ``--controls-offset auto`` found where the video lies in it), or a log
      that covers little of the video.
    * The command model was dropped (weight below 0.5) on a channel for more
      than :data:`DROPPED_WARNING_SHARE` of the frames: its commands did not
      explain the measured motion, so that channel ran as the no-input filter.
      The first suspect is the log's time offset, unless ``--controls-offset
      auto`` found it (``offset_found``): then the model or ``--map``.
    """
    out: list[str] = []
    if controls is not None and len(controls.times_us) > 1 and video_span_s > 0:
        t0, t1 = controls.times_us[0] / 1e6, controls.times_us[-1] / 1e6
        span = t1 - t0
        overlap = max(0.0, min(t1, video_span_s) - max(t0, 0.0))
        if 300.0 <= span / video_span_s <= 3000.0:
            out.append(f"the control log spans {span:.0f} s against the video's {video_span_s:.1f} s: are its times "
                       f"in milliseconds? (--map 'time=0.001*t' reads them as seconds)")
        elif span > 3.0 * video_span_s and not (offset_found and overlap >= 0.5 * video_span_s):
            out.append(f"the control log spans {span:.1f} s, the video {video_span_s:.1f} s: the log of a longer or "
                       f"another flight? Check --controls-offset (or use --controls-offset auto)")
        elif overlap < 0.5 * video_span_s:
            out.append(f"the control log covers {overlap:.1f} s of the video's {video_span_s:.1f} s "
                       f"(log {t0:.2f}-{t1:.2f} s): check --controls-offset (or use --controls-offset auto)")
    for channel, report in fallback.items():
        share = report.get("frames_below_half", 0) / max(1, frames)
        if share > DROPPED_WARNING_SHARE:
            then = ("identify the vehicle (stabcli identify) or check --map" if offset_found else
                    "check the log's time offset first (--controls-offset auto), then identify the vehicle "
                    "(stabcli identify) or check --map")
            out.append(f"the command model was dropped on channel {channel} for {100 * share:.0f} % of the flight "
                       f"(its commands did not explain the measured motion there): {then}")
    return out


def log_warnings(controls: ControlSeries | None, log_info: dict[str, Any]) -> list[str]:
    """What the log reader found wrong with the log (the summary's ``warnings``): a log cut short."""
    if controls is None or log_info.get("complete") is not False:
        return []
    end = controls.times_us[-1] / 1e6 if len(controls.times_us) else 0.0
    return [f"the control log ends early (cut short?): it stops at {end:.2f} s of the video; later frames have "
            f"no commands"]


def crop_report(config: StabilizerConfig, decisions: RunDecisions, zooms: Sequence[float] = ()) -> dict[str, Any]:
    """How the crop zoom was chosen, and the correction bounds it hides (the summary's ``crop``);
    with a dynamic zoom (``zooms``, each frame's, not all equal) also its spread."""
    comp = config.compensation
    assert decisions.bounds is not None
    bounds = decisions.bounds.value
    zoom = decisions.zoom.value
    mode = "fitted" if comp.fitted else ("fixed" if comp.border == "crop" else f"none (border {comp.border})")
    return {
        "mode": mode,
        "fit_percentile": comp.fit_percentile if comp.fitted else None,
        # The largest rotation correction allowed (--max-rotation, or its default for this horizon).
        "rotation_budget_deg": comp.rotation_budget_deg(level=decisions.horizon.value == "level"),
        "window": "project" if comp.project else "clamp",
        "zoom": round(zoom, 6),
        "zoom_how": decisions.zoom.reason,
        "cropped_fraction": round(1.0 - 1.0 / zoom, 6),
        **({"dynamic": {"window_s": comp.zoom_window_s, "min": round(min(zooms), 6),
                        "median": round(statistics.median(zooms), 6), "max": round(max(zooms), 6)}}
           if zooms and max(zooms) - min(zooms) > 1e-9 else {}),
        "bounds": {"angle_deg": round(math.degrees(bounds.angle_rad), 6), "scale": round(math.exp(bounds.log_scale), 6),
                   "x_px": round(bounds.shift_x_px, 4), "y_px": round(bounds.shift_y_px, 4)},
    }


def controls_report(controls: ControlSeries | None, log_info: dict[str, Any],
                    decisions: RunDecisions) -> dict[str, Any] | None:
    """The summary's ``controls``: the log's source, the offset and how it was found, what the reader reported."""
    if controls is None:
        return None
    offset = decisions.offset
    offset_s = 0.0 if offset is None else offset.value
    return {
        "source": controls.source, "offset_s": offset_s,
        "offset_method": "given" if offset is None else offset.reason,
        **{k: v for k, v in log_info.items() if k not in ("path", "offset_s", "offset_method")},
        **({} if offset is None else dict(offset.details)),
    }


def model_report(decisions: RunDecisions, filter_model: VehicleModel | None,
                 fallback: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The summary's ``model``: which model ran (``filter_model``) and why, its fallback, and
    ``--model auto``'s outcome."""
    model, auto = decisions.model, decisions.auto
    return {"source": model.reason if filter_model is not None or auto is not None else NO_MODEL_SOURCE,
            "fallback": fallback,
            **({"auto": auto.to_json()} if auto is not None else {}),
            **({"identified": model.value.to_json()} if auto is not None and model.value is not None else {})}


def settings_report(config: StabilizerConfig, encoder: EncoderConfig) -> dict[str, Any]:
    """The effective settings, so every output can be traced."""
    return {"stabilizer": config.to_json(), "encoder": vars(encoder)}


def versions() -> dict[str, str]:
    """Versions of stabcli and the libraries that shape its output."""
    return {
        "stabcli": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "pyav": av.__version__,
        "ffmpeg_libavcodec": ".".join(str(x) for x in av.library_versions.get("libavcodec", ())),
    }
