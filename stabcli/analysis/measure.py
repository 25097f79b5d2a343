"""The analysis pass: a video's camera path measured once, the way ``stabilize`` measures it.

:func:`measure_motion` runs the causal pipeline without commands over a whole
video and returns the measured path as a :class:`~stabcli.types.MotionTrack`
(with the commands at each frame's time and the raw log samples when a log is
given, and KLT feature tracks when asked for). ``identify``, the automatic
time sync, ``compare``, the fitted crop and the offline smoothing methods all
use it, so they see exactly the motion ``stabilize`` sees; the causal filter
replays its estimates instead of estimating the motion again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from stabcli.config import StabilizerConfig
from stabcli.errors import InputError
from stabcli.io.logs.series import ControlSeries
from stabcli.io.videoreader import VideoReader
from stabcli.motion.estimation import MotionEstimator
from stabcli.motion.rolling_shutter import ReadoutFit, corrected, readout_fit
from stabcli.stabilizer import CausalStabilizer, RecordingEstimator, ReplayEstimator
from stabcli.types import FrameResult, MotionEstimate, MotionTrack, ProgressCallback, begin_pass

#: What a replayed phase 1 is given for the picture (it does not look at it).
_NO_PICTURE = np.zeros((2, 2), dtype=np.uint8)


@dataclass(frozen=True)
class Measurement:
    """What one analysis pass gives.

    Attributes
    ----------
    track : MotionTrack
        The measured path (and commands, log samples, feature tracks).
    results : tuple of FrameResult
        The no-input pipeline's record of every frame (status, estimate, poses).
    zoom : float
        The crop zoom of the pipeline's compensation settings.
    analysis_scale : float
        Scale of the frames the features were computed on.
    seconds : float
        Wall time of the pass (decode and estimation; feature tracks excluded).
    estimates : tuple of MotionEstimate
        What the motion estimator returned for each frame, as it returned it
        (a :class:`~stabcli.stabilizer.ReplayEstimator` replays them: the
        causal filter of ``--model auto`` runs on them without estimating the
        motion again).
    nominal_dt_s : float
        The video's nominal frame interval.
    decode_error : str or None
        Where decoding stopped early (a truncated or damaged file), else None.
    rolling_shutter : ReadoutFit or None
        The rolling shutter's readout fitted on the pass, and whether the
        angles of ``estimates`` (and so the path) were corrected by it.
    """

    track: MotionTrack
    results: tuple[FrameResult, ...]
    zoom: float
    analysis_scale: float
    seconds: float
    estimates: tuple[MotionEstimate, ...] = ()
    nominal_dt_s: float = 0.0
    decode_error: str | None = None
    rolling_shutter: ReadoutFit | None = None

    def replay_estimator(self) -> ReplayEstimator:
        """A phase 1 that hands out this pass's estimates again, frame by frame."""
        return ReplayEstimator(self.estimates, self.analysis_scale)

    def with_controls(self, controls: ControlSeries) -> Measurement:
        """The same measurement with the commands of ``controls`` (e.g. after a time shift)."""
        t_us = np.array([r.timestamp_us for r in self.results], dtype=np.int64)
        commands, _ = controls.values_at(t_us)
        track = replace(self.track, commands=commands, log_times_s=controls.times_us / 1e6,
                        log_commands=np.asarray(controls.values, dtype=np.float64))
        return replace(self, track=track)


def measure_motion(
    video: Path,
    config: StabilizerConfig | None = None,
    *,
    controls: ControlSeries | None = None,
    with_tracks: bool = False,
    progress: ProgressCallback | None = None,
) -> Measurement:
    """Measure the camera path of ``video`` with the estimator and accumulation of ``stabilize``.

    Parameters
    ----------
    config : StabilizerConfig, optional
        Estimation and compensation settings (its filter is not used for the
        path; commands never are).
    controls : ControlSeries, optional
        When given, the track carries the commands held at each frame's time
        and the log's own samples (for identification and time sync).
    with_tracks : bool
        Also follow KLT feature tracks (the ``subspace`` method needs them);
        keeps every grey frame in memory.
    progress : callable, optional
        Called with 1 after each frame.

    Raises
    ------
    InputError
        When no frame can be decoded.
    """
    cfg = replace(config or StabilizerConfig(), use_controls=False)
    t0 = time.perf_counter()
    times_us: list[int] = []
    results: list[FrameResult] = []
    greys: list[NDArray[np.uint8]] = []
    with VideoReader(video) as reader:
        info = reader.info
        recorder = RecordingEstimator(MotionEstimator(cfg.estimation, info.out_width, info.out_height))
        stab = CausalStabilizer(cfg, info.out_width, info.out_height, info.nominal_dt_s, None, recorder)
        begin_pass(progress, "analysis")
        for frame in reader.frames():
            results.append(stab.step(frame.planes[0], frame.timestamp_us).result)
            times_us.append(frame.timestamp_us)
            if with_tracks:
                greys.append(frame.planes[0].copy())
            if progress is not None:
                progress(1)
        decode_error = reader.decode_error
    if not results:
        raise InputError(f"{video}: no video frames could be decoded")
    estimates = tuple(recorder.estimates)
    shutter = readout_fit(estimates, info.out_height)
    if shutter.applied:
        # The path again from the corrected estimates (no decode: phase 1 replays them).
        estimates = corrected(estimates, shutter)
        replay = ReplayEstimator(estimates, stab.analysis_scale)
        again = CausalStabilizer(cfg, info.out_width, info.out_height, info.nominal_dt_s, None, replay)
        results = [again.step(_NO_PICTURE, t).result for t in times_us]
    seconds = time.perf_counter() - t0
    t_us = np.array(times_us, dtype=np.int64)
    commands = log_times_s = log_commands = None
    if controls is not None:
        commands, _ = controls.values_at(t_us)
        log_times_s = controls.times_us / 1e6
        log_commands = np.asarray(controls.values, dtype=np.float64)
    track = MotionTrack(
        time_s=t_us / 1e6,
        poses=np.array([r.accumulated.as_array() for r in results]),
        valid=np.array([not r.status.failed for r in results], dtype=bool),
        commands=commands,
        width=info.out_width,
        height=info.out_height,
        tracks=_tracks(greys) if greys else None,
        log_times_s=log_times_s,
        log_commands=log_commands,
    )
    return Measurement(track, tuple(results), stab.zoom, stab.analysis_scale, seconds, estimates,
                       info.nominal_dt_s, decode_error, shutter)


def replayed(m: Measurement, estimates: tuple[MotionEstimate, ...], config: StabilizerConfig | None = None) -> Measurement:
    """The same pass with other estimates (fused with a gyro): the path accumulated again from them
    (no decode: phase 1 replays them)."""
    cfg = replace(config or StabilizerConfig(), use_controls=False)
    t = m.track
    again = CausalStabilizer(cfg, t.width, t.height, m.nominal_dt_s, None, ReplayEstimator(estimates, m.analysis_scale))
    results = tuple(again.step(_NO_PICTURE, r.timestamp_us).result for r in m.results)
    track = replace(t, poses=np.array([r.accumulated.as_array() for r in results]),
                    valid=np.array([not r.status.failed for r in results], dtype=bool))
    return replace(m, track=track, results=results, estimates=estimates)


def _tracks(greys: list[NDArray[np.uint8]]) -> NDArray[np.float32]:
    from stabcli.smoothers.subspace import track_features  # scipy.linalg: only for the subspace method

    return track_features(iter(greys))
