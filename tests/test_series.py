"""Tests for :mod:`stabcli.io.logs.series`: CSV control logs and the zero-order hold."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.csvlog import MAX_LINE_BYTES, read_controls_csv
from stabcli.io.logs.series import (
    ZERO_COMMAND,
    Command,
    CommandSample,
    ControlSeries,
    coverage,
)
from stabcli.types import COMMAND_NAMES

HEADER = "time,roll,pitch,yaw,altitude\n"
GOOD = HEADER + (
    "0.0,0.1,0.2,0.3,0.4\n"
    "0.1,-0.5,0.0,1.0,-1.0\n"
    "0.2,0.0,0.0,0.0,0.5\n"
)


def write(tmp_path: Path, text: str | bytes, name: str = "c.csv") -> Path:
    """Write a log file and return its path."""
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8", newline="")
    return path


def error_of(path: Path) -> str:
    """The message of the ControlLogError that reading ``path`` raises."""
    with pytest.raises(ControlLogError) as info:
        read_controls_csv(path)
    return str(info.value)


def series(times_us: list[int], rolls: list[float]) -> ControlSeries:
    """A series whose roll channel is ``rolls`` and the others are zero."""
    values = np.zeros((len(times_us), 4))
    values[:, 0] = rolls
    return ControlSeries(np.array(times_us, dtype=np.int64), values, "test")


# ------------------------------------------------------------------- Command


def test_command_as_array_order() -> None:
    cmd = Command(roll=0.1, pitch=0.2, yaw=0.3, altitude=0.4)
    arr = cmd.as_array()
    assert arr.shape == (4,)
    assert arr.dtype == np.float64
    assert arr.tolist() == [0.1, 0.2, 0.3, 0.4]
    assert COMMAND_NAMES == ("roll", "pitch", "yaw", "altitude")
    assert Command.from_array(arr) == cmd


def test_zero_command_is_all_zero() -> None:
    assert ZERO_COMMAND.as_array().tolist() == [0.0, 0.0, 0.0, 0.0]


# ------------------------------------------------------------- good files


def test_good_file_values(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, GOOD))
    assert len(s) == 3
    assert s.source == str(tmp_path / "c.csv")
    assert s.times_us.dtype == np.int64
    assert s.times_us.tolist() == [0, 100_000, 200_000]
    assert s.values.dtype == np.float64
    assert s.values.shape == (3, 4)
    assert s.values.tolist() == [
        [0.1, 0.2, 0.3, 0.4],
        [-0.5, 0.0, 1.0, -1.0],
        [0.0, 0.0, 0.0, 0.5],
    ]
    assert s.start_us == 0
    assert s.hold_us == 100_000
    assert s.end_us == 300_000


def test_zero_order_hold(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, GOOD))
    first = Command(0.1, 0.2, 0.3, 0.4)
    second = Command(-0.5, 0.0, 1.0, -1.0)
    third = Command(0.0, 0.0, 0.0, 0.5)
    # before the first sample
    assert s.at(-1) == CommandSample(ZERO_COMMAND, False)
    # at and between samples
    assert s.at(0) == CommandSample(first, True)
    assert s.at(99_999) == CommandSample(first, True)
    assert s.at(100_000) == CommandSample(second, True)
    assert s.at(150_000) == CommandSample(second, True)
    assert s.at(200_000) == CommandSample(third, True)
    # held for one median interval after the last sample, inclusive
    assert s.at(300_000) == CommandSample(third, True)
    assert s.at(300_001) == CommandSample(ZERO_COMMAND, False)
    assert s.at(10**12) == CommandSample(ZERO_COMMAND, False)


def test_hold_is_median_interval() -> None:
    s = series([0, 10, 20, 30, 1000], [0.1, 0.2, 0.3, 0.4, 0.5])
    assert s.hold_us == 10  # median of 10, 10, 10, 970
    assert s.end_us == 1010
    assert s.at(1010).in_log
    assert not s.at(1011).in_log


def test_single_sample_is_in_log_only_at_its_time() -> None:
    s = series([5], [0.3])
    assert s.hold_us == 0
    assert s.at(5) == CommandSample(Command(0.3, 0.0, 0.0, 0.0), True)
    assert not s.at(4).in_log
    assert not s.at(6).in_log


def test_offset_shift(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD)
    s = read_controls_csv(path, offset_s=1.5)
    assert s.times_us.tolist() == [1_500_000, 1_600_000, 1_700_000]
    assert s.values.tolist() == read_controls_csv(path).values.tolist()
    assert not s.at(1_499_999).in_log
    assert s.at(1_500_000).command == Command(0.1, 0.2, 0.3, 0.4)
    back = s.shifted(-1.5)
    assert back.times_us.tolist() == [0, 100_000, 200_000]
    assert back.hold_us == s.hold_us
    assert back.source == s.source
    # the original is unchanged
    assert s.times_us.tolist() == [1_500_000, 1_600_000, 1_700_000]


def test_negative_offset_and_rounding(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, GOOD), offset_s=-0.0000004)
    assert s.times_us.tolist() == [0, 100_000, 200_000]
    s = read_controls_csv(write(tmp_path, GOOD), offset_s=-0.25)
    assert s.times_us.tolist() == [-250_000, -150_000, -50_000]


@pytest.mark.parametrize("offset", [math.nan, math.inf, -math.inf, 2e7])
def test_bad_offset(tmp_path: Path, offset: float) -> None:
    with pytest.raises(ConfigError, match="offset"):
        read_controls_csv(write(tmp_path, GOOD), offset_s=offset)


def test_time_rounded_to_microseconds(tmp_path: Path) -> None:
    text = HEADER + "0.0000004,0,0,0,0\n0.0000006,0,0,0,0\n1.2345675,0,0,0,0\n"
    s = read_controls_csv(write(tmp_path, text))
    assert s.times_us.tolist() == [0, 1, round(1.2345675 * 1e6)]


def test_extra_columns_and_column_order(tmp_path: Path) -> None:
    text = (
        "battery,altitude,yaw,note,time,pitch,roll\n"
        "12.1,0.4,0.3,hello,0.0,0.2,0.1\n"
        "12.0,0.8,0.7,world,0.5,0.6,0.5\n"
    )
    s = read_controls_csv(write(tmp_path, text))
    assert s.times_us.tolist() == [0, 500_000]
    assert s.values.tolist() == [[0.1, 0.2, 0.3, 0.4], [0.5, 0.6, 0.7, 0.8]]


def test_bom_whitespace_comments_crlf_and_trailing_blank_lines(tmp_path: Path) -> None:
    text = (
        "\ufeff# recorded by the flight controller\r\n"
        "#another comment\r\n"
        "\r\n"
        "  time , roll ,pitch,\tyaw , altitude  \r\n"
        " 0.0 ,  0.1,0.2 ,0.3, 0.4 \r\n"
        "1e-1,-5E-1,+0,.5,1.\r\n"
        "\r\n"
        "   \r\n"
    )
    s = read_controls_csv(write(tmp_path, text))
    assert s.times_us.tolist() == [0, 100_000]
    assert s.values.tolist() == [[0.1, 0.2, 0.3, 0.4], [-0.5, 0.0, 0.5, 1.0]]


def test_last_line_without_newline(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, HEADER + "0,0.1,0.2,0.3,0.4"))
    assert s.values.tolist() == [[0.1, 0.2, 0.3, 0.4]]


def test_quoted_fields(tmp_path: Path) -> None:
    text = 'time,roll,pitch,yaw,altitude,note\n0,"0.1",0.2,0.3,0.4,"a, b"\n'
    s = read_controls_csv(write(tmp_path, text))
    assert s.values.tolist() == [[0.1, 0.2, 0.3, 0.4]]


def test_negative_times_allowed(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, HEADER + "-2,0,0,0,0\n-1,0.5,0,0,0\n"))
    assert s.times_us.tolist() == [-2_000_000, -1_000_000]
    assert s.at(-1_500_000).command.roll == 0.0
    assert s.at(-1_000_000).command.roll == 0.5


def test_duplicate_times_last_row_wins(tmp_path: Path) -> None:
    text = HEADER + (
        "0.0,0.1,0,0,0\n"
        "0.1,0.2,0,0,0\n"
        "0.1,0.3,0,0,0\n"
        "0.1,0.4,0,0,0\n"
        "0.2,0.5,0,0,0\n"
    )
    s = read_controls_csv(write(tmp_path, text))
    assert len(s) == 5
    assert s.at(99_999).command.roll == 0.1
    assert s.at(100_000).command.roll == 0.4
    assert s.at(199_999).command.roll == 0.4
    assert s.at(200_000).command.roll == 0.5
    assert s.hold_us == 100_000  # zero intervals between duplicates do not count
    values, in_log = s.values_at(np.array([100_000], dtype=np.int64))
    assert values[0, 0] == 0.4
    assert in_log.tolist() == [True]


def test_series_arrays_are_read_only(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, GOOD))
    with pytest.raises(ValueError):
        s.times_us[0] = 5
    with pytest.raises(ValueError):
        s.values[0, 0] = 0.5


# ----------------------------------------------------------- values_at


def test_values_at_matches_at(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, GOOD))
    ts = np.arange(-50_000, 400_000, 7_919, dtype=np.int64)
    values, in_log = s.values_at(ts)
    assert values.shape == (ts.size, 4)
    assert in_log.shape == (ts.size,)
    assert in_log.dtype == np.bool_
    for t, row, inside in zip(ts.tolist(), values, in_log.tolist()):
        sample = s.at(t)
        assert sample.in_log == inside
        assert sample.command.as_array().tolist() == row.tolist()


def test_values_at_empty_and_bad_input(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, GOOD))
    values, in_log = s.values_at(np.array([], dtype=np.int64))
    assert values.shape == (0, 4)
    assert in_log.shape == (0,)
    with pytest.raises(ValueError):
        s.values_at(np.array([0.5]))
    with pytest.raises(ValueError):
        s.values_at(np.zeros((2, 2), dtype=np.int64))


def test_coverage_counts_timestamps_outside_the_log(tmp_path: Path) -> None:
    s = read_controls_csv(write(tmp_path, GOOD))  # span [0, 300_000]
    ts = np.array([-1, 0, 150_000, 300_000, 300_001, 900_000], dtype=np.int64)
    assert coverage(s, ts) == 3
    assert coverage(s, np.array([], dtype=np.int64)) == 0


# ------------------------------------------------------ constructor checks


def test_constructor_validation() -> None:
    zeros = np.zeros((2, 4))
    with pytest.raises(ControlLogError, match=r"^src: no data rows$"):
        ControlSeries(np.array([], dtype=np.int64), np.zeros((0, 4)), "src")
    with pytest.raises(ControlLogError, match=r"^src: sample 1: time goes backwards"):
        ControlSeries(np.array([5, 4]), zeros, "src")
    with pytest.raises(ControlLogError, match=r"^src: sample 1: yaw = nan"):
        ControlSeries(np.array([4, 5]), np.array([[0, 0, 0, 0], [0, 0, np.nan, 0]]), "src")
    with pytest.raises(ControlLogError, match=r"^src: sample 0: roll = 2.0"):
        ControlSeries(np.array([4, 5]), np.array([[2.0, 0, 0, 0], [0, 0, 0, 0]]), "src")
    with pytest.raises(ValueError):
        ControlSeries(np.array([0.0, 1.0]), zeros, "src")
    with pytest.raises(ValueError):
        ControlSeries(np.array([0, 1]), np.zeros((2, 3)), "src")
    with pytest.raises(ValueError):
        ControlSeries(np.array([0, 1, 2]), zeros, "src")


# ------------------------------------------------------------ error texts


def test_no_such_file(tmp_path: Path) -> None:
    path = tmp_path / "c.csv"
    assert error_of(path) == f"{path}: no such file"


def test_is_a_directory(tmp_path: Path) -> None:
    path = tmp_path / "c.csv"
    path.mkdir()
    assert error_of(path) == f"{path}: is a directory"


def test_not_utf8(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER.encode() + b"0,0,0,0,0\n0.1,\xff\xfe,0,0,0\n")
    assert error_of(path) == f"{path} line 3: not valid UTF-8 text"


@pytest.mark.parametrize("text", ["", "\n\n", "   \n", "# only a comment\n", "\ufeff"])
def test_empty_file(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, text)
    assert error_of(path) == f"{path}: empty file (no header)"


def test_missing_columns(tmp_path: Path) -> None:
    path = write(tmp_path, "time, roll ,pitch\n0,0,0\n")
    assert error_of(path) == (
        f"{path}: missing column(s) 'yaw', 'altitude' (header has: time, roll, pitch)"
        "; name your columns with --map, e.g. --map 'yaw=COLUMN,altitude=COLUMN' (a factor scales: yaw=0.01*yaw_deg)"
    )


def test_header_names_are_case_sensitive(tmp_path: Path) -> None:
    path = write(tmp_path, "Time,roll,pitch,yaw,altitude\n0,0,0,0,0\n")
    assert error_of(path) == (
        f"{path}: missing column(s) 'time' (header has: Time, roll, pitch, yaw, altitude)"
        "; name your columns with --map, e.g. --map 'time=Time' (a factor scales: yaw=0.01*yaw_deg)"
    )


def test_duplicate_column(tmp_path: Path) -> None:
    path = write(tmp_path, "time,roll,pitch,yaw,altitude,roll\n0,0,0,0,0,0\n")
    assert error_of(path) == f"{path} line 1: column 'roll' appears more than once"


def test_not_a_number(tmp_path: Path) -> None:
    rows = "".join(f"0.{i},0,0,0,0\n" for i in range(5))
    path = write(tmp_path, "# comment\n" + HEADER + rows + "0.5,0, abc ,0,0\n")
    assert error_of(path) == f"{path} line 8: column 'pitch' is not a number: 'abc'"


@pytest.mark.parametrize("text", ["", "1_000", "0x1", "1,5", "--1", "1e", "٣"])
def test_not_a_number_variants(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, "time,roll,pitch,yaw,altitude,x\n" + f'0,"{text}",0,0,0,0\n')
    assert error_of(path) == f"{path} line 2: column 'roll' is not a number: {text!r}"


def test_long_value_is_clipped_in_message(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "0," + "x" * 5000 + ",0,0,0\n")
    message = error_of(path)
    assert message.startswith(f"{path} line 2: column 'roll' is not a number: 'xxx")
    assert len(message) < len(str(path)) + 200


@pytest.mark.parametrize("word", ["nan", "NaN", " -nan "])
def test_nan(tmp_path: Path, word: str) -> None:
    rows = "".join(f"0.{i},0,0,0,0\n" for i in range(5))
    path = write(tmp_path, HEADER + rows + f"0.5,0,{word},0,0\n")
    assert error_of(path) == f"{path} line 7: column 'pitch' is NaN"


@pytest.mark.parametrize("word", ["inf", "-inf", "Infinity", "1e999"])
def test_not_finite(tmp_path: Path, word: str) -> None:
    path = write(tmp_path, HEADER + f"0,0,0,{word},0\n")
    assert error_of(path) == f"{path} line 2: column 'yaw' is not finite"


def test_time_nan_and_inf(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "nan,0,0,0,0\n")
    assert error_of(path) == f"{path} line 2: column 'time' is NaN"
    path = write(tmp_path, HEADER + "inf,0,0,0,0\n")
    assert error_of(path) == f"{path} line 2: column 'time' is not finite"


def test_time_too_large(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "2e7,0,0,0,0\n")
    assert error_of(path) == (
        f"{path} line 2: column 'time' = 20000000.0 s is out of range (|time| must be <= 1e+07 s)"
    )
    path = write(tmp_path, HEADER + "-1e7,0,0,0,0\n")
    assert read_controls_csv(path).times_us.tolist() == [-10_000_000_000_000]


def test_time_goes_backwards(tmp_path: Path) -> None:
    rows = "".join(f"{i / 10:.1f},0,0,0,0\n" for i in range(14))  # lines 2..15, up to 1.3 s
    path = write(tmp_path, HEADER + rows + "1.2,0,0,0,0\n")
    assert error_of(path) == f"{path} line 16: time goes backwards (1.20 s after 1.30 s)"


def test_time_goes_backwards_by_a_microsecond(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "1.234567,0,0,0,0\n1.234566,0,0,0,0\n")
    assert error_of(path) == f"{path} line 3: time goes backwards (1.234566 s after 1.234567 s)"


def test_outside_unit_range(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "0,0,0,0,0\n0.1,0,0,0,0\n0.2,1.7,0,0,0\n")
    assert error_of(path) == (f"{path} line 4: column 'roll' = 1.7 is outside [-1, 1] (commands are normalised; "
                              "scale the column with --map, e.g. --map 'roll=0.5*roll')")
    path = write(tmp_path, HEADER + "0,0,0,0,-1.0000001\n")
    assert error_of(path).startswith(f"{path} line 2: column 'altitude' = -1.0000001 is outside [-1, 1]")
    # a stick in percent and an RC pulse in microseconds: the --map item that fits each
    path = write(tmp_path, HEADER + "0,45,0,0,0\n")
    assert error_of(path).endswith("--map 'roll=0.02*roll')")
    path = write(tmp_path, HEADER + "0,0,0,0,1500\n")
    assert error_of(path).endswith("--map 'altitude=(altitude-1500)/500')")


def test_wrong_field_count(tmp_path: Path) -> None:
    text = "time,roll,pitch,yaw,altitude,x\n" + "0,0,0,0,0,0\n" * 3 + "1,2,3\n"
    path = write(tmp_path, text)
    assert error_of(path) == f"{path} line 5: expected 6 fields, found 3"
    path = write(tmp_path, HEADER + "0,0,0,0,0,\n")
    assert error_of(path) == f"{path} line 2: expected 5 fields, found 6"


def test_no_data_rows(tmp_path: Path) -> None:
    path = write(tmp_path, "# log\n" + HEADER + "\n\n")
    assert error_of(path) == f"{path}: no data rows"


def test_blank_line_inside_data(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "0,0,0,0,0\n\n1,0,0,0,0\n")
    assert error_of(path) == (
        f"{path} line 3: blank line inside the data (allowed only at the end)"
    )


def test_comment_after_header(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "0,0,0,0,0\n# late comment\n")
    assert error_of(path) == f"{path} line 3: comment lines are allowed only before the header"


def test_line_numbers_count_comments_and_quoted_newlines(tmp_path: Path) -> None:
    text = (
        "# one\n#two\n\n"
        "time,roll,pitch,yaw,altitude,note\n"  # line 4
        '0,0,0,0,0,"multi\nline"\n'  # lines 5-6
        "1,0,0,0,x,y\n"  # line 7
    )
    path = write(tmp_path, text)
    assert error_of(path) == f"{path} line 7: column 'altitude' is not a number: 'x'"


def test_malformed_csv(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + '0,"0.1"x,0,0,0\n')
    assert error_of(path).startswith(f"{path} line 2: malformed CSV (")


def test_field_over_csv_limit(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "0," + "1" * 200_000 + ",0,0,0\n")
    limit = csv.field_size_limit()
    assert error_of(path) == f"{path} line 2: field longer than {limit} characters"


def test_line_too_long(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + "0,0,0,0,0\n" + "0" * (MAX_LINE_BYTES + 1) + "\n")
    assert error_of(path) == f"{path} line 3: line too long (more than {MAX_LINE_BYTES} bytes)"
    # no newline at all (and not at the end of the file either)
    path = write(tmp_path, b"x" * (3 * MAX_LINE_BYTES))
    assert error_of(path) == f"{path} line 1: line too long (more than {MAX_LINE_BYTES} bytes)"


def test_line_of_exactly_max_length_is_accepted(tmp_path: Path) -> None:
    # 16 extra fields of 64 KiB each (one such field stays under csv's field limit)
    fields = ["0"] * 5 + ["y" * (MAX_LINE_BYTES // 16 - 2)] * 16
    fields[-1] += "y" * (MAX_LINE_BYTES - len(",".join(fields)))
    line = ",".join(fields)
    assert len(line) == MAX_LINE_BYTES
    header = "time,roll,pitch,yaw,altitude" + "".join(f",x{i}" for i in range(16))
    text = header + "\r\n" + line + "\r\n"
    assert len(s := read_controls_csv(write(tmp_path, text))) == 1
    assert s.times_us.tolist() == [0]


def test_nul_bytes(tmp_path: Path) -> None:
    path = write(tmp_path, b"\x00" * 1000)
    assert error_of(path).startswith(f"{path}: missing column(s) 'time', 'roll'")
    path = write(tmp_path, HEADER.encode() + b"0,\x00,0,0,0\n")
    assert error_of(path) == f"{path} line 2: column 'roll' is not a number: '\\x00'"


def test_header_with_control_characters_stays_one_line(tmp_path: Path) -> None:
    path = write(tmp_path, 'a,"b\nc",d\n')
    message = error_of(path)
    assert "\n" not in message
    assert message == (
        f"{path}: missing column(s) 'time', 'roll', 'pitch', 'yaw', 'altitude' "
        "(header has: a, 'b\\nc', d)"
        "; name your columns with --map, e.g. --map 'time=COLUMN,roll=COLUMN,pitch=COLUMN' (a factor scales: yaw=0.01*yaw_deg)"
    )


# ------------------------------------------------------------- properties

NO_FIXTURE_RESET = [HealthCheck.function_scoped_fixture]


@settings(max_examples=80, deadline=None, suppress_health_check=NO_FIXTURE_RESET)
@given(data=st.binary(max_size=600), prefix=st.sampled_from([b"", HEADER.encode()]))
def test_random_bytes_raise_only_control_log_error(
    tmp_path: Path, data: bytes, prefix: bytes
) -> None:
    path = write(tmp_path, prefix + data)
    try:
        s = read_controls_csv(path)
    except ControlLogError as exc:
        assert str(exc).startswith(str(path))
        assert "\n" not in str(exc)
    else:
        assert len(s) >= 1


CSV_ALPHABET = st.sampled_from(list("0123456789.,-+eE \n\r\"#naif\x00\ufeff") + ["time", "roll"])


@settings(max_examples=80, deadline=None, suppress_health_check=NO_FIXTURE_RESET)
@given(text=st.lists(CSV_ALPHABET, max_size=200).map("".join))
def test_csv_like_text_raises_only_control_log_error(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, HEADER + text)
    try:
        read_controls_csv(path)
    except ControlLogError as exc:
        assert str(exc).startswith(str(path))
        assert "\n" not in str(exc)


ANY_FLOAT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1.0, max_value=1.0),
    st.sampled_from([1e7, -1e7, 1e7 + 1, 1.0, -1.0, 1.0000000000000002, 0.0, -0.0]),
)
ROW = st.tuples(ANY_FLOAT, ANY_FLOAT, ANY_FLOAT, ANY_FLOAT, ANY_FLOAT)


def expected_ok(rows: list[tuple[float, float, float, float, float]]) -> bool:
    """The reader's acceptance rule, written independently."""
    if not rows:
        return False
    prev = None
    for t, *cmds in rows:
        if not math.isfinite(t) or abs(t) > 1e7:
            return False
        if not all(math.isfinite(c) and -1.0 <= c <= 1.0 for c in cmds):
            return False
        t_us = round(t * 1e6)
        if prev is not None and t_us < prev:
            return False
        prev = t_us
    return True


@settings(max_examples=100, deadline=None, suppress_health_check=NO_FIXTURE_RESET)
@given(
    rows=st.one_of(
        st.lists(ROW, max_size=8),
        # mostly valid rows with sorted times, so that acceptance is exercised too
        st.lists(
            st.tuples(
                st.floats(-100, 100),
                *[st.floats(-1.0, 1.0)] * 4,
            ),
            min_size=1,
            max_size=8,
        ).map(lambda rs: sorted(rs)),
    )
)
def test_random_float_rows(
    tmp_path: Path, rows: list[tuple[float, float, float, float, float]]
) -> None:
    text = HEADER + "".join(",".join(repr(v) for v in row) + "\n" for row in rows)
    path = write(tmp_path, text)
    try:
        s = read_controls_csv(path)
    except ControlLogError as exc:
        assert str(exc).startswith(str(path))
        assert not expected_ok(rows), str(exc)
    else:
        assert expected_ok(rows)
        assert s.times_us.tolist() == [round(r[0] * 1e6) for r in rows]
        assert s.values.tolist() == [list(r[1:]) for r in rows]


@st.composite
def series_and_times(draw: st.DrawFn) -> tuple[ControlSeries, npt.NDArray[np.int64]]:
    """A random series (duplicates likely) and timestamps around its span."""
    steps = draw(st.lists(st.sampled_from([0, 0, 1, 7, 33, 100, 1000]), min_size=0, max_size=20))
    start = draw(st.integers(-10_000, 10_000))
    times = np.cumsum([start, *steps]).astype(np.int64)
    values = draw(
        st.lists(
            st.tuples(*[st.floats(-1.0, 1.0)] * 4), min_size=times.size, max_size=times.size
        )
    )
    s = ControlSeries(times, np.array(values, dtype=np.float64).reshape(-1, 4), "prop")
    lo, hi = int(times[0]) - 50, int(times[-1]) + s.hold_us + 50
    ts = draw(st.lists(st.integers(lo, hi), max_size=30))
    extra = [int(times[0]) - 1, int(times[0]), s.end_us, s.end_us + 1, *times.tolist()]
    return s, np.array(ts + extra, dtype=np.int64)


@settings(max_examples=100, deadline=None)
@given(case=series_and_times())
def test_values_at_agrees_with_at(case: tuple[ControlSeries, npt.NDArray[np.int64]]) -> None:
    s, ts = case
    values, in_log = s.values_at(ts)
    for i, t in enumerate(ts.tolist()):
        sample = s.at(t)
        assert sample.in_log == bool(in_log[i])
        assert sample.command.as_array().tolist() == values[i].tolist()
        assert sample.in_log == (s.start_us <= t <= s.end_us)
        if not sample.in_log:
            assert sample.command == ZERO_COMMAND
        else:
            # zero-order hold: the last row with time <= t
            last = int(np.nonzero(s.times_us <= t)[0][-1])
            assert sample.command.as_array().tolist() == s.values[last].tolist()
    assert coverage(s, ts) == int(np.count_nonzero(~in_log))


@settings(max_examples=100, deadline=None)
@given(case=series_and_times(), data=st.data())
def test_at_is_causal(case: tuple[ControlSeries, npt.NDArray[np.int64]], data: st.DataObject) -> None:
    s, ts = case
    cut = data.draw(st.integers(s.start_us, int(s.times_us[-1])), label="cut")
    keep = s.times_us <= cut  # remove every sample after the cut
    truncated = ControlSeries(s.times_us[keep], s.values[keep], "truncated")
    last_kept = int(truncated.times_us[-1])
    for t in ts.tolist():
        if t <= last_kept:
            assert truncated.at(t) == s.at(t)
    assert truncated.at(last_kept) == s.at(last_kept)


# --- commands over a frame interval (mean_between) ---------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(case=series_and_times(), data=st.data())
def test_mean_between_is_the_time_average_of_the_held_commands(
    case: tuple[ControlSeries, npt.NDArray[np.int64]], data: st.DataObject
) -> None:
    s, _ = case
    t0 = data.draw(st.integers(int(s.times_us[0]) - 60, s.end_us + 60), label="t0")
    t1 = t0 + data.draw(st.integers(1, 300), label="length")
    # The held command is constant over each whole microsecond [t, t + 1): its integral over
    # (t0, t1] is the sum of at(t) for t = t0 .. t1 - 1, with the log's end (held up to end_us) at zero.
    ts = np.arange(t0, t1, dtype=np.int64)
    values, _ = s.values_at(ts)
    values[ts >= s.end_us] = 0.0
    np.testing.assert_allclose(s.mean_between(t0, t1), values.mean(axis=0), atol=1e-12)
    # An empty interval is the command held there.
    assert s.mean_between(t1, t1).tolist() == s.at(t1).command.as_array().tolist()


def test_mean_between_counts_a_sample_for_the_part_of_the_interval_after_it() -> None:
    s = ControlSeries(np.array([0, 1000, 2000, 3000], dtype=np.int64),
                      np.array([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0.5, 0, 0], [0, 0, 0, 0]], dtype=np.float64), "steps")
    np.testing.assert_allclose(s.mean_between(500, 1500), [0.5, 0, 0, 0])  # a step in mid-interval: half of it
    np.testing.assert_allclose(s.mean_between(1000, 3000), [1, 0.25, 0, 0])
    np.testing.assert_allclose(s.mean_between(-1000, 1000), [0, 0, 0, 0])  # before the log: zero
    np.testing.assert_allclose(s.mean_between(3500, 5000), [0, 0, 0, 0])  # after its end: zero
    np.testing.assert_allclose(s.mean_between(1500, 2500), [1, 0.25, 0, 0])


@settings(max_examples=60, deadline=None)
@given(case=series_and_times(), data=st.data())
def test_mean_between_is_causal(case: tuple[ControlSeries, npt.NDArray[np.int64]], data: st.DataObject) -> None:
    """Frame k's interval uses commands up to its own time only: samples after ``t1`` change nothing."""
    s, _ = case
    cut = data.draw(st.integers(s.start_us, int(s.times_us[-1])), label="cut")
    keep = s.times_us <= cut
    truncated = ControlSeries(s.times_us[keep], s.values[keep], "truncated")
    last_kept = int(truncated.times_us[-1])
    t1 = data.draw(st.integers(s.start_us - 50, last_kept), label="t1")
    t0 = t1 - data.draw(st.integers(0, 300), label="length")
    assert truncated.mean_between(t0, t1).tolist() == s.mean_between(t0, t1).tolist()
