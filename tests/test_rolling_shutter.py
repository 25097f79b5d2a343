"""A rolling shutter's shear told apart from roll (motion/rolling_shutter.py)."""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from stabcli.analysis.measure import measure_motion
from stabcli.geometry import Similarity
from stabcli.motion.homography import axis_shear
from stabcli.motion.rolling_shutter import corrected, readout_fit
from stabcli.types import MotionEstimate, Status
from tests.videos import scene

H = 360


def _estimates(shear: np.ndarray, tx: np.ndarray, angle: np.ndarray) -> list[MotionEstimate]:
    return [MotionEstimate(Status.OK, Similarity(float(a), 0.0, float(t), 0.0), shear=float(s))
            for s, t, a in zip(shear, tx, angle)]


def test_the_shear_of_a_homography_is_the_angle_between_its_axes() -> None:
    k = 0.02
    shear = np.array([[1.0, k, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # x' = x + k y: the rows slide
    assert abs(axis_shear(shear, 640, 360) + math.atan(k)) < 1e-12
    c, s = math.cos(0.1), math.sin(0.1)
    rotation = np.array([[c, -s, 5.0], [s, c, -3.0], [0.0, 0.0, 1.0]])
    assert abs(axis_shear(rotation, 640, 360)) < 1e-12


def test_a_readout_is_found_where_the_shear_follows_the_pan_speed_and_only_there() -> None:
    rng = np.random.default_rng(0)
    tx = np.cumsum(rng.normal(0, 4.0, 300))  # a pan whose speed changes from frame to frame
    change = np.r_[0.0, np.diff(tx)] / H
    noise = rng.normal(0, 0.002, 300)
    fit = readout_fit(_estimates(-0.7 * change + noise, tx, np.zeros(300)), H)
    assert fit.applied and abs(fit.readout + 0.7) < 0.05
    none = readout_fit(_estimates(noise, tx, np.zeros(300)), H)  # a global shutter: shear is noise only
    assert not none.applied and abs(none.t) < 5


def test_the_correction_takes_the_angle_of_the_horizontal_axis() -> None:
    rng = np.random.default_rng(1)
    tx = np.cumsum(rng.normal(0, 4.0, 200))
    change = np.r_[0.0, np.diff(tx)] / H
    shear = -0.7 * change
    true_roll = rng.normal(0, 0.001, 200)
    measured = true_roll + 0.5 * shear  # eq. 5: the mean of the two axes' angles holds half the shear
    est = _estimates(shear, tx, measured)
    fit = readout_fit(est, H)
    out = corrected(est, fit)
    angles = np.array([e.similarity.angle_rad for e in out])  # type: ignore[union-attr]
    assert np.max(np.abs(angles[1:] - true_roll[1:])) < 1e-9
    assert np.max(np.abs(measured[1:] - true_roll[1:])) > 1e-3


def _rolling_shutter_clip(path: Path, readout: float, n: int = 60, width: int = 320, height: int = 180) -> None:
    """A pan that speeds up and slows down, each row read ``readout`` frame intervals x row/height later;
    no roll at all."""
    big = scene(width, height)
    t = np.arange(n)
    x = 8.0 + 0.5 * (width * 0.2) * (1 - np.cos(2 * np.pi * t / 30))  # speed changes sign every 15 frames
    speed = np.gradient(x)
    rows = np.arange(height, dtype=np.float32)[:, None]
    cols = np.arange(width, dtype=np.float32)[None, :]
    tb = Fraction(1, 1000)
    with av.open(str(path), "w") as out:
        vs = out.add_stream("libx264", rate=25)
        vs.width, vs.height, vs.pix_fmt = width, height, "yuv420p"
        vs.time_base = vs.codec_context.time_base = tb
        vs.options = {"crf": "16", "preset": "ultrafast"}
        for k in range(n):
            shift = x[k] + readout * speed[k] * rows / height
            map_x = np.broadcast_to(cols + shift, (height, width)).astype(np.float32)
            map_y = np.broadcast_to(rows + 0.1 * height, (height, width)).astype(np.float32)
            img = cv2.remap(big, map_x, map_y, cv2.INTER_LINEAR)
            frame = av.VideoFrame.from_ndarray(img, format="bgr24")
            frame.pts, frame.time_base = int(k * 40), tb
            for packet in vs.encode(frame):
                out.mux(packet)
        for packet in vs.encode(None):
            out.mux(packet)


def test_a_rolling_shutter_pan_is_not_measured_as_roll(tmp_path: Path) -> None:
    video = tmp_path / "rs.mp4"
    _rolling_shutter_clip(video, readout=0.8)
    m = measure_motion(video)
    assert m.rolling_shutter is not None and m.rolling_shutter.applied, m.rolling_shutter
    roll = np.degrees(m.track.poses[:, 0])
    # Without the correction eq. 5 reads half the shear as roll (measured: well above this bound).
    assert np.max(np.abs(roll)) < 0.1, np.max(np.abs(roll))
    still = tmp_path / "gs.mp4"
    _rolling_shutter_clip(still, readout=0.0)
    assert not measure_motion(still).rolling_shutter.applied  # type: ignore[union-attr]


def test_a_noise_free_readout_is_found_with_a_finite_t() -> None:
    tx = 40.0 * np.sin(np.arange(100) / 5.0)  # speeds in whole pixels: the shear follows them exactly
    change = np.r_[0.0, np.diff(tx)] / H
    est = [MotionEstimate(Status.OK, Similarity(0.0, 0.0, float(t), 0.0), shear=float(s))
           for s, t in zip(-0.5 * change, tx)]
    fit = readout_fit(est, H)
    assert fit.applied and math.isfinite(fit.t) and fit.t < -5


def test_the_synthetic_rolling_shutter_is_found_and_a_global_shutter_is_not(tmp_path: Path) -> None:
    from stabcli.synth.config import SynthConfig
    from stabcli.synth.flight import synthesize

    found = {}
    for readout in (0.0, 0.6):
        out = tmp_path / f"r{readout}"
        synthesize(out, SynthConfig(seconds=5, width=320, height=180, seed=3, readout=readout))
        found[readout] = measure_motion(out / "flight.mp4").rolling_shutter
    assert found[0.0] is not None and not found[0.0].applied
    rs = found[0.6]
    assert rs is not None and rs.applied and abs(rs.t) >= 5
    # The fit's slope is about 0.58 of the readout on these flights (its speed change is a backward
    # difference, the shear follows the central one): found, not measured exactly.
    assert 0.2 * 0.6 < abs(rs.readout) < 1.2 * 0.6
