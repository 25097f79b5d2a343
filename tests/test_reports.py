"""compare's reports appear as one set: all three new, or the earlier three untouched, never a mix."""

from __future__ import annotations

import errno
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.errors import OutputError
from stabcli.evaluate.compare import REPORT_NAMES, MethodResult, report_texts
from stabcli.io.files import TMP_PREFIX
from stabcli.io.reports import write_reports
from stabcli.smoothers.base import WHOLE_SEQUENCE

NO_SPACE = os.strerror(errno.ENOSPC)


def _results(itf_db: float) -> tuple[list[MethodResult], list[dict[str, Any]]]:
    """One video, two methods; ``itf_db`` tells one run's reports from another's."""
    z = np.zeros((0, 4))
    results = [
        MethodResult("/v/flight.mp4", "none", True, 0, z, z, {"itf_db": itf_db, "zoom": 1.0}),
        MethodResult("/v/flight.mp4", "l1-optimal", False, WHOLE_SEQUENCE, z, z, {"itf_db": itf_db + 1.0}),
    ]
    facts = [{"video": "/v/flight.mp4", "frames": 30, "width": 64, "height": 48, "fps": 20.0,
              "itf_input_db": 20.0}]
    return results, facts


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in REPORT_NAMES}


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(TMP_PREFIX))


def _fail_second_write(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """``Path.write_text`` writes half of the 2nd text, then the disk is full; returns the paths written to."""
    original = Path.write_text
    calls: list[Path] = []

    def write_text(self: Path, data: str, *args: Any, **kwargs: Any) -> int:
        calls.append(self)
        if len(calls) == 2:
            original(self, data[: len(data) // 2], *args, **kwargs)
            raise OSError(errno.ENOSPC, NO_SPACE)
        return original(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", write_text)
    return calls


def test_a_run_writes_all_three_reports_exactly_as_rendered(tmp_path: Path) -> None:
    folder = tmp_path / "new" / "cmp"  # created on the way
    texts = report_texts(*_results(21.5))
    paths = write_reports(folder, texts)
    assert paths == [folder / name for name in REPORT_NAMES]
    assert [p.read_bytes() for p in paths] == [text.encode("utf-8") for _, text in texts]
    assert paths[0].read_text().startswith("video,method,causal,latency_frames_by_design,itf_db,")
    assert "| none | yes | causal (none) |" in paths[2].read_text()
    assert sorted(p.name for p in folder.iterdir()) == sorted(REPORT_NAMES)  # no temporary, no lock file


def test_a_rerun_that_fails_midway_leaves_the_earlier_reports_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "cmp"
    write_reports(folder, report_texts(*_results(21.5)))
    before = _snapshot(folder)
    calls = _fail_second_write(monkeypatch)
    with pytest.raises(OutputError) as info:
        write_reports(folder, report_texts(*_results(30.0)))
    assert len(calls) == 2 and all(p.parent == folder and p.name.startswith(TMP_PREFIX) for p in calls)
    message = str(info.value)
    assert message == f"{folder}: cannot write the reports ({NO_SPACE})"
    assert _snapshot(folder) == before
    assert _leftovers(folder) == []


def test_a_failed_rename_while_publishing_restores_the_earlier_reports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """All three written, the 2nd rename into place fails: the 1st new report is taken back too."""
    folder = tmp_path / "cmp"
    write_reports(folder, report_texts(*_results(21.5)))
    before = _snapshot(folder)
    original = os.replace
    failed: list[Path] = []

    def replace(src: Any, dst: Any) -> None:
        if not failed and Path(src).name.startswith(TMP_PREFIX) and Path(dst) == folder / REPORT_NAMES[1]:
            failed.append(Path(src))  # once: putting the old report back must work
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        original(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OutputError, match=f"cannot write the reports \\({os.strerror(errno.EIO)}\\)"):
        write_reports(folder, report_texts(*_results(30.0)))
    assert failed and not failed[0].name.endswith(".old")  # the new report's rename, not a backup's
    assert _snapshot(folder) == before
    assert _leftovers(folder) == []


def test_a_folder_at_a_report_name_is_an_output_error_and_nothing_is_published(tmp_path: Path) -> None:
    folder = tmp_path / "cmp"
    (folder / REPORT_NAMES[2]).mkdir(parents=True)
    with pytest.raises(OutputError, match=f"^{re.escape(str(folder / REPORT_NAMES[2]))}: exists and is not a file"):
        write_reports(folder, report_texts(*_results(21.5)))
    assert sorted(p.name for p in folder.iterdir()) == [REPORT_NAMES[2]]


def test_an_output_folder_that_is_a_file_is_an_output_error(tmp_path: Path) -> None:
    folder = tmp_path / "cmp"
    folder.write_text("not a folder")
    with pytest.raises(OutputError, match=f"^{re.escape(str(folder))}: cannot write the reports"):
        write_reports(folder, report_texts(*_results(21.5)))
    assert folder.read_text() == "not a folder"


def test_compare_on_a_full_disk_says_so_in_one_line_and_keeps_the_earlier_reports(
    tiny_flight: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "cmp"
    args = ["compare", str(tiny_flight / "flight.mp4"), "--methods", "none", "--no-plots", "-q", "-o", str(out)]
    first = CliRunner().invoke(cli, args)
    assert first.exit_code == 0, first.output
    before = _snapshot(out)
    _fail_second_write(monkeypatch)
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 1, r.output
    assert r.output.strip() == f"Error: {out}: cannot write the reports ({NO_SPACE})"
    assert _snapshot(out) == before
    assert _leftovers(out) == []


def test_the_summary_json_is_strict(tmp_path: Path) -> None:
    """JSON has no NaN: a value that could not be computed is null (Python's json would write NaN)."""
    import json
    import math

    from stabcli.io.reports import write_json

    out = tmp_path / "s.json"
    write_json(out, {"a": math.nan, "b": [1.0, math.inf], "c": {"d": -math.inf, "e": 2}})
    text = out.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": {"d": None, "e": 2}}
