"""``stabcli metrics``: ITF, stability scores and sharpness, and for stabcli outputs the crop and distortion, of videos."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from stabcli.cli.options import InputFile
from stabcli.cli.running import run


@click.command(short_help="ITF, stability, sharpness, RMSE and crop metrics of videos.")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True, type=InputFile)
@click.option("--truth", type=InputFile, default=None,
              help="truth.csv of the stabcli synth flight the video(s) come from: adds RMSE (eq. 10 and view centre).")
@click.option("--json", "as_json", is_flag=True, help="One JSON line per video instead of a table.")
def metrics(videos: tuple[Path, ...], truth: Path | None, as_json: bool) -> None:
    """Quality metrics of videos: ITF (eq. 8-9, and ignoring black borders),
    and Liu et al.'s stability score of the motion seen between frames
    (ss_trans, ss_rot) and the sharpness, for any video.

    For a stabcli output (<stem>.stabilized.mp4 next to its <stem>.params.csv
    and .summary.json) also cropping and distortion from the corrections
    (and, in --json, the stability of its path), and with --truth the RMSE
    against the intended path.
    """
    import json
    import math

    from stabcli.evaluate.compare import METRICS_COLUMNS, video_metrics
    from stabcli.io.records import read_truth_csv
    from stabcli.io.reports import finite_or_null

    def job() -> list[dict[str, Any]]:
        tr = read_truth_csv(truth) if truth is not None else None
        return [video_metrics(v, tr, str(truth)) for v in videos]

    rows = run(job)
    if as_json:
        for row in rows:
            click.echo(json.dumps(finite_or_null(row), allow_nan=False))
        return

    def cell(value: Any) -> str:
        return "n/a" if isinstance(value, float) and not math.isfinite(value) else str(value)

    cols = METRICS_COLUMNS
    click.echo("| video | " + " | ".join(cols) + " |")
    click.echo("|---|" + "---|" * len(cols))
    for row in rows:
        click.echo(f"| {row['video']} | " + " | ".join(cell(row.get(c, "")) for c in cols) + " |")
    click.echo("\nITF in dB (eq. 8-9; masked: black border pixels ignored); ss_trans, ss_rot: Liu et al.'s "
               "stability score of the frame-to-frame motion measured in the pictures (translation magnitude, "
               "rotation), the share of its spectral energy in the 5 lowest frequencies, 1 = perfectly smooth "
               "(n/a under 13 frames); sharpness: mean |Laplacian| of the luma (every 5th frame, 10 % margins "
               "cut), grey levels, higher = sharper; RMSE as a fraction of the frame size "
               "(eq. 10: x / width, y / height; centre: view centre, mean offset removed); cropping: the share of "
               "the frame kept (1 / zoom); distortion: Liu et al.'s, 1 = none.")
