"""Synthetic MAV flights with ground truth, for tests and benchmarks.

A flight is built in three steps, one module each:

1. **Commands** (:func:`stabcli.synth.commands.generate_commands`): roll,
   pitch, yaw and altitude in ``[-1, 1]`` sampled at ``control_rate_hz`` from
   ``t = 0`` (the first frame).
2. **Poses** (:func:`stabcli.synth.simulate.simulate_flight`): the intended
   pose, the vehicle model's response to the commands (through
   :mod:`stabcli.intention.vehicle`'s FOPDT and zero-order hold), and the true
   camera pose, which adds band-limited jitter.
3. **Frames** (:func:`stabcli.synth.render.render_frames`): a planar scene
   seen through the true pose, optional moving patches, sensor noise; encoded
   by :func:`stabcli.synth.render.write_video`.

:func:`write_synthetic_flight` (this module) runs them for a
:class:`~stabcli.synth.config.SynthConfig` and writes ``flight.mp4``,
``controls.csv``, ``truth.csv`` and ``synth.json`` atomically into a folder,
and when asked the flight controller's log on its own clock
(:mod:`stabcli.synth.fclog`, files of :mod:`stabcli.synth.fclog_files`).

All randomness comes from ``numpy.random.default_rng(cfg.seed)``, split into
independent streams (commands, jitter, moving objects, sensor noise) by
:func:`stabcli.synth.config.random_streams`, so e.g. the same seed gives the
same jitter whatever the commands are.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stabcli.errors import OutputError
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.files import describe_os_error, folder_lock, publish, temporary_path, text_output
from stabcli.io.models import synthetic_vehicle
from stabcli.io.reports import strict_json
from stabcli.io.videowriter import VideoWriter
from stabcli.synth.config import SynthConfig
from stabcli.synth.fclog import FcLogConfig, check_fc_log, fc_log_json, simulate_fc_log
from stabcli.synth.fclog_files import (
    BLACKBOX_NAME,
    ULOG_SENSOR_NAME,
    ULOG_SETPOINT_NAME,
    write_blackbox_csv,
    write_ulog_sensor_csv,
    write_ulog_setpoint_csv,
)
from stabcli.synth.render import SCENE_MARGIN, render_frames, write_video
from stabcli.synth.simulate import FlightTruth, shake_spec, simulate_flight
from stabcli.types import COMMAND_NAMES

logger = logging.getLogger(__name__)

#: Header of ``controls.csv``: time, then the commands in their column order.
CONTROLS_HEADER = "time," + ",".join(COMMAND_NAMES)
TRUTH_HEADER = (
    "frame,time_s,true_angle_deg,true_scale,true_x_px,true_y_px,"
    "intended_angle_deg,intended_scale,intended_x_px,intended_y_px"
)
SYNTH_FORMAT = "stabcli-synth"
SYNTH_VERSION = 1


@dataclass(frozen=True)
class SynthOutputs:
    """Files written by :func:`write_synthetic_flight`.

    Attributes
    ----------
    video : Path
        ``flight.mp4`` (H.264, yuv420p).
    controls : Path
        ``controls.csv``.
    truth : Path
        ``truth.csv``.
    metadata : Path
        ``synth.json`` (config and vehicle model used).
    fc_logs : tuple of Path
        The flight-controller log's files (:mod:`stabcli.synth.fclog_files`), when one was asked for.
    """

    video: Path
    controls: Path
    truth: Path
    metadata: Path
    fc_logs: tuple[Path, ...] = ()

    @classmethod
    def in_folder(cls, outdir: Path, fc_log: FcLogConfig | None = None) -> SynthOutputs:
        names: list[str] = []
        if fc_log is not None:
            if "blackbox" in fc_log.formats:
                names.append(BLACKBOX_NAME)
            if "ulog" in fc_log.formats:
                names += [ULOG_SETPOINT_NAME, ULOG_SENSOR_NAME]
        return cls(outdir / "flight.mp4", outdir / "controls.csv", outdir / "truth.csv", outdir / "synth.json",
                   tuple(outdir / n for n in names))

    def all(self) -> list[Path]:
        return [self.video, self.controls, self.truth, *self.fc_logs, self.metadata]


def _fmt(value: float, decimals: int) -> str:
    s = f"{value:.{decimals}f}"
    if s.startswith("-") and not s.strip("-0."):
        s = s[1:]
    return s


def _write_controls(path: Path, truth: FlightTruth) -> None:
    with text_output(path) as fh:
        fh.write(CONTROLS_HEADER + "\n")
        for t, row in zip(truth.control_times_s, truth.controls):
            fh.write(_fmt(float(t), 6) + "," + ",".join(_fmt(float(v), 4) for v in row) + "\n")


def _write_truth(path: Path, truth: FlightTruth) -> None:
    with text_output(path) as fh:
        fh.write(TRUTH_HEADER + "\n")
        for k in range(truth.time_s.shape[0]):
            cells = [str(k), _fmt(float(truth.time_s[k]), 6)]
            for pose in (truth.true[k], truth.intended[k]):
                cells += [
                    _fmt(math.degrees(float(pose[0])), 6),
                    _fmt(math.exp(float(pose[1])), 8),
                    _fmt(float(pose[2]), 4),
                    _fmt(float(pose[3]), 4),
                ]
            fh.write(",".join(cells) + "\n")


def _write_metadata(path: Path, cfg: SynthConfig, model: VehicleModel, fc_log: dict[str, Any] | None = None) -> None:
    spec = shake_spec(cfg)
    doc: dict[str, Any] = {
        "format": SYNTH_FORMAT,
        "version": SYNTH_VERSION,
        "config": dataclasses.asdict(cfg),
        "frames": cfg.n_frames,
        "frame_rate": str(cfg.frame_rate),
        "files": {"video": "flight.mp4", "controls": "controls.csv", "truth": "truth.csv"},
        "jitter_rms": {
            "angle_deg": spec.roll_deg.rms * cfg.jitter,
            "x_px": spec.x_widths.rms * cfg.width * cfg.jitter,
            "y_px": spec.y_widths.rms * cfg.width * cfg.jitter,
            "log_scale": spec.scale_log.rms * cfg.jitter,
        },
        "shake": spec.to_json(),
        "scene": {"image": "stabcli/data/scene.jpg", "margin": SCENE_MARGIN},
        "model": model.to_json(),
    }
    if fc_log is not None:
        doc["fc_log"] = fc_log
    with text_output(path) as fh:
        fh.write(strict_json(doc, indent=2) + "\n")


def _fc_log_steps(cfg: SynthConfig, truth: FlightTruth, model: VehicleModel, fc_log: FcLogConfig | None,
                  outputs: SynthOutputs) -> tuple[list[tuple[Path, Callable[[Path], None]]], dict[str, Any] | None]:
    """The writers of the FC log's files and its ``synth.json`` entry (none without a log)."""
    if fc_log is None:
        return [], None
    log = simulate_fc_log(cfg, truth, model, fc_log)
    by_name = {p.name: p for p in outputs.fc_logs}
    steps: list[tuple[Path, Callable[[Path], None]]] = []
    files: dict[str, str] = {}
    if BLACKBOX_NAME in by_name:
        steps.append((by_name[BLACKBOX_NAME], lambda p: write_blackbox_csv(p, log)))
        files["blackbox_csv"] = BLACKBOX_NAME
    if ULOG_SETPOINT_NAME in by_name:
        steps.append((by_name[ULOG_SETPOINT_NAME], lambda p: write_ulog_setpoint_csv(p, log, cfg.control_rate_hz)))
        steps.append((by_name[ULOG_SENSOR_NAME], lambda p: write_ulog_sensor_csv(p, log)))
        files["ulog_manual_control_setpoint"] = ULOG_SETPOINT_NAME
        files["ulog_sensor_combined"] = ULOG_SENSOR_NAME
    return steps, fc_log_json(fc_log, log, files)


def write_synthetic_flight(outdir: Path, cfg: SynthConfig, model: VehicleModel | None = None,
                           fc_log: FcLogConfig | None = None) -> SynthOutputs:
    """Simulate, render and write a synthetic flight into ``outdir``.

    Writes ``flight.mp4`` (see :func:`stabcli.synth.render.write_video`),
    ``controls.csv`` (``time,roll,pitch,yaw,altitude``; s from the first
    frame with 6 decimals, commands with 4), ``truth.csv`` (see
    :data:`TRUTH_HEADER`; angles in degrees, scale ``exp(log_scale)``, x/y the
    centre displacement in px) and ``synth.json`` (config and vehicle model).
    Each file is written under a temporary name
    (:func:`stabcli.io.files.temporary_path`) and renamed when all four are
    complete; on any error the temporaries are removed.

    Parameters
    ----------
    outdir : Path
        Folder, created if missing. Existing files of the same names are replaced.
    cfg : SynthConfig
    model : VehicleModel, optional
        Default :func:`stabcli.io.models.synthetic_vehicle`.
    fc_log : FcLogConfig, optional
        Also write the flight controller's log on its own clock
        (:mod:`stabcli.synth.fclog`), its truth in ``synth.json``'s ``fc_log``.

    Returns
    -------
    SynthOutputs

    Raises
    ------
    OutputError
        If the folder or a file cannot be written.
    ConfigError
        If the FC log would not overlap the video.
    """
    vehicle = synthetic_vehicle() if model is None else model
    if fc_log is not None:
        check_fc_log(cfg, fc_log)
    truth = simulate_flight(cfg, vehicle)
    outputs = SynthOutputs.in_folder(outdir, fc_log)
    fc_steps, fc_doc = _fc_log_steps(cfg, truth, vehicle, fc_log, outputs)
    video: VideoWriter | None = None
    temps: list[tuple[Path, Path]] = []
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        with folder_lock(outdir):
            video = write_video(outputs.video, cfg, render_frames(cfg, truth))
            steps: list[tuple[Path, Callable[[Path], None]]] = [
                (outputs.controls, lambda p: _write_controls(p, truth)),
                (outputs.truth, lambda p: _write_truth(p, truth)),
                *fc_steps,
                (outputs.metadata, lambda p: _write_metadata(p, cfg, vehicle, **({} if fc_doc is None else {"fc_log": fc_doc}))),
            ]
            for final, write in steps:
                tmp = temporary_path(final)
                temps.append((tmp, final))
                write(tmp)
            # All or none: synth.json (the description of the flight) last.
            publish([(video.tmp_path, outputs.video), *temps[:-1]], temps[-1])
            video = None
            temps.clear()
    except OSError as exc:
        raise OutputError(f"{outdir}: cannot write the synthetic flight ({describe_os_error(exc)})") from exc
    finally:
        if video is not None:
            video.abort()
        for tmp, _ in temps:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                logger.warning("could not remove temporary file %s", tmp)
    logger.info("wrote synthetic flight (%d frames) to %s", cfg.n_frames, outdir)
    return outputs


def synthesize(outdir: Path, cfg: SynthConfig, vehicle: Path | str | None = None,
               fc_log: FcLogConfig | None = None) -> SynthOutputs:
    """``stabcli synth``: the vehicle flown and the flight written into ``outdir``.

    ``vehicle`` is a shipped vehicle's name (``default``, ``fpv``), a model
    JSON file, or None (the default); ``fc_log`` also writes a flight-controller
    log (:mod:`stabcli.synth.fclog`). Before any work, an output that names
    the vehicle file, or a device, FIFO or folder at an output's name, is refused.

    Raises
    ------
    OverwriteError, OutputError, ModelError
    """
    from stabcli.io.files import refuse_special
    from stabcli.io.models import load_model
    from stabcli.jobs.prepare import refuse_overwriting_inputs

    outputs = SynthOutputs.in_folder(outdir, fc_log).all()
    refuse_overwriting_inputs(outputs, [vehicle] if isinstance(vehicle, Path) else [])
    refuse_special(outputs)
    model = load_model(vehicle) if isinstance(vehicle, Path) else synthetic_vehicle(vehicle or "default")
    return write_synthetic_flight(outdir, cfg, model, fc_log)
