"""``--gyro``: the plan's ``fuse gyro`` step, from a gyro source to the first pass's fused estimates.

1. **Sync.** The gyro is put on the video's clock by :func:`~stabcli.intention.gyro.sync_by_gyro`:
   a camera's own gyro within +-:data:`NEAR_S` of its recorded clock, a log's within
   +-:data:`NEAR_S` of the run's offset (the command log's, given or found), any other log over
   every offset at which it meets the video.
2. **Calibration** (:func:`~stabcli.motion.gyro_fusion.calibrate`) of orientation, uptilt,
   focal length and bias on the first pass, validated on held-out blocks; a gyro that does not
   explain the image is refused, and the run goes on without it.
3. **Fusion** (:func:`~stabcli.motion.gyro_fusion.fuse`) of each frame's step; the first
   pass's path is then accumulated again from the fused estimates, as after the rolling
   shutter's correction, so every later step (noise, horizon, shake, crop, look-ahead, the
   replay) runs on it unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stabcli.analysis.measure import Measurement, replayed
from stabcli.config import StabilizerConfig
from stabcli.errors import ControlLogError
from stabcli.io.logs.gyro import GyroSource
from stabcli.motion.gyro_fusion import CHANNELS, GyroCalibration, calibrate, fuse, step_references
from stabcli.types import Status

#: How far (s) the sync searches around a clock that is already known (a camera's, or the run's offset).
NEAR_S = 0.5


@dataclass(frozen=True)
class GyroRun:
    """What ``fuse gyro`` decided: the summary's ``gyro``."""

    used: bool
    reason: str
    source: dict[str, Any] = field(default_factory=dict)
    sync: dict[str, Any] = field(default_factory=dict)
    calibration: GyroCalibration | None = None
    fusion: dict[str, Any] = field(default_factory=dict)

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = {"used": self.used, "reason": self.reason, "source": self.source, "sync": self.sync}
        if self.calibration is not None:
            out["calibration"] = self.calibration.report()
        if self.fusion:
            out["fusion"] = self.fusion
        return out


def fuse_measurement(m: Measurement, gyro: GyroSource, config: StabilizerConfig, *,
                     offset_s: float | None) -> tuple[Measurement, GyroRun]:
    """The first pass with the gyro fused in (or unchanged, with the reason, when it is refused).

    ``offset_s``: the clock already known for a log's gyro (video time = log time + offset); None
    searches every offset (another log). A camera's gyro is searched near 0.
    """
    from stabcli.intention.gyro import frame_steps, interval_means, sync_by_gyro  # scipy: only with --gyro

    track = m.track
    source = gyro.report()
    gt = gyro.series.t_us.astype(np.float64) / 1e6
    rates = gyro.series.rates
    steps, valid = frame_steps(track.poses, track.valid, track.width, track.height)
    if gyro.kind == "camera" or offset_s is not None:
        centre = 0.0 if gyro.kind == "camera" else float(offset_s or 0.0)
        window, min_conf = (centre - NEAR_S, centre + NEAR_S), 0.0
    else:
        span = float(gt[-1] - gt[0])
        window, min_conf = (-span - 1.0, float(track.time_s[-1] - track.time_s[0]) + 1.0), 0.5
    try:
        # A camera's gyro runs on the camera's clock: an offset, no drift.
        sync = sync_by_gyro(track.time_s, steps, gt, rates, window_s=window, valid=valid, source=str(gyro.path),
                            min_confidence=min_conf, drift=gyro.kind != "camera")
    except ControlLogError as exc:
        return m, GyroRun(False, f"not synced: {str(exc).split(': ', 2)[-1]}", source)
    sync_report = {"offset_s": round(sync.offset_s, 6), "drift_ms_per_min": round(sync.drift_ms_per_min, 3),
                   "correlation": round(sync.correlation, 4), "confidence": round(sync.confidence, 4),
                   "window_s": [round(window[0], 3), round(window[1], 3)], "windows": len(sync.windows)}
    t = track.time_s
    statuses = [e.status for e in m.estimates]
    ref, one = step_references(statuses)
    r0 = np.maximum(ref, 0)
    a = sync.log_time(t[r0])
    b = sync.log_time(t)
    means, covered = interval_means(gt, rates, a, b)
    covered &= ref >= 0
    dt = np.where(ref >= 0, t - t[r0], 0.0)
    measured = np.array([e.status is Status.OK and e.similarity is not None for e in m.estimates]) & one & covered
    vision = np.zeros((len(t), 3))
    for k, e in enumerate(m.estimates):
        if measured[k] and e.similarity is not None and dt[k] > 0:
            s = e.similarity
            vision[k] = (s.angle_rad / dt[k], s.tx_px / dt[k], s.ty_px / dt[k])
    mid = 0.5 * (t[r0] + t)
    cal = calibrate(mid[measured], vision[measured], means[measured])
    if not cal.accepted:
        return m, GyroRun(False, f"refused: {cal.reason}", source, sync_report, cal)
    gyro_steps = ((means - cal.bias_rad_s) @ cal.mixing.T) * dt[:, None]
    rate = gyro.rate_hz if gyro.rate_hz > 0 else 1.0
    sample_var = white_noise_variance(rates, rate)
    step_var = (dt[:, None] / rate) * (sample_var @ (cal.mixing.T ** 2))
    rel = cal.focal_se_px / cal.focal_px if math.isfinite(cal.focal_se_px) and cal.focal_px > 0 else 0.0
    step_var[:, 1:] += (rel * gyro_steps[:, 1:]) ** 2
    if math.isfinite(cal.uptilt_se_deg):
        # An uptilt error mixes the yaw (-x / f) into the roll.
        step_var[:, 0] += (math.radians(cal.uptilt_se_deg) * gyro_steps[:, 1] / cal.focal_px) ** 2
    probes = np.array([e.probe for e in m.estimates if e.probe is not None], dtype=np.float64).reshape(-1, 4)
    floor = tuple(float(np.mean(probes[:, i] ** 2) / 2.0) if len(probes) >= 3 else 0.0 for i in (0, 2, 3))
    fused = fuse(m.estimates, t, gyro_steps, step_var, covered, vision_var_floor=floor)
    out = replayed(m, fused.estimates, config)
    report = fused.report()
    report["channels_fused"] = [c for c, _, _ in CHANNELS]
    return out, GyroRun(True, "fused", source, sync_report, cal, report)


def white_noise_variance(rates: np.ndarray, rate_hz: float) -> np.ndarray:
    """Per column, the variance of a gyro's white noise per sample: the median of its power spectrum
    over the upper half of the band, times the band. A white noise (the sensor's, its rounding) is
    flat there; the motion lies below, and the motors' vibration is in narrow lines the median
    passes over (successive differences would count both as noise)."""
    from scipy.signal import welch  # scipy: only with --gyro

    x = np.asarray(rates, dtype=np.float64)
    n = x.shape[0]
    if n < 16:
        return np.asarray(0.5 * np.var(np.diff(x, axis=0), axis=0), dtype=np.float64)
    f, p = welch(x, fs=rate_hz, nperseg=min(256, n), axis=0, detrend="linear")
    band = f >= 0.25 * rate_hz
    return np.asarray(np.median(p[band], axis=0) * 0.5 * rate_hz, dtype=np.float64)


def gyro_refusal(gyro_run: GyroRun) -> str:
    """The one-line warning of a refused gyro."""
    return f"--gyro: {gyro_run.source.get('path', 'the gyro')} not used: {gyro_run.reason}"

