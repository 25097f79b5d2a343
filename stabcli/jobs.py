"""One stabilization job end to end: files in, files out, a summary back.

This is the only place where the pipeline meets the file system: it opens the
video and the control log, streams frames through :class:`CausalStabilizer`,
writes the stabilized video, the side-by-side comparison, the params CSV and
the summary JSON, each under a temporary name in the output folder, and
renames them all only when everything succeeded.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np

from stabcli import __version__
from stabcli.config import EncoderConfig, StabilizerConfig
from stabcli.io.logs.series import ControlSeries
from stabcli.errors import InputError, OutputError
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from stabcli.intention.identify import FlightLog
from stabcli.stabilizer import CausalStabilizer, StepOutput
from stabcli.io.records import ParamsWriter
from stabcli.types import Status
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.video import DecodedFrame, Planes, VideoReader, VideoWriter, clean_stale_temporaries, temporary_path
from stabcli.compensation.warping import warp_yuv420

logger = logging.getLogger(__name__)

ProgressCallback = Callable[[int], None]


@dataclass(frozen=True)
class OutputPaths:
    """Final output names for one input (``<stem>.*`` in the output folder)."""

    stabilized: Path
    side_by_side: Path
    params: Path
    summary: Path

    @classmethod
    def for_input(cls, video: Path, output_dir: Path) -> OutputPaths:
        stem = video.stem
        return cls(
            output_dir / f"{stem}.stabilized.mp4",
            output_dir / f"{stem}.side_by_side.mp4",
            output_dir / f"{stem}.params.csv",
            output_dir / f"{stem}.summary.json",
        )

    def all(self) -> list[Path]:
        return [self.stabilized, self.side_by_side, self.params, self.summary]


@dataclass(frozen=True)
class StabilizeJob:
    """Everything one run needs."""

    video: Path
    output_dir: Path
    config: StabilizerConfig = field(default_factory=StabilizerConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    controls: ControlSeries | None = None
    model: VehicleModel | None = None
    model_source: str = "none"
    controls_offset_s: float = 0.0
    controls_info: dict[str, Any] = field(default_factory=dict)
    #: Smoothing method (registry of :mod:`stabcli.smoothers.all`). The Kalman
    #: filters run streaming; the others read the whole motion first.
    method: str = "kalman-control"


STREAMING_METHODS = ("kalman-control", "kalman")


class _OfflinePlan:
    """Replays a two-pass result with the interface of :class:`CausalStabilizer`.

    Pass 1 measures the motion (the same estimator, no commands), the chosen
    smoother turns the whole path into the intended path, and the bounded
    corrections are stored; pass 2 (the normal encoding loop) calls
    :meth:`step` frame by frame and gets the precomputed outputs.
    """

    def __init__(self, job: StabilizeJob, width: int, height: int, nominal_dt_s: float) -> None:
        from dataclasses import replace

        from stabcli.evaluate.compare import corrections_for
        from stabcli.smoothers.all import MotionTrack, make_smoother, track_features

        cfg = StabilizerConfig(estimation=job.config.estimation, filter=job.config.filter,
                               compensation=job.config.compensation, on_failure=job.config.on_failure,
                               use_controls=False)
        stab = CausalStabilizer(cfg, width, height, nominal_dt_s, None)
        results, cmds, greys = [], [], []
        smoother = make_smoother(job.method, **_smoother_options(job))
        with VideoReader(job.video) as reader:
            for frame in reader.frames():
                results.append(stab.step(frame.planes[0], frame.timestamp_us).result)
                if job.controls is not None:
                    cmds.append(job.controls.at(frame.timestamp_us).command.as_array())
                if smoother.needs_tracks:
                    greys.append(frame.planes[0].copy())
        if not results:
            raise InputError(f"{job.video}: no video frames could be decoded")
        if smoother.needs_commands and job.controls is None:
            from stabcli.errors import ConfigError

            raise ConfigError(f"method {job.method} needs --controls")
        track = MotionTrack(
            time_s=np.array([r.timestamp_us / 1e6 for r in results]),
            poses=np.array([r.accumulated.as_array() for r in results]),
            valid=np.array([not r.status.failed for r in results], dtype=bool),
            commands=np.array(cmds) if cmds else None, width=width, height=height,
            tracks=track_features(iter(greys)) if greys else None,
        )
        intended = smoother.smooth(track)
        corrections = corrections_for(track, intended, job.config.compensation)
        from stabcli.motion.geometry import Similarity as _S
        from stabcli.compensation.warping import output_matrix

        self.zoom = stab.zoom
        self.estimator = stab.estimator
        self.intention = stab.intention
        self.model = None
        self.latency_frames = smoother.latency_at(track.fps)
        self.causal = smoother.causal
        self._outputs = []
        for r, it, c in zip(results, intended, corrections):
            corr = _S.from_array(c)
            res = replace(r, intended=_S.from_array(it), correction=corr, control_weight={})
            self._outputs.append(StepOutput(res, output_matrix(corr, width, height, self.zoom)))
        self._k = 0

    def step(self, grey: Any, timestamp_us: int, command: Any = None, command_in_log: bool = True) -> StepOutput:
        if self._k >= len(self._outputs):
            raise InputError("the video decoded differently on the second pass")
        out = self._outputs[self._k]
        self._k += 1
        return replace_command(out, command, command_in_log)


def replace_command(out: StepOutput, command: Any, in_log: bool) -> StepOutput:
    """The pass-2 output with the command actually looked up for the frame."""
    from dataclasses import replace

    cmd = np.zeros(4) if command is None else np.asarray(command, dtype=np.float64)
    return StepOutput(replace(out.result, command=cmd.copy(), command_in_log=in_log), out.matrix)


def _smoother_options(job: StabilizeJob) -> dict[str, Any]:
    if job.method == "l1-optimal":
        return {"compensation": job.config.compensation, "budget": job.config.compensation.knee}
    if job.method == "kalman-control":
        return {"model": job.model, "config": job.config.filter}
    if job.method == "kalman":
        return {"config": job.config.filter}
    return {}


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


def side_by_side_planes(original: Planes, stabilized: Planes, scale: float) -> Planes:
    """``original | stabilized`` at ``scale`` each, labelled, as yuv420p planes."""
    h, w = original[0].shape
    hw = max(2, int(round(w * scale / 2)) * 2)
    hh = max(2, int(round(h * scale / 2)) * 2)
    halves = []
    for planes, label in ((original, "original"), (stabilized, "stabilized")):
        y = cv2.resize(planes[0], (hw, hh), interpolation=cv2.INTER_AREA)
        u = cv2.resize(planes[1], (hw // 2, hh // 2), interpolation=cv2.INTER_AREA)
        v = cv2.resize(planes[2], (hw // 2, hh // 2), interpolation=cv2.INTER_AREA)
        font_scale = max(0.35, hh / 600)
        thick = max(1, int(round(font_scale * 2)))
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, font_scale, thick)
        pad = max(2, th // 3)
        x1, y1 = min(hw, tw + 2 * pad), min(hh, th + base + 2 * pad)
        y[:y1, :x1] = 16
        u[: (y1 + 1) // 2, : (x1 + 1) // 2] = 128
        v[: (y1 + 1) // 2, : (x1 + 1) // 2] = 128
        cv2.putText(y, label, (pad, pad + th), cv2.FONT_HERSHEY_SIMPLEX, font_scale, 235, thick, cv2.LINE_AA)
        halves.append((y, u, v))
    return (
        np.hstack([halves[0][0], halves[1][0]]),
        np.hstack([halves[0][1], halves[1][1]]),
        np.hstack([halves[0][2], halves[1][2]]),
    )


class _EncodeThread:
    """Encodes and muxes in a background thread while the next frame is analysed.

    PyAV releases the GIL while encoding, so analysis (OpenCV, also GIL-free)
    and encoding overlap. The queue is bounded: memory does not grow with the
    video. The container is touched only by this thread (video and audio), and
    the first exception raised here is re-raised in the caller.
    """

    def __init__(self, work: Callable[..., None], maxsize: int = 4) -> None:
        self._work = work
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(maxsize=maxsize)
        self.error: BaseException | None = None
        self.busy_s = 0.0
        self._thread = threading.Thread(target=self._loop, name="stabcli-encode", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self.error is not None:
                continue  # drain after a failure
            t = time.perf_counter()
            try:
                self._work(*item)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                self.error = exc
            self.busy_s += time.perf_counter() - t

    def put(self, *item: Any) -> None:
        if self.error is not None:
            raise self.error
        self._queue.put(item)

    def close(self) -> None:
        """Wait for the queued work; re-raise its first error."""
        self._queue.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error


def check_outputs(job: StabilizeJob, paths: OutputPaths) -> None:
    """Refuse jobs that would overwrite the input or cannot write."""
    src = job.video.resolve()
    for p in paths.all():
        if p.resolve() == src:
            raise OutputError(f"{p}: output would overwrite the input video")
    out = job.output_dir
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: output folder is a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create output folder ({exc.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(f"{out}: output folder is not writable")


def stabilize_file(job: StabilizeJob, progress: ProgressCallback | None = None) -> dict[str, Any]:
    """Run one job; returns the summary (also written as ``<stem>.summary.json``).

    Raises
    ------
    StabcliError
        On broken input or output; no file is left under a final name.
    KeyboardInterrupt
        Re-raised after the temporaries were removed.
    """
    paths = OutputPaths.for_input(job.video, job.output_dir)
    check_outputs(job, paths)
    clean_stale_temporaries(job.output_dir)
    t_start = time.perf_counter()
    enc = job.encoder
    tmp_params = temporary_path(paths.params)
    tmp_summary = temporary_path(paths.summary)
    writers: list[VideoWriter] = []
    timings = {"decode_s": 0.0, "analysis_s": 0.0, "warp_s": 0.0, "encode_s": 0.0, "side_by_side_s": 0.0}
    statuses: Counter[str] = Counter()
    outside_log = 0
    bounded = 0
    n = 0
    try:
        with VideoReader(job.video) as reader:
            info = reader.info
            w, h = info.out_width, info.out_height
            if job.method in STREAMING_METHODS:
                cfg = job.config if job.method == "kalman-control" else StabilizerConfig(
                    estimation=job.config.estimation, filter=job.config.filter,
                    compensation=job.config.compensation, on_failure=job.config.on_failure, use_controls=False)
                stab: Any = CausalStabilizer(cfg, w, h, info.nominal_dt_s, job.model)
            else:
                stab = _OfflinePlan(job, w, h, info.nominal_dt_s)
            meta = {"comment": f"stabilized by stabcli {__version__}"}
            main = VideoWriter(paths.stabilized, w, h, info.time_base, info.rate, enc.codec, enc.crf, enc.preset,
                               audio_template=reader.audio, metadata=meta, rotation_deg=info.rotation_deg)
            writers.append(main)
            sbs = None
            if enc.side_by_side:
                sw = max(2, int(round(w * enc.side_by_side_scale / 2)) * 2) * 2
                sh = max(2, int(round(h * enc.side_by_side_scale / 2)) * 2)
                sbs = VideoWriter(paths.side_by_side, sw, sh, info.time_base, info.rate, enc.codec, enc.crf,
                                  "veryfast", audio_template=None, metadata=meta, rotation_deg=info.rotation_deg)
                writers.append(sbs)
            sbs_scale = enc.side_by_side_scale

            def encode(kind: str, payload: Any, original: Planes | None = None, pts: int = 0) -> None:
                if kind == "audio":
                    main.mux_audio(payload)
                    return
                t = time.perf_counter()
                main.write(payload, pts)
                t2 = time.perf_counter()
                timings["encode_s"] += t2 - t
                if sbs is not None and original is not None:
                    sbs.write(side_by_side_planes(original, payload, sbs_scale), pts)
                    timings["side_by_side_s"] += time.perf_counter() - t2

            encoder = _EncodeThread(encode)
            try:
                with tmp_params.open("w", newline="", encoding="utf-8") as fh:
                    params = ParamsWriter(fh, {
                    "controls_offset_s": "" if job.controls is None else f"{job.controls_offset_s:.6f}",
                    "offset_method": "" if job.controls is None else
                    str(job.controls_info.get("offset_method", "given")).split(" ")[0],
                })
                    t0 = time.perf_counter()
                    for item in reader.items(audio=True):
                        if not isinstance(item, DecodedFrame):
                            encoder.put("audio", item)
                            continue
                        t1 = time.perf_counter()
                        timings["decode_s"] += t1 - t0
                        if job.controls is not None:
                            sample = job.controls.at(item.timestamp_us)
                            cmd = sample.command.as_array()
                            in_log = sample.in_log
                        else:
                            cmd, in_log = np.zeros(4), False
                        out = stab.step(item.planes[0], item.timestamp_us, cmd, in_log)
                        t2 = time.perf_counter()
                        warped = warp_yuv420(item.planes, out.matrix, job.config.compensation.border)
                        t3 = time.perf_counter()
                        encoder.put("video", warped, item.planes if sbs is not None else None, item.pts)
                        params.write(out.result)
                        timings["analysis_s"] += t2 - t1
                        timings["warp_s"] += t3 - t2
                        r = out.result
                        statuses[r.status.value] += 1
                        outside_log += int(job.controls is not None and not r.command_in_log)
                        bounded += int(r.bounded)
                        n += 1
                        if progress is not None:
                            progress(1)
                        t0 = time.perf_counter()
            finally:
                encoder.close()
            if n == 0:
                raise InputError(f"{job.video}: no video frames could be decoded"
                                 + (f" ({reader.decode_error})" if reader.decode_error else ""))
            for wr in writers:
                wr.finish()
            decode_error = reader.decode_error
            pts_note = ("rebuilt from the frame rate (AVI has no presentation times)" if reader.synthesize_pts
                        else f"{reader.pts_repaired} repaired" if reader.pts_repaired else "from the container")
        failed = sum(c for s, c in statuses.items() if Status(s).failed)
        intention = stab.intention
        fallback = {
            ch: {
                "final_weight": round(intention.weight[ch], 4),
                "frames_below_half": intention.frames_dropped[ch],
                "first_frame_below_half": intention.first_drop_frame[ch],
            }
            for ch in intention.weight
        }
        summary: dict[str, Any] = {
            "input": str(job.video),
            "outputs": {
                "stabilized": str(paths.stabilized),
                "side_by_side": str(paths.side_by_side) if enc.side_by_side else None,
                "params": str(paths.params),
                "summary": str(paths.summary),
            },
            "complete": decode_error is None,
            "decode_error": decode_error,
            "video": {
                "width": info.width, "height": info.height, "output_width": w, "output_height": h,
                "codec": info.codec, "pix_fmt": info.pix_fmt, "output_pix_fmt": "yuv420p",
                "time_base": str(info.time_base), "average_rate": str(info.rate),
                "frames_in_container": info.frames, "audio": main.audio_note if info.has_audio else "none in input",
                "timestamps": pts_note,
                "display_rotation_deg": info.rotation_deg,
            },
            "frames": {
                "total": n, "failed": failed, "by_status": dict(sorted(statuses.items())),
                "bounded_by_crop_budget": bounded,
                "commands_outside_log": outside_log if job.controls is not None else None,
            },
            "controls": None if job.controls is None else {
                "source": job.controls.source, "offset_s": job.controls_offset_s, "offset_method": "given",
                **{k: v for k, v in job.controls_info.items() if k not in ("path", "offset_s")},
            },
            "model": {"source": job.model_source if stab.model is not None else "none (no-input filter)",
                      "fallback": fallback},
            "method": job.method,
            "crop_factor": round(stab.zoom, 6),
            "analysis_scale": round(stab.estimator.scale, 6),
            "settings": {"stabilizer": job.config.to_json(), "encoder": vars(enc)},
            "versions": versions(),
            "timings": {k: round(v, 3) for k, v in timings.items()} | {
                "total_s": round(time.perf_counter() - t_start, 3),
                "frames_per_s": round(n / max(1e-9, time.perf_counter() - t_start), 2),
            },
        }
        tmp_summary.write_text(json.dumps(summary, indent=2, default=str) + "\n", encoding="utf-8")
        # Everything is written: publish all outputs.
        for wr in writers:
            wr.commit()
        os.replace(tmp_params, paths.params)
        os.replace(tmp_summary, paths.summary)
        if not enc.side_by_side:
            paths.side_by_side.unlink(missing_ok=True)
        return summary
    except OSError as exc:
        for wr in writers:
            wr.abort()
        tmp_params.unlink(missing_ok=True)
        tmp_summary.unlink(missing_ok=True)
        raise OutputError(f"{job.output_dir}: cannot write the outputs ({exc.strerror or exc})") from None
    except BaseException:
        for wr in writers:
            wr.abort()
        tmp_params.unlink(missing_ok=True)
        tmp_summary.unlink(missing_ok=True)
        raise


@dataclass(frozen=True)
class MeasuredPath:
    """The camera path of a video as ``stabilize`` measures it (no commands used).

    Attributes
    ----------
    time_s : array, shape (n,)
    poses : array, shape (n, 4)
        Accumulated pose ``[angle_rad, log_scale, tx_px, ty_px]`` per frame.
    valid : array of bool, shape (n,)
        False where the motion estimation failed.
    width, height : int
        Analysis/output frame size.
    rate : float
        Nominal frame rate of the container.
    """

    time_s: np.ndarray
    poses: np.ndarray
    valid: np.ndarray
    width: int
    height: int
    rate: float


def measure_path(
    video: Path,
    config: StabilizerConfig | None = None,
    on_frame: Callable[[DecodedFrame], None] | None = None,
) -> MeasuredPath:
    """One analysis pass with the same estimator and accumulation as ``stabilize``
    (used by identify, the automatic time sync and compare); ``on_frame`` sees
    every decoded frame (progress, keeping frames for tracks)."""
    cfg = config or StabilizerConfig()
    cfg = StabilizerConfig(estimation=cfg.estimation, filter=cfg.filter, compensation=cfg.compensation,
                           on_failure=cfg.on_failure, use_controls=False)
    times, poses, valid = [], [], []
    with VideoReader(video) as reader:
        info = reader.info
        stab = CausalStabilizer(cfg, info.out_width, info.out_height, info.nominal_dt_s, None)
        for frame in reader.frames():
            r = stab.step(frame.planes[0], frame.timestamp_us).result
            times.append(frame.timestamp_us / 1e6)
            poses.append(r.accumulated.as_array())
            valid.append(not r.status.failed)
            if on_frame is not None:
                on_frame(frame)
    if not times:
        raise InputError(f"{video}: no video frames could be decoded")
    return MeasuredPath(np.array(times), np.array(poses), np.array(valid, dtype=bool), info.out_width,
                        info.out_height, float(info.rate))


def measure_flight(
    video: Path,
    controls: ControlSeries,
    config: StabilizerConfig | None = None,
    progress: ProgressCallback | None = None,
) -> "FlightLog":
    """The measured path and the commands, for :mod:`stabcli.intention.identify` and :mod:`stabcli.intention.sync`."""
    from stabcli.intention.identify import FlightLog

    path = measure_path(video, config, None if progress is None else (lambda _frame: progress(1)))
    t = path.time_s
    fps = float(1.0 / np.median(np.diff(t))) if len(t) > 1 else path.rate
    return FlightLog(
        time_s=t, poses=path.poses, valid=path.valid, width=path.width, height=path.height,
        fps=fps, command_times_s=controls.times_us / 1e6, commands=np.asarray(controls.values, dtype=np.float64),
    )
