"""stabcli.io.records: the params CSV columns, one row, the writer, and reading poses back."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np
import pytest

from stabcli.errors import InputError
from stabcli.geometry import Similarity
from stabcli.io.records import (
    PARAMS_COLUMNS,
    PARAMS_HEADER,
    RUN_COLUMNS,
    ParamsWriter,
    params_row,
    read_params_csv,
    read_params_poses,
    read_truth_csv,
)
from stabcli.types import FrameResult, MotionEstimate, Status

POSES = ("raw", "acc", "intended", "corr")
EXPECTED_HEADER = [
    "frame", "time_s", "status", "features", "matches", "inliers", "cost",
    *[f"{p}_{q}" for p in POSES for q in ("angle_deg", "scale", "x_px", "y_px")],
    "bounded", "zoom", "cmd_roll", "cmd_pitch", "cmd_yaw", "cmd_altitude", "cmd_in_log",
    "weight_angle", "weight_scale", "weight_x", "weight_y",
]


def _result(k: int = 7, **over: object) -> FrameResult:
    fields: dict[str, object] = {
        "index": k,
        "timestamp_us": 1_234_567,
        "status": Status.OK,
        "estimate": MotionEstimate(Status.OK, Similarity(), None, features=321, matches=200, inliers=150, cost=3.14159),
        "raw": Similarity(math.radians(0.5), math.log(1.01), 1.5, -2.25),
        "accumulated": Similarity(math.radians(-2.0), math.log(0.98), 100.0, -50.5),
        "intended": Similarity(math.radians(-1.75), math.log(0.99), 98.12345, -48.0),
        "correction": Similarity(math.radians(-0.25), math.log(0.99 / 0.98), 1.87656, -2.5),
        "command": np.array([0.5, -0.25, 0.0, 1.0]),
        "command_in_log": True,
        "control_weight": {"scale": 1.0, "x": 0.25, "y": 0.0},
        "bounded": True,
        "zoom": 1.0412345,
    }
    fields.update(over)
    return FrameResult(**fields)  # type: ignore[arg-type]


# --- columns ----------------------------------------------------------------------------------------------------


def test_header_is_the_documented_format() -> None:
    assert PARAMS_HEADER == EXPECTED_HEADER
    assert PARAMS_HEADER == [c.name for c in PARAMS_COLUMNS]
    assert len(set(PARAMS_HEADER)) == len(PARAMS_HEADER)
    assert all(c.doc for c in PARAMS_COLUMNS)
    units = {c.name: c.unit for c in PARAMS_COLUMNS}
    assert units["corr_angle_deg"] == "deg" and units["corr_scale"] == "factor" and units["corr_x_px"] == "px"
    assert [name for name, _, _ in RUN_COLUMNS] == ["controls_offset_s", "offset_method"]
    assert not set(PARAMS_HEADER) & {name for name, _, _ in RUN_COLUMNS}


def test_params_row_known_values() -> None:
    row = dict(zip(PARAMS_HEADER, params_row(_result()), strict=True))
    assert row == {
        "frame": 7, "time_s": "1.234567", "status": "ok", "features": 321, "matches": 200, "inliers": 150,
        "cost": "3.142",
        "raw_angle_deg": "0.5000", "raw_scale": "1.010000", "raw_x_px": "1.5000", "raw_y_px": "-2.2500",
        "acc_angle_deg": "-2.0000", "acc_scale": "0.980000", "acc_x_px": "100.0000", "acc_y_px": "-50.5000",
        "intended_angle_deg": "-1.7500", "intended_scale": "0.990000", "intended_x_px": "98.1235",
        "intended_y_px": "-48.0000",
        "corr_angle_deg": "-0.2500", "corr_scale": "1.010204", "corr_x_px": "1.8766", "corr_y_px": "-2.5000",
        "bounded": 1, "zoom": "1.041235", "cmd_roll": "0.5000", "cmd_pitch": "-0.2500", "cmd_yaw": "0.0000", "cmd_altitude": "1.0000",
        "cmd_in_log": 1, "weight_angle": "", "weight_scale": "1.000", "weight_x": "0.250", "weight_y": "0.000",
    }


def test_params_row_special_values() -> None:
    r = _result(
        index=0,
        timestamp_us=0,
        status=Status.REFERENCE,
        estimate=MotionEstimate(Status.REFERENCE),  # cost NaN, counts 0
        raw=Similarity(-1e-9, -1e-12, -0.00004, float("nan")),
        command=np.array([-0.00001, 0.0, float("inf"), 0.0]),
        command_in_log=False,
        control_weight={"x": 0.5},  # channels without a model filter
        bounded=False,
    )
    row = dict(zip(PARAMS_HEADER, params_row(r), strict=True))
    assert (row["frame"], row["time_s"], row["status"]) == (0, "0.000000", "reference")
    assert (row["features"], row["matches"], row["inliers"], row["cost"]) == (0, 0, 0, "nan")
    # A value that rounds to zero is written "0...", never "-0...".
    assert (row["raw_angle_deg"], row["raw_scale"], row["raw_x_px"]) == ("0.0000", "1.000000", "0.0000")
    assert row["raw_y_px"] == "nan" and row["cmd_yaw"] == "nan"  # not finite -> "nan"
    assert row["cmd_roll"] == "0.0000"
    assert (row["bounded"], row["cmd_in_log"]) == (0, 0)
    assert (row["weight_angle"], row["weight_scale"], row["weight_x"], row["weight_y"]) == ("", "", "0.500", "")


@pytest.mark.parametrize("status", list(Status))
def test_every_status_is_written_by_its_value(status: Status) -> None:
    row = dict(zip(PARAMS_HEADER, params_row(_result(status=status)), strict=True))
    assert row["status"] == status.value


# --- the writer -------------------------------------------------------------------------------------------------


def test_params_writer_output_parses_back() -> None:
    stream = io.StringIO()
    writer = ParamsWriter(stream, {"controls_offset_s": "0.250000", "offset_method": "auto", "ignored": "x"})
    results = [_result(k, timestamp_us=k * 33_333) for k in range(3)]
    for r in results:
        writer.write(r)
    text = stream.getvalue()
    assert "\r" not in text and text.endswith("\n") and text.count("\n") == 4
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == PARAMS_HEADER + ["controls_offset_s", "offset_method"]
    for r, row in zip(results, rows[1:], strict=True):
        assert row == [str(v) for v in params_row(r)] + ["0.250000", "auto"]
    parsed = list(csv.DictReader(io.StringIO(text)))
    assert [p["time_s"] for p in parsed] == ["0.000000", "0.033333", "0.066666"]


def test_params_writer_without_constants_leaves_the_run_columns_empty() -> None:
    stream = io.StringIO()
    ParamsWriter(stream).write(_result())
    header, row = list(csv.reader(io.StringIO(stream.getvalue())))
    assert header[-2:] == ["controls_offset_s", "offset_method"]
    assert row[-2:] == ["", ""] and len(row) == len(header)


# --- reading back -----------------------------------------------------------------------------------------------


def _write_params(path: Path, results: list[FrameResult]) -> None:
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = ParamsWriter(fh)
        for r in results:
            writer.write(r)


def test_read_params_poses_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    poses = {p: rng.uniform([-0.05, -0.1, -300, -300], [0.05, 0.1, 300, 300], (20, 4)) for p in POSES}
    results = [
        _result(k, raw=Similarity.from_array(poses["raw"][k]), accumulated=Similarity.from_array(poses["acc"][k]),
                intended=Similarity.from_array(poses["intended"][k]), correction=Similarity.from_array(poses["corr"][k]))
        for k in range(20)
    ]
    path = tmp_path / "f.params.csv"
    _write_params(path, results)
    assert len(read_params_csv(path)) == 20
    for prefix in POSES:
        got = read_params_poses(path, prefix)
        assert got.shape == (20, 4)
        # Written with 4 decimals (degrees, px) and 6 (scale factor): read back to that precision.
        np.testing.assert_allclose(got[:, 0], poses[prefix][:, 0], atol=math.radians(0.5e-4) + 1e-12)
        np.testing.assert_allclose(got[:, 1], poses[prefix][:, 1], atol=0.6e-6 / 0.9)
        np.testing.assert_allclose(got[:, 2:], poses[prefix][:, 2:], atol=0.5e-4 + 1e-9)
    np.testing.assert_array_equal(read_params_poses(path), read_params_poses(path, "corr"))


def test_read_params_poses_known_values(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_text("frame,corr_angle_deg,corr_scale,corr_x_px,corr_y_px\n0,90,1,0,0\n1,-45,2.5,3.5,-4\n")
    got = read_params_poses(path)
    np.testing.assert_allclose(got, [[math.pi / 2, 0.0, 0.0, 0.0], [-math.pi / 4, math.log(2.5), 3.5, -4.0]])


@pytest.mark.parametrize(
    ("text", "detail"),
    [
        ("frame,corr_angle_deg,corr_scale,corr_x_px\n0,0,1,0\n", "'corr_y_px'"),  # a column missing
        ("a,b\n1,2\n", "'corr_angle_deg'"),  # not a params CSV at all
        ("frame,corr_angle_deg,corr_scale,corr_x_px,corr_y_px\n0,0,1,0,abc\n", "abc"),  # not a number
        ("frame,corr_angle_deg,corr_scale,corr_x_px,corr_y_px\n0,0,0,0,0\n", "math domain error"),  # scale 0
        ("frame,corr_angle_deg,corr_scale,corr_x_px,corr_y_px\n0,0,-1,0,0\n", "math domain error"),
        ("frame,corr_angle_deg,corr_scale,corr_x_px,corr_y_px\n0,0,1,0,0\n1,0,1,0\n", "row 2 has too few fields"),
    ],
)
def test_read_params_poses_errors(tmp_path: Path, text: str, detail: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_params_poses(path)
    message = str(info.value)
    assert message.startswith(f"{path}: not a stabcli corr CSV (")
    assert detail in message


def test_read_params_poses_of_a_binary_file_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_bytes(b"\xff\xfe\x00\x01 not text")
    with pytest.raises(InputError, match="not a stabcli CSV"):
        read_params_poses(path)


def test_read_params_poses_of_a_header_only_csv_has_shape_0_by_4(tmp_path: Path) -> None:
    path = tmp_path / "empty.params.csv"
    _write_params(path, [])
    assert read_params_poses(path).shape == (0, 4)


def test_read_params_poses_names_the_prefix(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    _write_params(path, [_result()])
    with pytest.raises(InputError, match="not a stabcli true CSV"):
        read_params_poses(path, "true")


def test_read_truth_csv_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "truth.csv"
    path.write_text(
        "frame,time_s,true_angle_deg,true_scale,true_x_px,true_y_px,"
        "intended_angle_deg,intended_scale,intended_x_px,intended_y_px\n"
        "0,0.000000,0.000000,1.00000000,0.0000,0.0000,0.000000,1.00000000,0.0000,0.0000\n"
        "1,0.033333,1.500000,1.02000000,2.5000,-1.0000,1.000000,1.01000000,2.0000,-0.5000\n"
    )
    true, intended = read_truth_csv(path)
    np.testing.assert_allclose(true, [[0, 0, 0, 0], [math.radians(1.5), math.log(1.02), 2.5, -1.0]])
    np.testing.assert_allclose(intended, [[0, 0, 0, 0], [math.radians(1.0), math.log(1.01), 2.0, -0.5]])


def test_read_truth_csv_errors(tmp_path: Path) -> None:
    path = tmp_path / "truth.csv"
    path.write_text("frame,true_angle_deg,true_scale,true_x_px,true_y_px\n0,0,1,0,0\n")
    with pytest.raises(InputError, match="not a stabcli intended CSV"):
        read_truth_csv(path)
    params = tmp_path / "p.csv"
    _write_params(params, [_result()])  # a params CSV has intended_* but no true_*
    with pytest.raises(InputError, match="not a stabcli true CSV"):
        read_truth_csv(params)
