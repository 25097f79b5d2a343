"""``stabcli identify`` as one library call: a flight's video and log in, a vehicle model file out."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stabcli.analysis.measure import measure_motion
from stabcli.config import EstimationConfig, StabilizerConfig
from stabcli.io.files import make_folder, refuse_special
from stabcli.jobs.prepare import read_log, refuse_overwriting_inputs
from stabcli.jobs.settings import ControlsOptions
from stabcli.types import ProgressCallback

logger = logging.getLogger(__name__)


def identify_file(video: Path, log: Path, output: Path, *, controls: ControlsOptions,
                  estimation: EstimationConfig | None = None,
                  channels: Mapping[str, tuple[str, ...]] | None = None, plot_dir: Path | None = None,
                  progress: ProgressCallback | None = None) -> list[Any]:
    """Learn a vehicle model from one flight and write it to ``output``; returns the channel fits.

    The camera path is measured exactly as ``stabilize`` measures it; the
    log is read with ``controls`` (its topic, ``--map`` log items and a
    number of seconds as offset); ``channels`` (``--map`` channel items) fits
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
    assert isinstance(offset, float), "identify takes an offset in seconds"
    outputs = [output, *(identification_plot_paths(plot_dir) if plot_dir is not None else [])]
    refuse_overwriting_inputs(outputs, [video, log])
    refuse_special(outputs)
    series, _ = read_log(log, controls, offset)
    config = StabilizerConfig(estimation=estimation or EstimationConfig())
    measurement = measure_motion(video, config, controls=series, progress=progress)
    if measurement.decode_error:
        logger.warning("%s: %s; identified on the frames before it", video, measurement.decode_error)
    track = measurement.track
    model, fits = identify_model(track, str(video), mapping=dict(channels) if channels else None)
    if plot_dir is not None:
        from stabcli.io.figures import plot_identification

        plot_identification(fits, plot_dir)
    make_folder(output.parent)
    save_model(model, output)
    return list(fits)
