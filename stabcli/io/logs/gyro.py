"""A gyro for ``--gyro``: a camera's own (GoPro GPMF, DJI, Insta360, Sony: telemetry-parser) or a log's.

:func:`read_camera_gyro` reads the gyro a camera records in its video file
(telemetry-parser's ``normalized_imu``: deg/s, milliseconds from the video's
start); :func:`read_gyro` reads a ``--gyro FILE``: a camera's file, or a
flight-controller log whose gyro :func:`~stabcli.io.logs.reader.read_controls_and_gyro`
reads (Betaflight/INAV blackbox, PX4 ULog, ArduPilot dataflash, their CSVs).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from stabcli.errors import ControlLogError
from stabcli.io.logs.series import GyroSeries

#: Fewest samples a gyro needs to be used.
MIN_SAMPLES = 50


@dataclass(frozen=True)
class GyroSource:
    """A gyro and where it came from.

    Attributes
    ----------
    series : GyroSeries
        Times on the source's own clock (us), rates in rad/s in the source's axes.
    path : Path
    kind : str
        ``"camera"`` (recorded by the camera in the video file, on the video's clock up to a small
        offset) or ``"log"`` (a flight controller's, on its own clock).
    description : str
        E.g. ``"GoPro HERO7 Black GPMF gyro"``.
    """

    series: GyroSeries
    path: Path
    kind: str
    description: str

    @property
    def rate_hz(self) -> float:
        t = self.series.t_us
        return float((len(t) - 1) / ((t[-1] - t[0]) / 1e6)) if len(t) > 1 and t[-1] > t[0] else 0.0

    def report(self) -> dict[str, object]:
        s = self.series
        return {"path": str(self.path), "kind": self.kind, "source": self.description, "axes": s.frame,
                "samples": int(len(s.t_us)), "rate_hz": round(self.rate_hz, 1)}


def read_camera_gyro(path: Path) -> GyroSource | None:
    """The gyro a camera recorded in ``path`` (None: the file holds none, or telemetry-parser is missing).

    Raises
    ------
    ControlLogError
        The file has camera telemetry but its gyro cannot be read (too few samples, damaged).
    """
    try:
        import telemetry_parser
    except ImportError:  # wheels for CPython 3.10-3.12 only
        return None
    try:
        parser = telemetry_parser.Parser(str(path))
        if not parser.camera:
            return None
        imu = parser.normalized_imu()
    except MemoryError:
        raise
    except BaseException as exc:  # unsupported files raise OSError; the Rust library's panics are BaseException
        if isinstance(exc, (KeyboardInterrupt, SystemExit, GeneratorExit)):
            raise
        return None
    rows = [(s["timestamp_ms"], *s["gyro"]) for s in imu if s.get("gyro") is not None]
    if len(rows) < MIN_SAMPLES:
        raise ControlLogError(f"{path}: its {parser.camera} telemetry has {len(rows)} gyro samples "
                              f"(needs {MIN_SAMPLES})")
    table = np.asarray(rows, dtype=np.float64)
    t_us, keep = _increasing(np.round(table[:, 0] * 1000.0).astype(np.int64))
    rates = np.radians(table[keep, 1:4])
    if not np.all(np.isfinite(rates)):
        raise ControlLogError(f"{path}: its {parser.camera} gyro holds non-finite samples")
    name = f"{parser.camera} {parser.model}".strip() if parser.model else str(parser.camera)
    return GyroSource(GyroSeries(t_us, np.ascontiguousarray(rates), "camera", "telemetry-parser normalized_imu"),
                      path, "camera", f"{name} gyro")


def _increasing(t_us: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Drop samples that do not advance the clock (repeated timestamps across payloads)."""
    keep = np.ones(t_us.shape[0], dtype=bool)
    last = None
    for i, v in enumerate(t_us):
        if last is not None and v <= last:
            keep[i] = False
        else:
            last = v
    return t_us[keep], keep


def read_gyro(path: Path) -> GyroSource:
    """``--gyro FILE``: a camera's video or telemetry file, else a flight-controller log with a gyro.

    Raises
    ------
    ControlLogError
        Neither holds a gyro (the message names the file).
    """
    cam = read_camera_gyro(path)
    if cam is not None:
        return cam
    from stabcli.io.logs.reader import read_controls_and_gyro  # the log readers: only for a log

    try:
        _, _, gyro = read_controls_and_gyro(path)
    except ControlLogError as exc:
        raise ControlLogError(f"{path}: no gyro read: it is no camera file telemetry-parser knows, and as a log: "
                              f"{exc}") from None
    if gyro is None or len(gyro.t_us) < MIN_SAMPLES:
        raise ControlLogError(f"{path}: the log holds no gyro (gyroADC, sensor_combined, IMU)")
    return GyroSource(gyro, path, "log", gyro.source)
