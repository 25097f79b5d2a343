"""One job, files in and files out: the plan's second stage, the encoding loop, the writers, publishing.

:func:`stabilize_file` checks the outputs, takes the output folder's lock,
runs the plan's second stage (:data:`~stabcli.analysis.plan.RUN_STEPS`:
tune noise, choose horizon, fit crop, replay), streams the frames through the
stepper, and writes the stabilized video, the side-by-side comparison, the
params CSV and the summary JSON, each under a temporary name in the output
folder, renaming them all only when everything succeeded.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from stabcli import __version__
from stabcli.analysis.decisions import FrameStepper, RunDecisions
from stabcli.analysis.plan import finish
from stabcli.compensation.compositing import side_by_side_planes, side_by_side_size
from stabcli.compensation.warping import warp_yuv420
from stabcli.config import EncoderConfig
from stabcli.errors import InputError, OutputError
from stabcli.io.containers import (
    check_encoder,
    choose_data_streams,
    container_metadata,
    encoder_options,
    output_pix_fmt,
    pix_fmt_depth,
    stream_metadata,
)
from stabcli.io.files import (
    clean_stale_temporaries,
    describe_os_error,
    folder_lock,
    make_folder,
    publish,
    refuse_special,
    temporary_path,
    text_output,
)
from stabcli.io.records import ParamsWriter, read_params_csv, read_params_poses
from stabcli.io.reports import write_json
from stabcli.io.threads import THREADS, EncodeThread, prefetched
from stabcli.io.videoreader import DecodedFrame, VideoInfo, VideoReader
from stabcli.io.videowriter import Passthrough, VideoWriter, copy_packet
from stabcli.jobs.prepare import refuse_overwriting_inputs
from stabcli.jobs.settings import OutputPaths, StabilizeJob
from stabcli.jobs.summary import (
    FrameCounts,
    Summary,
    controls_report,
    crop_report,
    log_warnings,
    model_report,
    run_warnings,
    settings_report,
    shake_before_after,
    versions,
)
from stabcli.types import Planes, ProgressCallback, Status, begin_pass


def check_outputs(job: StabilizeJob, paths: OutputPaths) -> None:
    """Refuse jobs that would overwrite an input, cannot write, or find a non-file at an output's name."""
    written = paths.written(job.encoder.side_by_side, job.plot)
    refuse_overwriting_inputs(written, list(job.inputs))
    refuse_special(written)
    out = job.output_dir
    make_folder(out)
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(f"{out}: output folder is not writable")


@dataclass
class _Tally:
    """Per-frame counts and stage timings of one run."""

    statuses: Counter[str] = field(default_factory=Counter)
    outside_log: int = 0
    bounded: int = 0
    frames: int = 0
    #: Each frame's crop zoom (a dynamic zoom's spread goes to the summary).
    zooms: list[float] = field(default_factory=list)
    #: Each frame's measured path and the path shown (measured minus the correction): x, y px, angle deg;
    #: and whether its motion was measured (the final line's shake before and after).
    measured: list[tuple[float, float, float]] = field(default_factory=list)
    shown: list[tuple[float, float, float]] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)
    last_us: int = 0
    timings: dict[str, float] = field(default_factory=lambda: {
        "decode_s": 0.0, "analysis_s": 0.0, "warp_s": 0.0, "encode_s": 0.0, "side_by_side_s": 0.0})


@dataclass(frozen=True)
class VideoFormats:
    """The pixel format of the stabilized video and the size and pixel format of the side-by-side one
    (None: not written): what the writers use and what :func:`encoder_problem` tries first."""

    pix_fmt: str
    side_by_side: tuple[int, int, str] | None


def video_formats(enc: EncoderConfig, info: VideoInfo) -> VideoFormats:
    """The formats of a job's videos for its input (``ValueError``: a ``--pix-fmt`` the encoder cannot take)."""
    pix_fmt = output_pix_fmt(enc.codec, info.bit_depth, enc.pix_fmt)
    if not enc.side_by_side:
        return VideoFormats(pix_fmt, None)
    sw, sh = side_by_side_size(info.out_width, info.out_height, enc.side_by_side_scale_for(info.out_width))
    return VideoFormats(pix_fmt, (sw, sh, output_pix_fmt(enc.codec, 8)))


def encoder_problem(enc: EncoderConfig, info: VideoInfo) -> str | None:
    """Why a job's videos cannot be encoded as asked for this input (one line that names a working choice),
    or None: the encoder is opened once on a frame of each video's size, container and pixel format."""
    try:
        formats = video_formats(enc, info)
    except ValueError as exc:
        return str(exc)
    problem = check_encoder(enc.codec, enc.output_format, formats.pix_fmt, info.out_width, info.out_height,
                            encoder_options(enc.codec, enc.crf, enc.preset, formats.pix_fmt))
    if problem is not None or formats.side_by_side is None:
        return problem
    sw, sh, sbs_fmt = formats.side_by_side
    problem = check_encoder(enc.codec, enc.output_format, sbs_fmt, sw, sh,
                            encoder_options(enc.codec, enc.side_by_side_crf, enc.side_by_side_preset, sbs_fmt))
    if problem is None:
        return None
    return (f"the side-by-side video ({sw}x{sh}): {problem.split('; use ')[0]}; use --no-side-by-side or a larger "
            f"--side-by-side-scale")


class _Writers:
    """The two video writers of a job and the encode thread that feeds them."""

    def __init__(self, job: StabilizeJob, paths: OutputPaths, reader: VideoReader, tally: _Tally) -> None:
        enc, info = job.encoder, reader.info
        w, h = info.out_width, info.out_height
        note = f"stabilized by stabcli {__version__}"
        source = reader.container
        self.data = choose_data_streams(reader.data, enc.output_format, enc.data_streams)
        #: The stabilized video: everything the input carries (audio, data streams, metadata, tags).
        keep = Passthrough(reader.audio, self.data.copied, container_metadata(source.metadata, note),
                           stream_metadata(reader.stream.metadata, reencoded=True))
        formats = video_formats(enc, info)
        self.pix_fmt = formats.pix_fmt
        # A deeper input encoded at its depth is read and warped in 10 bits.
        reader.depth = 10 if pix_fmt_depth(self.pix_fmt) > 8 and info.bit_depth > 8 else 8
        self.all: list[VideoWriter] = []
        self.main = VideoWriter(paths.stabilized, w, h, info.time_base, info.rate, enc.codec, enc.crf, enc.preset,
                                passthrough=keep, rotation_deg=info.rotation_deg, color=info.color,
                                output_format=enc.output_format, pix_fmt=self.pix_fmt)
        self.all.append(self.main)
        self.sbs: VideoWriter | None = None
        if formats.side_by_side is not None:
            sw, sh, sbs_fmt = formats.side_by_side
            # The comparison: audio and metadata, no telemetry (it shows two cameras), 8 bits.
            self.sbs = VideoWriter(paths.side_by_side, sw, sh, info.time_base, info.rate, enc.codec,
                                   enc.side_by_side_crf, enc.side_by_side_preset,
                                   passthrough=Passthrough(reader.audio, (), keep.metadata),
                                   rotation_deg=info.rotation_deg, color=info.color,
                                   output_format=enc.output_format, pix_fmt=sbs_fmt)
            self.all.append(self.sbs)
        self._scale = enc.side_by_side_scale_for(w)
        self._tally = tally
        # One thread per encoder: the side-by-side (its compositing and its
        # encoder) never holds up the stabilized video's encoder, and each
        # container is touched by one thread only.
        self.main_thread = EncodeThread(self._encode_main)
        self.sbs_thread = EncodeThread(self._encode_sbs) if self.sbs is not None else None

    def put_packet(self, packet: Any) -> None:
        """An audio packet (to both videos) or a data stream's (to the stabilized video only)."""
        if packet.stream.type != "audio":
            self.main_thread.put("data", packet)
            return
        if self.sbs_thread is not None:
            self.sbs_thread.put("audio", copy_packet(packet))
        self.main_thread.put("audio", packet)

    def put_video(self, warped: Planes, original: Planes, pts: int) -> None:
        self.main_thread.put("video", warped, pts)
        if self.sbs_thread is not None:
            self.sbs_thread.put("video", (original, warped), pts)

    def _encode_main(self, kind: str, payload: Any, pts: int = 0) -> None:
        if kind == "audio":
            self.main.mux_audio(payload)
            return
        if kind == "data":
            self.main.mux_data(payload)
            return
        t = time.perf_counter()
        self.main.write(payload, pts)
        self._tally.timings["encode_s"] += time.perf_counter() - t

    def _encode_sbs(self, kind: str, payload: Any, pts: int = 0) -> None:
        assert self.sbs is not None
        if kind == "audio":
            self.sbs.mux_audio(payload)
            return
        t = time.perf_counter()
        original, warped = payload
        self.sbs.write(side_by_side_planes(original, warped, self._scale), pts)
        self._tally.timings["side_by_side_s"] += time.perf_counter() - t

    def close(self) -> None:
        """Wait for both encoders' queued work; re-raise the first error."""
        threads = [self.main_thread] + ([self.sbs_thread] if self.sbs_thread is not None else [])
        errors = []
        for th in threads:
            try:
                th.close()
            except BaseException as exc:
                errors.append(exc)
        if errors:
            raise errors[0]

    def abort(self) -> None:
        """Stop the encode threads first, then delete every temporary."""
        self.main_thread.cancel()
        if self.sbs_thread is not None:
            self.sbs_thread.cancel()
        for wr in self.all:
            wr.abort()


@contextlib.contextmanager
def opencv_threads(n: int) -> Iterator[None]:
    """OpenCV's thread count set to ``n`` for the block, then restored.

    The encoding loop warps one frame while x264 keeps both cores busy: OpenCV's
    own pool of a thread per core would only wait for them (its idle threads
    spin before they sleep). Left alone in a ``--jobs`` worker, whose count the
    parent set before forking (``cv2.setNumThreads`` hangs in a forked child).
    """
    if THREADS.per_codec:
        yield
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _encode_frames(job: StabilizeJob, reader: VideoReader, stab: FrameStepper, writers: _Writers,
                   params: ParamsWriter, tally: _Tally, progress: ProgressCallback | None) -> None:
    """The per-frame loop: decode, step, warp, queue for encoding, record."""
    timings = tally.timings
    begin_pass(progress, "encoding")
    t0 = time.perf_counter()
    for item in prefetched(reader.items(audio=True, data=bool(writers.data.copied))):
        if not isinstance(item, DecodedFrame):
            writers.put_packet(item)
            continue
        t1 = time.perf_counter()
        timings["decode_s"] += t1 - t0
        if job.controls is not None:
            sample = job.controls.at(item.timestamp_us)
            cmd = sample.command.as_array()
            in_log = sample.in_log
        else:
            cmd, in_log = np.zeros(4), False
        out = stab.step(item.grey, item.timestamp_us, cmd, in_log)
        t2 = time.perf_counter()
        comp = job.config.compensation
        warped = warp_yuv420(item.planes, out.matrix, comp.border, comp.interpolation)
        t3 = time.perf_counter()
        writers.put_video(warped, item.planes, item.pts)
        params.write(out.result)
        timings["analysis_s"] += t2 - t1
        timings["warp_s"] += t3 - t2
        r = out.result
        tally.statuses[r.status.value] += 1
        tally.outside_log += int(job.controls is not None and not r.command_in_log)
        tally.bounded += int(r.bounded)
        tally.zooms.append(r.zoom)
        acc, corr = r.accumulated, r.correction
        tally.measured.append((acc.tx_px, acc.ty_px, math.degrees(acc.angle_rad)))
        tally.shown.append((acc.tx_px - corr.tx_px, acc.ty_px - corr.ty_px,
                            math.degrees(acc.angle_rad - corr.angle_rad)))
        tally.valid.append(not r.status.failed)
        tally.frames += 1
        tally.last_us = item.timestamp_us
        if progress is not None:
            progress(1)
        t0 = time.perf_counter()


def stabilize_file(job: StabilizeJob, progress: ProgressCallback | None = None) -> Summary:
    """Run one job; returns the summary (also written as ``<stem>.summary.json``).

    Raises
    ------
    StabcliError
        On broken input or output; no file is left under a final name.
    KeyboardInterrupt
        Re-raised after the temporaries were removed.
    """
    paths = job.paths
    check_outputs(job, paths)
    with folder_lock(job.output_dir):
        clean_stale_temporaries(job.output_dir, keep=job.inputs)
        return _run_job(job, paths, progress)


def _run_job(job: StabilizeJob, paths: OutputPaths, progress: ProgressCallback | None) -> Summary:
    t_start = time.perf_counter()
    tmp_params = temporary_path(paths.params)
    tmp_summary = temporary_path(paths.summary)
    writers: _Writers | None = None
    tally = _Tally()
    try:
        with VideoReader(job.video) as reader:
            info = reader.info
            t_plan = time.perf_counter()
            decisions, stepper = finish(replace(job.plan, progress=progress), info.out_width, info.out_height,
                                        info.nominal_dt_s)
            tally.timings["plan_s"] = time.perf_counter() - t_plan
            writers = _Writers(job, paths, reader, tally)
            offset = decisions.offset
            with text_output(tmp_params) as fh:
                params = ParamsWriter(fh, {
                    "controls_offset_s": "" if job.controls is None else f"{0.0 if offset is None else offset.value:.6f}",
                    "offset_method": "" if job.controls is None else
                    ("given" if offset is None else offset.reason).split(" ")[0],
                })
                with opencv_threads(1):
                    _encode_frames(job, reader, stepper, writers, params, tally, progress)
            writers.close()
            if tally.frames == 0:
                raise InputError(f"{job.video}: no video frames could be decoded"
                                 + (f" ({reader.decode_error})" if reader.decode_error else ""))
            for wr in writers.all:
                wr.finish()
            files = [(wr.tmp_path, wr.final_path) for wr in writers.all] + [(tmp_params, paths.params)]
            if job.plot:
                files.append((_plot_run(job, tmp_params, paths, decisions), paths.plot))
            summary = build_summary(job, paths, reader, writers, decisions, stepper.fallback_report(), tally,
                                    t_start)
        summary = replace(summary, output_bytes={
            "stabilized": writers.main.tmp_path.stat().st_size,
            "side_by_side": writers.sbs.tmp_path.stat().st_size if writers.sbs is not None else None,
            "params": tmp_params.stat().st_size,
        })
        write_json(tmp_summary, summary.to_json())
        # Everything is written: publish all outputs, the summary last (the
        # commit marker); a side-by-side video or plot of an earlier run goes
        # with the old set.
        obsolete = ([] if job.encoder.side_by_side else [paths.side_by_side]) + ([] if job.plot else [paths.plot])
        publish(files, (tmp_summary, paths.summary), obsolete)
        return summary
    except OSError as exc:
        _discard(writers, tmp_params, tmp_summary, temporary_path(paths.plot))
        raise OutputError(f"{job.output_dir}: cannot write the outputs ({describe_os_error(exc)})") from None
    except BaseException:
        _discard(writers, tmp_params, tmp_summary, temporary_path(paths.plot))
        raise


def build_summary(job: StabilizeJob, paths: OutputPaths, reader: VideoReader, writers: _Writers,
                  decisions: RunDecisions, fallback: dict[str, dict[str, Any]], tally: _Tally,
                  t_start: float) -> Summary:
    """The summary of a finished run: the decisions and their reasons, and what the frames gave."""
    info, enc = reader.info, job.encoder
    n = tally.frames
    failed = sum(c for s, c in tally.statuses.items() if Status(s).failed)
    elapsed = time.perf_counter() - t_start
    log_info = dict(job.plan.log.info) if job.plan.log is not None else {}
    return Summary(
        input=str(job.video),
        outputs={
            "stabilized": str(paths.stabilized),
            "side_by_side": str(paths.side_by_side) if enc.side_by_side else None,
            "params": str(paths.params),
            "summary": str(paths.summary),
        },
        complete=reader.decode_error is None,
        decode_error=reader.decode_error,
        video={
            "width": info.width, "height": info.height, "output_width": info.out_width,
            "output_height": info.out_height, "codec": info.codec, "pix_fmt": info.pix_fmt,
            "output_pix_fmt": writers.pix_fmt, "container": enc.output_format, "color_range": info.color.range_name, "time_base": str(info.time_base), "average_rate": str(info.rate),
            "frames_in_container": info.frames,
            "audio": writers.main.audio_note if info.has_audio else "none in input",
            "timestamps": reader.timestamps_note,
            "display_rotation_deg": info.rotation_deg,
            "data_streams": writers.data.report(writers.main.data_packets),
        },
        frames=FrameCounts(total=n, failed=failed, by_status=dict(sorted(tally.statuses.items())),
                           bounded_by_crop_budget=tally.bounded,
                           commands_outside_log=tally.outside_log if job.controls is not None else None),
        controls=controls_report(job.controls, log_info, decisions),
        model=model_report(decisions, job.plan.filter_model, fallback),
        method=job.method.name,
        crop_factor=round(decisions.zoom.value, 6),
        crop=crop_report(job.config, decisions, tally.zooms),
        warnings=(run_warnings(job.controls, tally.last_us / 1e6, tally.frames, fallback,
                               offset_found=decisions.offset is not None
                               and decisions.offset.reason.startswith("auto"))
                  + log_warnings(job.controls, log_info) + list(decisions.warnings)),
        horizon={"mode": decisions.horizon.value, "how": decisions.horizon.reason},
        shake={**dict(decisions.shake.details), "how": decisions.shake.reason},
        shake_before_after=shake_before_after(tally.measured, tally.shown, tally.valid, float(info.rate or 30)),
        rolling_shutter={**dict(decisions.rolling_shutter.details), "how": decisions.rolling_shutter.reason},
        noise=dict(decisions.noise.value),
        gyro=dict(decisions.gyro.value) if decisions.gyro.value.get("used") is not None else None,
        analysis_scale=round(decisions.analysis_scale, 6),
        settings=settings_report(job.config, enc),
        versions=versions(),
        timings={k: round(v, 3) for k, v in tally.timings.items()} | {
            "total_s": round(elapsed, 3),
            "frames_per_s": round(n / max(1e-9, elapsed), 2),
        } | ({"model_auto_s": round(job.plan.model_auto_s, 3)} if decisions.auto is not None else {})
          | ({"analysis_pass_s": round(job.plan.measurement.seconds, 3)} if job.plan.measurement is not None else {}),
    )


def _plot_run(job: StabilizeJob, params: Path, paths: OutputPaths, decisions: RunDecisions) -> Path:
    """``<stem>.paths.png`` (as a temporary) from the params CSV just written, with the run's
    correction bounds (the budget, or those fitted to the video)."""
    from stabcli.io.figures import plot_run

    assert decisions.bounds is not None
    b = decisions.bounds.value
    rows = read_params_csv(params)
    time_s = np.array([float(r["time_s"]) for r in rows])
    tmp = temporary_path(paths.plot)
    # plot_run saves atomically itself; here it writes the temporary that publish() renames.
    plot_run(tmp, time_s, read_params_poses(params, "acc"), read_params_poses(params, "intended"),
             read_params_poses(params, "corr"), (b.angle_rad, b.log_scale, b.shift_x_px, b.shift_y_px),
             f"{job.video.name}: measured and intended paths, corrections within the crop window "
             f"({job.method.name})")
    return tmp


def _discard(writers: _Writers | None, *temporaries: Path) -> None:
    if writers is not None:
        writers.abort()
    for tmp in temporaries:
        tmp.unlink(missing_ok=True)


