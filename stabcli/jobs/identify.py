"""``stabcli identify`` as one library call: a flight's video and log in, a vehicle model file out."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from stabcli.analysis.measure import measure_motion
from stabcli.analysis.plan import gyro_offset
from stabcli.config import EstimationConfig, StabilizerConfig
from stabcli.errors import ConfigError
from stabcli.io.files import make_folder, refuse_special
from stabcli.jobs.prepare import log_input, refuse_overwriting_inputs
from stabcli.jobs.settings import ControlsOptions
from stabcli.types import ProgressCallback

logger = logging.getLogger(__name__)


def identify_file(video: Path, log: Path, output: Path, *, controls: ControlsOptions,
                  estimation: EstimationConfig | None = None,
                  channels: Mapping[str, tuple[str, ...]] | None = None, plot_dir: Path | None = None,
                  progress: ProgressCallback | None = None) -> tuple[list[Any], dict[str, Any] | None]:
    """Learn a vehicle model from one flight and write it to ``output``; returns the channel fits and,
    with ``--controls-offset auto``, the offset found (the summary's ``controls`` keys; the model's
    ``extra["controls_offset"]`` holds it too).

    The camera path is measured exactly as ``stabilize`` measures it; the
    log is read with ``controls`` (its topic, ``--map`` log items and a
    number of seconds as offset, or ``auto``: found from the log's gyro); ``channels`` (``--map`` channel items) fits
    exactly those commands instead of searching. With ``plot_dir`` the
    figures of the paper's Fig. 4 and 6 are written there too.

    Raises
    ------
    OverwriteError
        An output names the video or the log.
    StabcliError
        On a broken input or an output that cannot be written.
    """
    from stabcli.intention.identify import identify_model
    from stabcli.io.figures import identification_plot_paths
    from stabcli.io.models import save_model

    offset = controls.offset
    assert isinstance(offset, float) or offset == "auto", "identify takes an offset in seconds, or auto"
    outputs = [output, *(identification_plot_paths(plot_dir) if plot_dir is not None else [])]
    refuse_overwriting_inputs(outputs, [video, log])
    refuse_special(outputs)
    read = log_input(log, controls, controls.log)
    series = read.series
    if offset == "auto" and read.gyro is None:
        raise ConfigError(f"{log}: identify syncs by the log's gyro, and this log has none: give --controls-offset "
                          f"SECONDS (find it once with stabilize --controls-offset auto; its summary has "
                          f"controls.offset_s)")
    config = StabilizerConfig(estimation=estimation or EstimationConfig())
    measurement = measure_motion(video, config, controls=series, progress=progress)
    if offset == "auto" and read.gyro is not None:
        found, series = gyro_offset(measurement.track, read, read.gyro)
        synced: dict[str, Any] | None = {"offset_s": found.value, "offset_method": found.reason,
                                         **dict(found.details)}
        measurement = measurement.with_controls(series)
    else:
        synced = None
    if measurement.decode_error:
        logger.warning("%s: %s; identified on the frames before it", video, measurement.decode_error)
    track = measurement.track
    model, fits = identify_model(track, str(video), mapping=dict(channels) if channels else None)
    if synced is not None:
        model = replace(model, extra={**model.extra, "controls_offset": synced})
    if plot_dir is not None:
        from stabcli.io.figures import plot_identification

        plot_identification(fits, plot_dir)
    make_folder(output.parent)
    save_model(model, output)
    return list(fits), synced
