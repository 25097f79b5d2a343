"""``stabcli metrics``: ITF, and for stabcli outputs the stability, crop and distortion, of videos."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from stabcli.cli.options import InputFile
from stabcli.cli.running import run


@click.command(short_help="ITF, RMSE and crop metrics of videos.")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True, type=InputFile)
@click.option("--truth", type=InputFile, default=None,
              help="truth.csv of the stabcli synth flight the video(s) come from: adds RMSE (eq. 10 and view centre).")
@click.option("--json", "as_json", is_flag=True, help="One JSON line per video instead of a table.")
def metrics(videos: tuple[Path, ...], truth: Path | None, as_json: bool) -> None:
    """Quality metrics of videos: ITF (eq. 8-9, and ignoring black borders).

    For a stabcli output (<stem>.stabilized.mp4 next to its <stem>.params.csv
    and .summary.json) also Liu et al.'s stability, cropping and distortion
    from the corrections, and with --truth the RMSE against the intended path.
    """
    import json

    from stabcli.evaluate.compare import METRICS_COLUMNS, video_metrics
    from stabcli.io.records import read_truth_csv

    def job() -> list[dict[str, Any]]:
        tr = read_truth_csv(truth) if truth is not None else None
        return [video_metrics(v, tr, str(truth)) for v in videos]

    rows = run(job)
    if as_json:
        for row in rows:
            click.echo(json.dumps(row))
        return
    cols = METRICS_COLUMNS
    click.echo("| video | " + " | ".join(cols) + " |")
    click.echo("|---|" + "---|" * len(cols))
    for row in rows:
        click.echo(f"| {row['video']} | " + " | ".join(str(row.get(c, "")) for c in cols) + " |")
    click.echo("\nITF in dB (eq. 8-9; masked: black border pixels ignored); RMSE as a fraction of the frame size "
               "(eq. 10: x / width, y / height; centre: view centre, mean offset removed); cropping: the share of "
               "the frame kept (1 / zoom); distortion: Liu et al.'s, 1 = none.")
