"""The EdgeTX/OpenTX radio log reader on hostile and damaged files: streamed rows, bounded memory,
a size refused before reading, a last row cut short, comment lines, a zero fill."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import stabcli.io.logs.edgetx as edgetx
from stabcli.errors import ControlLogError
from stabcli.io.logs.reader import read_controls
from tests.test_flightlog import COMMANDS, _fed, one_line_error, write_edgetx

HEADER = "Date,Time,CH1(us),CH2(us),CH3(us),CH4(us)\n"


def short_rows(n: int) -> str:
    """The shortest rows the default mapping reads (44 bytes each), 10 Hz."""
    out = []
    for i in range(n):
        ms = i * 100
        out.append(f"2025-02-26,{ms // 3_600_000 % 24:02d}:{ms // 60_000 % 60:02d}:{ms // 1000 % 60:02d}."
                   f"{ms % 1000:03d},{1500 + i % 400},1500,1500,1500\n")
    return "".join(out)


def test_a_last_row_cut_short_is_left_out(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A log cut inside its last row (a pulled battery): the rows before it are read, ``complete`` is
    false and a warning says so (the whole log used to be refused)."""
    whole = write_edgetx(tmp_path / "whole.csv", COMMANDS * 2)
    ref, _ = read_controls(whole)
    text = whole.read_text()
    for cut_at in (len(text) - 1 - len("1500,8.2"), len(text) - 1 - len(",8.2"), len(text) - 40):
        cut = tmp_path / f"cut{cut_at}.csv"
        cut.write_text(text[:cut_at])
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            series, info = read_controls(cut)
        assert info["complete"] is False and len(series) == len(ref) - 1, (cut_at, info)
        np.testing.assert_array_equal(series.values, ref.values[:-1])
        assert f"{cut}: the last line is cut short (line {len(ref) + 1}: " in caplog.text


def test_a_last_row_without_its_line_end_is_read_if_the_cut_misses_what_is_read(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """No final line end: the log was cut, inside the row's last field at worst. Its fields before
    are whole: read when that last field is not (TxBat), left out when it is (CH4); ``complete``
    is false either way."""
    whole = write_edgetx(tmp_path / "whole.csv", COMMANDS * 2)
    ref, _ = read_controls(whole)
    bare = tmp_path / "bare.csv"
    bare.write_text(whole.read_text()[:-len(".2\n")])  # TxBat 8.2 cut to 8
    with caplog.at_level(logging.WARNING):
        series, info = read_controls(bare)
    assert info["complete"] is False and len(series) == len(ref)
    np.testing.assert_array_equal(series.values, ref.values)
    assert f"{bare}: the last line has no line end (cut short?)" in caplog.text
    short = tmp_path / "short.csv"
    short.write_text(HEADER + short_rows(30).rstrip("\n"))
    series, info = read_controls(short)
    assert info["complete"] is False and len(series) == 29
    assert f"{short}: the last line is cut short (line 31: no line end, and its last field 'CH4(us)' is read" \
        in caplog.text


def test_a_damaged_row_before_the_last_is_still_an_error(tmp_path: Path) -> None:
    text = write_edgetx(tmp_path / "whole.csv", COMMANDS * 2).read_text().splitlines(keepends=True)
    text[3] = text[3][:20] + "\n"
    bad = tmp_path / "bad.csv"
    bad.write_text("".join(text))
    assert one_line_error(bad).startswith(f"{bad} line 4: expected 12 fields, found ")


def test_comment_lines_keep_the_line_numbers(tmp_path: Path) -> None:
    text = write_edgetx(tmp_path / "whole.csv").read_text()
    bad = tmp_path / "bad.csv"
    bad.write_text("# radio: TX16S\n\n" + text.replace("2025-02-26,22:20:00.000", "2025-02-26,22:20:xx"))
    assert one_line_error(bad).startswith(f"{bad} line 5: date/time '2025-02-26' '22:20:xx' is not")


def test_a_zero_fill_after_the_rows_is_not_read(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The card's unused bytes after the log (zeros or 0xFF) are left unread and reported."""
    whole = write_edgetx(tmp_path / "whole.csv", COMMANDS * 2)
    ref, _ = read_controls(whole)
    for fill in (b"\x00", b"\xff"):
        padded = tmp_path / "padded.csv"
        padded.write_bytes(whole.read_bytes() + fill * 3_000_000)
        with caplog.at_level(logging.INFO):
            series, info = read_controls(padded)
        np.testing.assert_array_equal(series.values, ref.values)
        assert info["padding_bytes"] == 3_000_000 and info["complete"] is True
        assert f"{padded}: 3.0 MB of zero/0xFF padding after the last line, not read" in caplog.text


def test_a_file_too_large_is_refused_from_its_size(tmp_path: Path) -> None:
    """Larger than MAX_BYTES (not counting a trailing fill): refused before a byte of it is parsed.
    The file is sparse, zeros but for its header and last byte, so reading it would end in another
    error (a line too long); the message names its size."""
    big = tmp_path / "big.csv"
    size = edgetx.MAX_BYTES + (8 << 20)
    with open(big, "wb") as fh:
        fh.write(HEADER.encode())
        fh.truncate(size - 1)
        fh.seek(size - 1)
        fh.write(b"\n")
    assert one_line_error(big) == f"{big}: {size / 1e6:.1f} MB, larger than {edgetx.MAX_BYTES >> 20} MiB, not a radio log"


def test_a_stream_too_large_is_refused_once_it_gave_that_much(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(edgetx, "MAX_BYTES", 1 << 20)
    data = (HEADER + short_rows(40_000)).encode()  # 1.8 MB
    fifo = tmp_path / "radio.fifo"
    os.mkfifo(fifo)
    with _fed(fifo, data), pytest.raises(ControlLogError) as err:
        read_controls(fifo)
    assert str(err.value) == f"{fifo}: larger than 1 MiB, not a radio log"


def test_a_stream_is_read_like_the_file(tmp_path: Path) -> None:
    whole = write_edgetx(tmp_path / "whole.csv", COMMANDS * 2)
    ref, ref_info = read_controls(whole)
    fifo = tmp_path / "radio.fifo"
    os.mkfifo(fifo)
    with _fed(fifo, b"# a comment\n" + whole.read_bytes()[:-12]):  # cut inside its last row
        series, info = read_controls(fifo)
    assert info["format"] == "edgetx" and info["complete"] is False
    np.testing.assert_array_equal(series.values, ref.values[:-1])


_PEAK = r"""
import json, sys
from pathlib import Path
from stabcli.io.logs.reader import read_controls

def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024

before = hwm()
series, info = read_controls(Path(sys.argv[1]))
print(json.dumps({"rows": len(series), "grew": hwm() - before}))
"""


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="needs /proc (Linux)")
def test_peak_memory_grows_less_than_four_times_the_file(tmp_path: Path) -> None:
    """The rows are streamed: reading 8 MB of the shortest rows the default mapping takes grows the
    process's peak memory by less than 4x the file (it was about 9x: the file, its text and every
    row's fields held at once)."""
    path = tmp_path / "long.csv"
    path.write_text(HEADER + short_rows(190_000))
    size = path.stat().st_size
    r = subprocess.run([sys.executable, "-c", _PEAK, str(path)], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.splitlines()[-1])
    assert got["rows"] == 190_000
    assert got["grew"] < 4 * size, (got["grew"] / size, size)
