"""Compare smoothing methods on the same estimated motion (the paper's Tables 2-4).

The inter-frame motion of a video is estimated **once** (the same estimator
as ``stabilize``); every method of :data:`stabcli.smoothers.registry.SMOOTHERS` then
turns the same measured path into an intended path; the corrections are
bounded by the same crop budget; the metrics of the evaluate package are
computed for each: ITF of the stabilized frames (rendered in memory, not
encoded; :mod:`stabcli.evaluate.fidelity`), RMSE against the truth (eq. 10
and a plain view-centre RMSE, :mod:`stabcli.evaluate.path_error`) and the
lag behind it (:mod:`stabcli.evaluate.latency`) when a ``stabcli synth``
truth is given, Liu et al.'s stability, cropping and distortion
(:mod:`stabcli.evaluate.transform_metrics`), and the method's own processing
time. The reports are rendered here as text and written by
:mod:`stabcli.io.reports`, all three or none.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from io import StringIO
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.analysis.decisions import AUTO_SOURCE, Decided, RunDecisions
from stabcli.analysis.measure import measure_motion
from stabcli.analysis.plan import PlanState, causal_plan
from stabcli.compensation.crop import corrections_of
from stabcli.compensation.warping import output_matrix, warp_plane
from stabcli.config import CompensationConfig, EncoderConfig, StabilizerConfig
from stabcli.errors import InputError
from stabcli.evaluate.fidelity import itf, itf_masked
from stabcli.evaluate.latency import latency_frames
from stabcli.evaluate.path_error import intended_path_error, output_poses, rmse_eq10, view_centres
from stabcli.evaluate.transform_metrics import cropping_ratio, distortion_score, stability_score
from stabcli.evaluate.video_stability import video_stability
from stabcli.geometry import Similarity
from stabcli.intention.model_choice import ModelSpec, model_file, resolve_model
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.files import make_folder, refuse_special
from stabcli.io.logs.series import ControlSeries
from stabcli.io.records import read_params_poses, read_truth_csv
from stabcli.io.reports import strict_json, write_reports
from stabcli.io.videoreader import VideoReader
from stabcli.jobs.prepare import read_log, refuse_overwriting_inputs
from stabcli.jobs.run import stabilize_file
from stabcli.jobs.settings import ControlsOptions, OutputPaths, StabilizeJob, pattern_path
from stabcli.smoothers import registry
from stabcli.smoothers.base import WHOLE_SEQUENCE, Smoother
from stabcli.smoothers.filters import KalmanSmoother
from stabcli.types import MotionTrack

logger = logging.getLogger(__name__)
Array = NDArray[np.float64]


@dataclass
class MethodResult:
    """One method on one video."""

    video: str
    method: str
    causal: bool
    latency_frames: int
    intended: Array
    corrections: Array
    metrics: dict[str, float] = field(default_factory=dict)
    error: str = ""
    #: ``kalman-control-auto``: the model identified on the video (None: no channel validated).
    model: VehicleModel | None = None


def _stabilized_greys(video: Path, corrections: Array, width: int, height: int, zoom: float,
                      comp: CompensationConfig) -> Iterator[NDArray[np.uint8]]:
    with VideoReader(video) as reader:
        for k, frame in enumerate(reader.frames()):
            m = output_matrix(Similarity.from_array(corrections[k]), width, height, zoom)
            yield warp_plane(frame.planes[0], m, comp.border, 16, comp.interpolation)


def _input_greys(video: Path) -> Iterator[NDArray[np.uint8]]:
    with VideoReader(video) as reader:
        for frame in reader.frames():
            yield frame.planes[0]


def evaluate(
    video: Path,
    *,
    methods: list[str],
    controls: ControlSeries | None = None,
    model: VehicleModel | None = None,
    truth: tuple[Array, Array] | None = None,
    config: StabilizerConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[MethodResult], dict[str, Any], MotionTrack]:
    """Run every method on one video; returns per-method results, video-level facts and the track."""
    cfg = config or StabilizerConfig()
    specs = [registry.method(name) for name in methods]
    builds = {spec.name: spec.build(filter_config=cfg.filter, compensation=cfg.compensation, model=model)
              for spec in specs if not spec.identifies_model}
    measurement = measure_motion(video, cfg, controls=controls,
                                 with_tracks=any(sm.needs_tracks for sm in builds.values()))
    track, est_s = measurement.track, measurement.seconds
    w, h = track.width, track.height
    comp = cfg.compensation
    facts: dict[str, Any] = {
        "video": str(video), "frames": len(track.time_s), "width": w, "height": h,
        "fps": round(track.fps, 3), "estimation_s": round(est_s, 3),
        "failed_frames": int((~track.valid).sum()),
        "crop": "fitted to each method's corrections" if comp.fitted else "fixed by the budget",
        "itf_input_db": round(itf(_input_greys(video)), 3),
    }
    if truth is not None:
        true, intended_truth = truth
        if len(true) != len(track.time_s):
            raise ValueError(f"truth has {len(true)} frames, the video {len(track.time_s)}")
        facts["rmse_eq10_input"] = round(rmse_eq10(
            view_centres(true, None, w, h), view_centres(intended_truth, None, w, h), w, h), 6)
        facts["rmse_centre_input"] = round(intended_path_error(true, intended_truth, None, w, h), 6)
    results = []
    for spec in specs:
        name = spec.name
        if progress is not None:
            progress(name)
        auto_model: VehicleModel | None = None
        if spec.identifies_model and track.commands is not None:
            smoother, auto_model, facts["model_auto"] = _auto_smoother(video, track, cfg)
        elif spec.identifies_model:
            smoother = spec.build(model=model, filter_config=cfg.filter, compensation=comp)
        else:
            smoother = builds[name]
        res = MethodResult(str(video), name, smoother.causal, smoother.latency_at(track.fps),
                           np.zeros((0, 4)), np.zeros((0, 4)), model=auto_model)
        if smoother.needs_commands and track.commands is None:
            res.error = "needs --controls"
            results.append(res)
            continue
        t0 = time.perf_counter()
        if isinstance(smoother, KalmanSmoother) and comp.project:
            # The causal filters exactly as stabilize runs them: kept inside the crop window
            # (--window project), over this analysis pass's estimates.
            use = replace(cfg, use_controls=smoother.model is not None)
            runs = spec.base if smoother.model is not None else registry.default_method(False)
            decided, plan = causal_plan(use, runs, measurement, smoother.model,
                                        controls if smoother.model is not None else None, video)
            res.intended = np.array([o.result.intended.as_array() for o in plan.outputs])
            smooth_s = time.perf_counter() - t0
            res.corrections = np.array([o.result.correction.as_array() for o in plan.outputs])
            zoom = decided.zoom.value
        else:
            res.intended = smoother.smooth(track)
            smooth_s = time.perf_counter() - t0
            corr = corrections_of(track.poses, res.intended, track.valid, cfg, w, h)
            res.corrections, zoom = corr.values, corr.zoom
        mt = res.metrics
        mt["zoom"] = round(zoom, 4)
        mt["smoothing_ms_per_frame"] = round(1000 * smooth_s / max(1, len(track.time_s)), 4)
        mt["itf_db"] = round(itf(_stabilized_greys(video, res.corrections, w, h, zoom, comp)), 3)
        mt["itf_masked_db"] = round(itf_masked(_stabilized_greys(video, res.corrections, w, h, zoom, comp)), 3)
        out_path = output_poses(track.poses, res.corrections, w, h)
        st = stability_score(out_path, w, h)
        mt["stability"] = round(st.score, 4)
        mt["cropping"] = round(cropping_ratio(res.corrections, zoom=zoom) if comp.border == "crop"
                               else cropping_ratio(res.corrections), 4)
        mt["distortion"] = round(distortion_score(res.corrections), 4)
        if truth is not None:
            true, intended_truth = truth
            view = view_centres(true, res.corrections, w, h)
            target = view_centres(intended_truth, None, w, h)
            mt["rmse_eq10"] = round(rmse_eq10(view, target, w, h), 6)
            mt["rmse_centre"] = round(intended_path_error(true, intended_truth, res.corrections, w, h), 6)
            mt["latency_frames"] = _latency(target, view_centres(res.intended, None, w, h), track.fps)
        results.append(res)
    return results, facts, track


def _auto_smoother(video: Path, track: MotionTrack, cfg: StabilizerConfig) -> tuple[Smoother, VehicleModel | None, str]:
    """``kalman-control-auto``: the causal Kalman filter with the model identified on ``track``, on the
    channels where it validates (:func:`stabcli.intention.auto.self_identify`, as ``stabilize --model auto``)."""
    from stabcli.intention.auto import self_identify

    auto = self_identify(track, str(video))
    spec = registry.auto_variant().base if auto.model is not None else registry.default_method(False)
    return spec.build(model=auto.model, filter_config=cfg.filter), auto.model, auto.line()


def _latency(target: Array, estimate: Array, fps: float) -> float:
    """Lag (frames) of a method's intended path behind the true intended path.

    On the axis where the true intended path moves most, both smoothed by the
    same ~0.3 s moving average (the lag is a property of the slow motion; jitter
    left in an intended path would otherwise decide the cross-correlation of
    velocities). Positive: the method lags (a phantom delay).
    """
    axis = int(np.argmax(np.var(np.diff(target, axis=0), axis=0)))
    k = max(1, int(round(0.3 * fps)) | 1)
    kernel = np.ones(k) / k
    a = np.convolve(target[:, axis], kernel, mode="same")[k:-k]
    b = np.convolve(estimate[:, axis], kernel, mode="same")[k:-k]
    try:
        return round(latency_frames(a, b, max_lag=max(1, min(20, len(a) // 4)), subframe=True), 2)
    except ValueError:
        return math.nan


COLUMNS = ["itf_db", "itf_masked_db", "zoom", "rmse_eq10", "rmse_centre", "latency_frames", "stability", "cropping",
           "distortion", "smoothing_ms_per_frame"]


def _look_ahead(frames: int) -> tuple[int | str, str]:
    """The by-design look-ahead as a CSV cell ("" for whole-clip methods) and in words."""
    if frames == WHOLE_SEQUENCE:
        return "", "offline (whole clip)"
    if frames == 0:
        return 0, "causal (none)"
    return frames, f"{frames} frames"


#: The report files of ``compare``, in the order written; the last is published last.
REPORT_NAMES = ("compare.csv", "compare.json", "compare.md")


def render_csv(results: list[MethodResult]) -> str:
    """``compare.csv``: one row per video and method, the metrics of :data:`COLUMNS`.

    Parameters
    ----------
    results : list of MethodResult
        Every method on every video, in report order.

    Returns
    -------
    str
        The whole file, ``\n`` line ends.
    """
    buf = StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["video", "method", "causal", "latency_frames_by_design", *COLUMNS, "error"])
    for r in results:
        wr.writerow([r.video, r.method, int(r.causal), _look_ahead(r.latency_frames)[0],
                     *[r.metrics.get(c, "") for c in COLUMNS], r.error])
    return buf.getvalue()


def render_json(results: list[MethodResult], facts: list[dict[str, Any]]) -> str:
    """``compare.json``: the facts of every video and every result with its metrics.

    Parameters
    ----------
    results : list of MethodResult
        Every method on every video, in report order.
    facts : list of dict
        Video-level facts, one per video (from :func:`evaluate`).

    Returns
    -------
    str
        The whole file (indented JSON and a final newline).
    """
    return strict_json({
        "videos": facts,
        "results": [{"video": r.video, "method": r.method, "causal": r.causal,
                     "latency_frames_by_design": None if r.latency_frames == WHOLE_SEQUENCE else r.latency_frames,
                     "look_ahead": _look_ahead(r.latency_frames)[1], "metrics": r.metrics, "error": r.error}
                    for r in results],
    }, indent=2) + "\n"


def render_markdown(results: list[MethodResult], facts: list[dict[str, Any]]) -> str:
    """``compare.md``: a Table 2 style summary (one video), or one column per video (as Tables 2-4).

    Parameters
    ----------
    results : list of MethodResult
        Every method on every video, in report order.
    facts : list of dict
        Video-level facts, one per video (from :func:`evaluate`).

    Returns
    -------
    str
        The whole file, ending with a newline.
    """
    md = ["# stabcli compare", ""]
    for f in facts:
        md.append(f"- `{Path(f['video']).name}`: {f['frames']} frames {f['width']}x{f['height']} at {f['fps']} fps, "
                  f"input ITF {f['itf_input_db']} dB" + (f", input RMSE (eq. 10) {f['rmse_eq10_input']}"
                                                          if "rmse_eq10_input" in f else "")
                  + (f"; {registry.auto_variant().name}: {f['model_auto']}" if "model_auto" in f else ""))
    md.append("")
    videos = [Path(f["video"]).name for f in facts]
    metric_cols = [c for c in COLUMNS if any(c in r.metrics for r in results)]
    if len(videos) == 1:
        md.append("| method | causal | look-ahead | " + " | ".join(metric_cols) + " |")
        md.append("|---|---|---|" + "---|" * len(metric_cols))
        for r in results:
            cells = [str(r.metrics.get(c, r.error or "")) for c in metric_cols]
            md.append(f"| {r.method} | {'yes' if r.causal else 'no'} | {_look_ahead(r.latency_frames)[1]} | "
                      + " | ".join(cells) + " |")
    else:
        # One row per method and metric, one column per video (as the paper's Tables 2-4).
        md.append("| method | metric | " + " | ".join(videos) + " |")
        md.append("|---|---|" + "---|" * len(videos))
        by = {(Path(r.video).name, r.method): r for r in results}
        for method in dict.fromkeys(r.method for r in results):
            for c in ("itf_db", "rmse_eq10"):
                cells = [str(by[(v, method)].metrics.get(c, by[(v, method)].error or ""))
                         if (v, method) in by else "" for v in videos]
                if any(cells):
                    md.append(f"| {method} | {c} | " + " | ".join(cells) + " |")
    md += ["", "Metrics: ITF = mean PSNR of consecutive grey frames (eq. 8-9; `itf_masked_db` ignores black "
           "border pixels); RMSE eq. 10 of the output view centre against the intended path (x / width, "
           "y / height); `rmse_centre` the plain RMSE after removing the mean offset; `latency_frames` the lag of "
           "the method's intended path behind the true one (cross-correlation of the smoothed velocities, on "
           "the axis that moves most; positive = a phantom delay); stability, cropping and "
           "distortion as in Liu et al. 2013 (see stabcli.evaluate.transform_metrics)."]
    return "\n".join(md) + "\n"


def report_texts(results: list[MethodResult], facts: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The three reports as ``(file name, text)``, in the order of :data:`REPORT_NAMES`."""
    texts = (render_csv(results), render_json(results, facts), render_markdown(results, facts))
    return list(zip(REPORT_NAMES, texts, strict=True))


def compare_outputs(output_dir: Path, videos: list[Path], plots: bool, video_methods: list[str] | None = None) -> list[Path]:
    """The files ``compare`` writes: the reports, the plots per video, and with ``--videos`` each
    method's stabilized video, params CSV and summary in ``videos/METHOD/``."""
    out = [output_dir / name for name in REPORT_NAMES]
    if plots:
        out += [output_dir / f"{v.stem}.{kind}.png" for v in videos for kind in ("paths", "corrections")]
    for method in video_methods or []:
        for v in videos:
            paths = OutputPaths.for_input(v, output_dir / "videos" / method)
            out += [paths.stabilized, paths.params, paths.summary]
    return out


def compare_videos(
    videos: list[Path],
    output_dir: Path,
    *,
    methods: list[str],
    config: StabilizerConfig,
    controls: ControlsOptions,
    model: ModelSpec = None,
    truth: Path | None = None,
    truth_pattern: str | None = None,
    plots: bool = True,
    write_videos: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """``stabcli compare``: every method on each video, one report across them.

    Each video's log comes from ``controls`` (one path, or a pattern), its
    truth from ``truth`` or ``truth_pattern``; ``model`` is ``--model`` (one
    model for every video: a file, a shipped name or a
    :class:`~stabcli.intention.model_choice.ModelChoice`). Returns the report
    paths (``compare.csv``, ``compare.json``, ``compare.md``, published together:
    a failed write leaves an earlier set whole); writes the plots and, with
    ``write_videos``, each method's stabilized video into ``output_dir/videos/METHOD/``.

    Raises
    ------
    OverwriteError
        Before any work, when an output names one of the inputs.
    """
    inputs = [*videos, *([p] if (p := model_file(model)) is not None else []), *([truth] if truth else [])]
    for v in videos:
        inputs += [p for p in (controls.log_path(v), pattern_path(truth_pattern, v) if truth_pattern else None)
                   if p is not None]
    outputs = compare_outputs(output_dir, list(videos), plots, methods if write_videos else None)
    refuse_overwriting_inputs(outputs, inputs)
    refuse_special(outputs)
    vehicle, model_source = resolve_model(model)
    offset = controls.offset if isinstance(controls.offset, float) else 0.0
    all_results: list[MethodResult] = []
    facts: list[dict[str, Any]] = []
    for video in videos:
        log = replace(controls, require=True).log_for(video)  # compare compares with each log
        series = read_log(log, controls, offset)[0] if log is not None else None
        tpath = truth if truth is not None else (pattern_path(truth_pattern, video) if truth_pattern else None)
        tr = read_truth_csv(tpath) if tpath is not None else None
        if progress is not None:
            progress(f"{video}: estimating motion")
        try:
            results, fact, track = evaluate(video, methods=methods, controls=series, model=vehicle, truth=tr,
                                            config=config, progress=progress)
        except ValueError as exc:
            raise InputError(f"{tpath or video}: {exc}") from None
        all_results += results
        facts.append(fact)
        if write_videos:
            for res in results:
                if res.error:
                    continue
                if progress is not None:
                    progress(f"writing {res.method} video")
                spec = registry.method(res.method)
                auto = spec.identifies_model
                decided = RunDecisions(offset=None if series is None else Decided(offset, "given"),
                                       model=Decided(res.model if auto else vehicle,
                                                     AUTO_SOURCE if auto else model_source))
                plan = PlanState(video, config, spec.base, controls=series, decisions=decided)
                stabilize_file(StabilizeJob(video=video, output_dir=output_dir / "videos" / res.method, plan=plan,
                                            encoder=EncoderConfig(side_by_side=False)))
        if plots:
            from stabcli.io.figures import plot_paths

            make_folder(output_dir)
            plot_paths(output_dir, results, track.poses, track.time_s, tr[1] if tr is not None else None, video.stem)
    return write_reports(output_dir, report_texts(all_results, facts))


def _recorded_zoom(summary_path: Path) -> float:
    """The crop factor a stabcli summary records (1 when there is no summary)."""
    if not summary_path.exists():
        return 1.0
    try:
        zoom = json.loads(summary_path.read_text(encoding="utf-8")).get("crop_factor", 1.0)
    except (ValueError, AttributeError, OSError) as exc:
        raise InputError(f"{summary_path}: not a stabcli summary ({exc})") from None
    if isinstance(zoom, bool) or not isinstance(zoom, (int, float)) or not math.isfinite(zoom) or zoom < 1.0:
        raise InputError(f"{summary_path}: crop_factor must be a number >= 1, got {zoom!r}")
    return float(zoom)


def video_metrics(video: Path, truth: tuple[Array, Array] | None = None, truth_source: str = "truth") -> dict[str, Any]:
    """``stabcli metrics`` of one video.

    ITF (eq. 8-9) and its border-masked variant, and the stability scores
    of the video's own inter-frame motion (``ss_trans``, ``ss_rot``; NaN for
    a video of fewer than 13 frames) and its sharpness
    (:func:`stabcli.evaluate.video_stability.video_stability`); for a stabcli output
    (``<stem>.stabilized.mp4`` next to its ``.params.csv`` and ``.summary.json``)
    also Liu et al.'s stability of the output path, cropping and distortion from the recorded
    corrections; with ``truth`` (true and intended poses of a ``stabcli synth``
    flight) the RMSE against the intended path (eq. 10 and view centre).
    """
    frames = [0]

    def counted() -> Iterator[NDArray[np.uint8]]:
        for grey in _input_greys(video):
            frames[0] += 1
            yield grey

    try:
        row: dict[str, Any] = {"video": str(video), "itf_db": round(itf(counted()), 3),
                               "itf_masked_db": round(itf_masked(_input_greys(video)), 3)}
    except ValueError as exc:  # fewer than two frames
        raise InputError(f"{video}: {exc} (it has {frames[0]})") from None
    own = video_stability(video)
    row.update(ss_trans=round(own.ss_trans, 4), ss_rot=round(own.ss_rot, 4), sharpness=round(own.sharpness, 2))
    with VideoReader(video) as r:
        w, h = r.info.out_width, r.info.out_height
    stem = video.name[: -len(".stabilized.mp4")] if video.name.endswith(".stabilized.mp4") else None
    params = video.with_name(f"{stem}.params.csv") if stem else None
    if params is not None and params.exists():
        corr = read_params_poses(params)
        if len(corr) != frames[0]:
            raise InputError(f"{params}: {len(corr)} rows for the {frames[0]} frames of {video}: not the params of "
                             f"this video (stabilize it again)")
        summary_path = video.with_name(f"{stem}.summary.json")
        zoom = _recorded_zoom(summary_path)
        acc = read_params_poses(params, "acc")
        row.update(stability=round(stability_score(output_poses(acc, corr, w, h), w, h).score, 4),
                   cropping=round(cropping_ratio(corr, zoom=zoom), 4),
                   distortion=round(distortion_score(corr), 4))
        if truth is not None:
            true, intended = truth
            if len(true) != len(corr):
                raise InputError(f"{truth_source}: {len(true)} frames, {params} has {len(corr)}")
            view = view_centres(true, corr, w, h)
            row.update(rmse_eq10=round(rmse_eq10(view, view_centres(intended, None, w, h), w, h), 6),
                       rmse_centre=round(intended_path_error(true, intended, corr, w, h), 6))
    elif truth is not None:
        true, intended = truth
        if len(true) == sum(1 for _ in _input_greys(video)):
            row.update(rmse_eq10=round(rmse_eq10(view_centres(true, None, w, h),
                                                 view_centres(intended, None, w, h), w, h), 6),
                       rmse_centre=round(intended_path_error(true, intended, None, w, h), 6))
    return row


#: Columns of the ``stabcli metrics`` table. ``ss_trans``, ``ss_rot`` and ``sharpness`` are
#: measured on every video's pictures (:mod:`stabcli.evaluate.video_stability`); ``--json``
#: also has ``stability``, Liu et al.'s low-frequency energy share of a stabcli output's
#: path from its corrections, which barely separates stabilizers on short clips and so is
#: left out of the table.
METRICS_COLUMNS = ["itf_db", "itf_masked_db", "ss_trans", "ss_rot", "sharpness", "rmse_eq10", "rmse_centre",
                   "cropping", "distortion"]
