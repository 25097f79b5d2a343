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
from typing import Any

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
        shown = _image_orientation(parser.telemetry(human_readable=False))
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
    if shown is not None:
        # The camera stabilised its pixels (its image orientation moves against the body): what the
        # pixels show is the camera's orientation composed with the image's, not the raw gyro.
        return GyroSource(GyroSeries(shown[0], shown[1], "camera", "CORI x IORI"), path, "camera",
                          f"{name} camera x image orientation (CORI x IORI)")
    return GyroSource(GyroSeries(t_us, np.ascontiguousarray(rates), "camera", "telemetry-parser normalized_imu"),
                      path, "camera", f"{name} gyro")


def _quaternions(tag: dict[str, Any]) -> tuple[float, npt.NDArray[np.float64]] | None:
    """One block's start (us) and its quaternions (w, x, y, z)."""
    data, start = tag.get("Data"), tag.get("TimestampUs")
    if not isinstance(data, list) or not data or start is None:
        return None
    return float(start), np.array([[d["w"], d["x"], d["y"], d["z"]] for d in data], dtype=np.float64)


def _image_orientation(blocks: list[dict[str, Any]]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]] | None:
    """The rotation rates of what a GoPro's pixels show: its camera orientation (CORI) composed with
    its image orientation (IORI, the in-camera stabilisation), from telemetry-parser's tags; None
    without both. Each block's samples are spread evenly to the next block's start."""
    from scipy.spatial.transform import Rotation  # scipy: only for such a camera

    starts, cam, img = [], [], []
    for blk in blocks:
        c, i = blk.get("CameraOrientation"), blk.get("ImageOrientation")
        if not isinstance(c, dict) or not isinstance(i, dict):
            continue
        qc, qi = _quaternions(c), _quaternions(i)
        if qc is None or qi is None or len(qc[1]) != len(qi[1]):
            continue
        starts.append(qc[0])
        cam.append(qc[1])
        img.append(qi[1])
    if len(starts) < 2 or sum(len(c) for c in cam) < MIN_SAMPLES:
        return None
    times = []
    for k, (start, q) in enumerate(zip(starts, cam)):
        end = starts[k + 1] if k + 1 < len(starts) else start + (starts[k] - starts[k - 1]) * len(q) / len(cam[k - 1])
        times.append(start + (end - start) * np.arange(len(q)) / len(q))
    t = np.concatenate(times)
    qc_all, qi_all = np.concatenate(cam), np.concatenate(img)
    ok = np.linalg.norm(qc_all, axis=1) > 0
    ok &= np.linalg.norm(qi_all, axis=1) > 0
    t, qc_all, qi_all = t[ok], qc_all[ok], qi_all[ok]
    shown = Rotation.from_quat(qc_all[:, [1, 2, 3, 0]]) * Rotation.from_quat(qi_all[:, [1, 2, 3, 0]])
    steps = (shown[:-1].inv() * shown[1:]).as_rotvec()
    dt = np.diff(t) / 1e6
    keep = dt > 0
    rates = steps[keep] / dt[keep, None]
    mid = 0.5 * (t[:-1] + t[1:])[keep]
    t_us, inc = _increasing(np.round(mid).astype(np.int64))
    return t_us, np.ascontiguousarray(rates[inc])


def _increasing(t_us: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Drop samples that do not advance the clock (repeated timestamps across payloads)."""
    keep = np.ones(t_us.shape[0], dtype=bool)
    keep[1:] = t_us[1:] > np.maximum.accumulate(t_us)[:-1]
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
