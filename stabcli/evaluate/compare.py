"""Compare smoothing methods on the same estimated motion (the paper's Tables 2-4).

The inter-frame motion of a video is estimated **once** (the same estimator
as ``stabilize``); every method of :data:`stabcli.smoothers.all.SMOOTHERS` then
turns the same measured path into an intended path; the corrections are
bounded by the same crop budget; the metrics of :mod:`stabcli.evaluate.metrics` are
computed for each: ITF of the stabilized frames (rendered in memory, not
encoded), RMSE against the truth (eq. 10 and a plain view-centre RMSE) when a
``stabcli synth`` truth is given, Liu et al.'s
stability, cropping and distortion, and the method's own processing time.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.evaluate import metrics as M
from stabcli.config import CompensationConfig, StabilizerConfig
from stabcli.io.logs.series import ControlSeries
from stabcli.motion.geometry import Similarity, image_centre, invert_similarity, matrix_similarity, similarity_matrix
from stabcli.smoothers.all import SMOOTHERS, MotionTrack, make_smoother, track_features
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.video import VideoReader
from stabcli.compensation.warping import Bounds, bound_correction, crop_zoom, output_matrix, warp_plane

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


def measure_track(video: Path, controls: ControlSeries | None, config: StabilizerConfig,
                  with_tracks: bool) -> tuple[MotionTrack, float]:
    """Estimate the motion of ``video`` once (:func:`stabcli.jobs.measure_path`); returns
    the track (with the commands at each frame time, and KLT tracks for subspace) and
    the seconds the estimation took."""
    from stabcli.jobs import measure_path

    t0 = time.perf_counter()
    greys: list[NDArray[np.uint8]] = []
    path = measure_path(video, config, (lambda f: greys.append(f.planes[0].copy())) if with_tracks else None)
    elapsed = time.perf_counter() - t0
    cmds = None
    if controls is not None:
        cmds, _ = controls.values_at(np.round(path.time_s * 1e6).astype(np.int64))
    tracks = track_features(iter(greys)) if with_tracks and greys else None
    track = MotionTrack(time_s=path.time_s, poses=path.poses, valid=path.valid, commands=cmds,
                        width=path.width, height=path.height, tracks=tracks)
    return track, elapsed


def corrections_for(track: MotionTrack, intended: Array, compensation: CompensationConfig) -> Array:
    """Bounded corrections ``C_k = N_k^{-1} M_k`` as poses (n, 4), as ``stabilize`` applies them."""
    c = image_centre(track.width, track.height)
    bounds = Bounds.from_config(compensation, track.width, track.height)
    out = np.empty_like(intended)
    for k in range(len(intended)):
        m = similarity_matrix(Similarity.from_array(track.poses[k]), c)
        n = similarity_matrix(Similarity.from_array(intended[k]), c)
        corr, _ = bound_correction(matrix_similarity(invert_similarity(n) @ m, c), bounds)
        out[k] = corr.as_array()
    return out


def _stabilized_greys(video: Path, corrections: Array, width: int, height: int, zoom: float,
                      border: str) -> Iterator[NDArray[np.uint8]]:
    with VideoReader(video) as reader:
        for k, frame in enumerate(reader.frames()):
            m = output_matrix(Similarity.from_array(corrections[k]), width, height, zoom)
            yield warp_plane(frame.planes[0], m, border, 16)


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
    track, est_s = measure_track(video, controls, cfg, with_tracks="subspace" in methods)
    w, h = track.width, track.height
    comp = cfg.compensation
    bounds = Bounds.from_config(comp, w, h)
    zoom = crop_zoom(bounds, w, h) if comp.border == "crop" else 1.0
    facts: dict[str, Any] = {
        "video": str(video), "frames": len(track.time_s), "width": w, "height": h,
        "fps": round(track.fps, 3), "estimation_s": round(est_s, 3),
        "failed_frames": int((~track.valid).sum()), "crop_factor": round(zoom, 4),
        "itf_input_db": round(M.itf(_input_greys(video)), 3),
    }
    if truth is not None:
        true, intended_truth = truth
        if len(true) != len(track.time_s):
            raise ValueError(f"truth has {len(true)} frames, the video {len(track.time_s)}")
        facts["rmse_eq10_input"] = round(M.rmse_eq10(
            M.view_centres(true, None, w, h), M.view_centres(intended_truth, None, w, h), w, h), 6)
        facts["rmse_centre_input"] = round(M.intended_path_error(true, intended_truth, None, w, h), 6)
    results = []
    for name in methods:
        if progress is not None:
            progress(name)
        options: dict[str, Any] = {}
        if name == "kalman-control" and model is not None:
            options["model"] = model
        if name in ("kalman", "kalman-control"):
            options["config"] = cfg.filter
        if name == "l1-optimal":
            options.update(compensation=comp, budget=comp.knee)
        smoother = make_smoother(name, **options)
        res = MethodResult(str(video), name, smoother.causal, smoother.latency_at(track.fps),
                           np.zeros((0, 4)), np.zeros((0, 4)))
        if smoother.needs_commands and track.commands is None:
            res.error = "needs --controls"
            results.append(res)
            continue
        t0 = time.perf_counter()
        res.intended = smoother.smooth(track)
        smooth_s = time.perf_counter() - t0
        res.corrections = corrections_for(track, res.intended, comp)
        mt = res.metrics
        mt["smoothing_ms_per_frame"] = round(1000 * smooth_s / max(1, len(track.time_s)), 4)
        mt["itf_db"] = round(M.itf(_stabilized_greys(video, res.corrections, w, h, zoom, comp.border)), 3)
        mt["itf_masked_db"] = round(M.itf_masked(_stabilized_greys(video, res.corrections, w, h, zoom,
                                                                   comp.border)), 3)
        out_path = M.output_poses(track.poses, res.corrections, w, h)
        st = M.stability_score(out_path, w, h)
        mt["stability"] = round(st.score, 4)
        mt["cropping"] = round(M.cropping_ratio(res.corrections, zoom=zoom) if comp.border == "crop"
                               else M.cropping_ratio(res.corrections), 4)
        mt["distortion"] = round(M.distortion_score(res.corrections), 4)
        if truth is not None:
            true, intended_truth = truth
            view = M.view_centres(true, res.corrections, w, h)
            target = M.view_centres(intended_truth, None, w, h)
            mt["rmse_eq10"] = round(M.rmse_eq10(view, target, w, h), 6)
            mt["rmse_centre"] = round(M.intended_path_error(true, intended_truth, res.corrections, w, h), 6)
            mt["latency_frames"] = _latency(target, M.view_centres(res.intended, None, w, h), track.fps)
        results.append(res)
    return results, facts, track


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
        return round(M.latency_frames(a, b, max_lag=max(1, min(20, len(a) // 4)), subframe=True), 2)
    except ValueError:
        return math.nan


COLUMNS = ["itf_db", "itf_masked_db", "rmse_eq10", "rmse_centre", "latency_frames", "stability", "cropping",
           "distortion", "smoothing_ms_per_frame"]


def write_reports(out_dir: Path, results: list[MethodResult], facts: list[dict[str, Any]]) -> list[Path]:
    """``compare.csv``, ``compare.json``, ``compare.md`` (Table 2 style) in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "compare.csv", out_dir / "compare.json", out_dir / "compare.md"]
    with paths[0].open("w", newline="") as fh:
        wr = csv.writer(fh, lineterminator="\n")
        wr.writerow(["video", "method", "causal", "latency_frames_by_design", *COLUMNS, "error"])
        for r in results:
            wr.writerow([r.video, r.method, int(r.causal), r.latency_frames,
                         *[r.metrics.get(c, "") for c in COLUMNS], r.error])
    paths[1].write_text(json.dumps({
        "videos": facts,
        "results": [{"video": r.video, "method": r.method, "causal": r.causal,
                     "latency_frames_by_design": r.latency_frames, "metrics": r.metrics, "error": r.error}
                    for r in results],
    }, indent=2, default=float) + "\n")
    md = ["# stabcli compare", ""]
    for f in facts:
        md.append(f"- `{Path(f['video']).name}`: {f['frames']} frames {f['width']}x{f['height']} at {f['fps']} fps, "
                  f"input ITF {f['itf_input_db']} dB" + (f", input RMSE (eq. 10) {f['rmse_eq10_input']}"
                                                          if "rmse_eq10_input" in f else ""))
    md.append("")
    videos = [Path(f["video"]).name for f in facts]
    metric_cols = [c for c in COLUMNS if any(c in r.metrics for r in results)]
    if len(videos) == 1:
        md.append("| method | causal | " + " | ".join(metric_cols) + " |")
        md.append("|---|---|" + "---|" * len(metric_cols))
        for r in results:
            cells = [str(r.metrics.get(c, r.error or "")) for c in metric_cols]
            md.append(f"| {r.method} | {'yes' if r.causal else 'no'} | " + " | ".join(cells) + " |")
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
           "distortion as in Liu et al. 2013 (see stabcli.evaluate.metrics)."]
    paths[2].write_text("\n".join(md) + "\n")
    return paths


def plot_paths(out_dir: Path, results: list[MethodResult], track_poses: Array, time_s: Array,
               truth_intended: Array | None, stem: str) -> list[Path]:
    """Fig. 7/10-like plots: each parameter's measured path with every method's intended path,
    and the correction each applies."""
    from stabcli.evaluate.plots import _pyplot

    plt = _pyplot()
    names = ["angle (deg)", "scale", "x (px)", "y (px)"]

    def conv(a: Array, i: int) -> Array:
        return np.degrees(a[:, i]) if i == 0 else (np.exp(a[:, i]) if i == 1 else a[:, i])

    written = []
    for kind in ("paths", "corrections"):
        fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
        for i, ax in enumerate(axes):
            if kind == "paths":
                ax.plot(time_s, conv(track_poses, i), color="black", lw=1.2, label="measured")
                if truth_intended is not None:
                    ax.plot(time_s, conv(truth_intended, i), color="red", lw=1,
                            ls="--", label="true intended")
            for r in results:
                if r.error:
                    continue
                ax.plot(time_s, conv(r.intended if kind == "paths" else r.corrections, i), lw=0.9, label=r.method)
            ax.set_ylabel(names[i])
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=4)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(f"{stem}: {'intended paths' if kind == 'paths' else 'corrections'}")
        fig.tight_layout()
        p = out_dir / f"{stem}.{kind}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)
    return written


def all_methods() -> list[str]:
    """Registry order."""
    return list(SMOOTHERS)


__all__ = ["evaluate", "write_reports", "plot_paths", "all_methods", "MethodResult", "measure_track",
           "corrections_for"]
