"""Report files published as one set: all of the new reports or all of the old, never a mix.

A command that writes several reports (``compare``: CSV, JSON and markdown)
renders each to text first; :func:`write_reports` writes the texts under
temporary names in the target folder (:func:`stabcli.io.files.temporary_path`)
and renames them into place together only once every one is written
(:func:`stabcli.io.files.publish`, as ``stabilize`` publishes its outputs).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stabcli.errors import OutputError
from stabcli.io.files import describe_os_error, folder_lock, publish, refuse_special, temporary_path, text_output


def write_reports(folder: Path, reports: Sequence[tuple[str, str]]) -> list[Path]:
    """Write text reports into ``folder`` and publish them together, all or nothing.

    Each text is written whole to a temporary name next to its final one;
    when all are written they are renamed into place, the last report last
    (the marker: once it is there, so is the rest of its set). The run holds
    its lock in ``folder`` meanwhile (:func:`stabcli.io.files.folder_lock`), so
    the temporaries of a killed run are known to be stale to the next one.

    Parameters
    ----------
    folder : Path
        Target folder, created if missing.
    reports : sequence of (str, str)
        ``(file name, text)`` of each report, in publishing order. The text is
        written as UTF-8, exactly as given (no newline translation).

    Returns
    -------
    list of Path
        The reports' final paths, in the order given.

    Raises
    ------
    OutputError
        The folder cannot be created or a report cannot be written or renamed
        (full disk, no permission, a folder at a report's name). The message is
        one line naming the folder and the OS problem; the temporaries are
        removed, and an earlier set of reports in ``folder`` is left whole.
    """
    if not reports:
        raise ValueError("no reports to write")
    finals = [folder / name for name, _ in reports]
    refuse_special(finals)
    temporaries = [temporary_path(path) for path in finals]
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with folder_lock(folder):
            try:
                for tmp, (_, text) in zip(temporaries, reports, strict=True):
                    tmp.write_text(text, encoding="utf-8", newline="")
                pairs = list(zip(temporaries, finals, strict=True))
                publish(pairs[:-1], pairs[-1])
            finally:
                for tmp in temporaries:
                    tmp.unlink(missing_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot write the reports ({describe_os_error(exc)})") from None
    return finals


def finite_or_null(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by None: strict JSON has no NaN (a value that
    could not be computed, such as a fit's error with no fit, is ``null``)."""
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return finite_or_null(obj.tolist())
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    return obj


def strict_json(document: Any, indent: int | None = None) -> str:
    """``document`` as strict JSON text: non-finite numbers as ``null`` (``JSON.parse`` and
    ``json.loads(..., parse_constant=...)`` refuse NaN), other values JSON cannot hold as text."""
    return json.dumps(finite_or_null(document), indent=indent, default=str, allow_nan=False)


def write_json(path: Path, document: Any) -> None:
    """Write a JSON document whole to ``path``: strict JSON (non-finite numbers as ``null``), indented,
    a final newline; other values JSON cannot hold as text.

    ``path`` is a temporary that the caller publishes with the other outputs of its set.
    """
    with text_output(path) as fh:
        fh.write(json.dumps(finite_or_null(document), indent=2, default=str, allow_nan=False) + "\n")
