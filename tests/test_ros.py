"""Tests for :mod:`stabcli.io.logs.ros`: control commands from ROS logs."""

from __future__ import annotations

import json
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.csvlog import read_controls_csv, read_csv_mapped
from stabcli.io.logs.mapping import CSV_MAPPING, DEFAULT_MAPPING, Mapping, Source, parse_mapping
from stabcli.io.logs.reader import detect_format, read_controls, read_ros_controls

pytest.importorskip("mcap")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

EPOCH_NS = 1_700_000_000_123_456_789  # an arbitrary absolute log clock
STEP_NS = 20_000_000  # 50 Hz

VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
SEP = "=" * 80 + "\n"
TWIST_MSGDEF = (
    "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n"
    f"{SEP}MSG: geometry_msgs/Vector3\n{VECTOR3}"
)
TWIST_STAMPED_MSGDEF = (
    "std_msgs/Header header\ngeometry_msgs/Twist twist\n"
    f"{SEP}MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    f"{SEP}MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    f"{SEP}MSG: geometry_msgs/Twist\n{TWIST_MSGDEF}"
)
STRING_MSGDEF = "string data\n"

# (linear.x, linear.y, linear.z, angular.z) per message
COMMANDS: list[tuple[float, float, float, float]] = [
    (0.0, 0.0, 0.0, 0.0),
    (0.5, 0.25, -0.1, 0.3),
    (-0.2, -0.5, 0.4, -0.6),
    (1.0, 1.0, 1.0, 1.0),
    (0.1, 0.0, 0.0, -1.0),
]


def twist_dict(lx: float, ly: float, lz: float, az: float) -> dict[str, Any]:
    return {"linear": {"x": lx, "y": ly, "z": lz}, "angular": {"x": 0.0, "y": 0.0, "z": az}}


def expected_default(cmds: Sequence[tuple[float, float, float, float]]) -> np.ndarray:
    """roll=-linear.y, pitch=linear.x, yaw=-angular.z, altitude=linear.z."""
    return np.array([[-ly, lx, -az, lz] for lx, ly, lz, az in cmds], dtype=np.float64)


def write_mcap(
    path: Path,
    cmds: Sequence[tuple[float, float, float, float]] = COMMANDS,
    *,
    topic: str = "/cmd_vel",
    stamped: bool = False,
    stamps_ns: Sequence[int] | None = None,
    log_times_ns: Sequence[int] | None = None,
    extra_topics: bool = True,
) -> Path:
    """An MCAP written by mcap-ros2-support with Twist(Stamped) messages."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as fh:
        writer = Writer(fh)
        if stamped:
            schema = writer.register_msgdef("geometry_msgs/msg/TwistStamped", TWIST_STAMPED_MSGDEF)
        else:
            schema = writer.register_msgdef("geometry_msgs/msg/Twist", TWIST_MSGDEF)
        if extra_topics:
            string = writer.register_msgdef("std_msgs/msg/String", STRING_MSGDEF)
            vec = writer.register_msgdef("geometry_msgs/msg/Vector3", VECTOR3)
            writer.write_message("/status", string, {"data": "armed"}, log_time=EPOCH_NS - 5)
            writer.write_message("/wind", vec, {"x": 1.0, "y": 2.0, "z": 3.0}, log_time=EPOCH_NS - 4)
        for i, cmd in enumerate(cmds):
            log_ns = log_times_ns[i] if log_times_ns is not None else EPOCH_NS + i * STEP_NS
            msg: dict[str, Any] = twist_dict(*cmd)
            if stamped:
                stamp = stamps_ns[i] if stamps_ns is not None else log_ns - 7_000_000
                msg = {
                    "header": {
                        "stamp": {"sec": stamp // 1_000_000_000, "nanosec": stamp % 1_000_000_000},
                        "frame_id": "base_link",
                    },
                    "twist": msg,
                }
            writer.write_message(topic, schema, msg, log_time=log_ns)
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def write_raw_mcap(path: Path, channels: Sequence[tuple[str, str, str, str, bytes]],
                   messages: Sequence[tuple[int, int, bytes]], *, chunked: bool = True) -> Path:
    """An MCAP written with the plain mcap writer.

    ``channels``: (topic, message_encoding, schema_name, schema_encoding,
    schema_data); schema_name "" for no schema. ``messages``: (channel
    index, log_time, data).
    """
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.NONE, use_chunking=chunked)
        writer.start(profile="", library="stabcli-tests")
        ids = []
        for topic, msg_enc, sname, senc, sdata in channels:
            sid = writer.register_schema(sname, senc, sdata) if sname else 0
            ids.append(writer.register_channel(topic=topic, message_encoding=msg_enc, schema_id=sid))
        for i, (ch, t, data) in enumerate(messages):
            writer.add_message(channel_id=ids[ch], log_time=t, publish_time=t, sequence=i, data=data)
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def _typestore(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _twist_obj(store: Any, cmd: tuple[float, float, float, float]) -> Any:
    twist = store.types["geometry_msgs/msg/Twist"]
    vec = store.types["geometry_msgs/msg/Vector3"]
    lx, ly, lz, az = cmd
    return twist(linear=vec(x=lx, y=ly, z=lz), angular=vec(x=0.0, y=0.0, z=az))


def write_bag1(path: Path, cmds: Sequence[tuple[float, float, float, float]] = COMMANDS,
               *, msgtype: str = "geometry_msgs/msg/Twist") -> Path:
    from rosbags.rosbag1 import Writer

    store = _typestore(True)
    with Writer(path) as writer:
        other = writer.add_connection("/status", "std_msgs/msg/String", typestore=store)
        string = store.types["std_msgs/msg/String"]
        writer.write(other, EPOCH_NS - 5, store.serialize_ros1(string(data="armed"), "std_msgs/msg/String"))
        conn = writer.add_connection("/cmd_vel", msgtype, typestore=store)
        for i, cmd in enumerate(cmds):
            msg: Any = _twist_obj(store, cmd)
            if msgtype == "std_msgs/msg/String":
                msg = string(data="x")
            elif msgtype == "geometry_msgs/msg/TwistStamped":
                stamp = store.types["builtin_interfaces/msg/Time"](sec=1_600_000_000 + i, nanosec=250_000_000)
                header = store.types["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="base_link")
                msg = store.types[msgtype](header=header, twist=msg)
            writer.write(conn, EPOCH_NS + i * STEP_NS, store.serialize_ros1(msg, msgtype))
    return path


def write_bag2(path: Path, cmds: Sequence[tuple[float, float, float, float]] = COMMANDS,
               *, storage: str = "sqlite3") -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _typestore(False)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=store)
        for i, cmd in enumerate(cmds):
            raw = store.serialize_cdr(_twist_obj(store, cmd), "geometry_msgs/msg/Twist")
            writer.write(conn, EPOCH_NS + i * STEP_NS, raw)
    return path


def expected_times_us(n: int) -> list[int]:
    return [i * STEP_NS // 1000 for i in range(n)]


# ---------------------------------------------------------------- MCAP (CDR)


def test_mcap_twist_values_times_and_signs(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "flight.mcap")
    ros = read_ros_controls(path)
    assert ros.topic == "/cmd_vel"
    assert ros.message_type == "geometry_msgs/msg/Twist"
    assert ros.count == len(COMMANDS) == len(ros.series)
    assert ros.time_source == "log time"
    assert ros.start_ns == EPOCH_NS
    assert ros.format == "mcap"
    assert ros.series.times_us.tolist() == expected_times_us(len(COMMANDS))
    np.testing.assert_array_equal(ros.series.values, expected_default(COMMANDS))
    assert ros.clipped == 0
    assert ros.series.source == str(path)


def test_mcap_sign_convention_one_axis_at_a_time(tmp_path: Path) -> None:
    # ROS: +y left, +angular.z counterclockwise. stabcli: roll > 0 right, yaw > 0 right.
    cmds = [(0.3, 0.0, 0.0, 0.0), (0.0, 0.4, 0.0, 0.0), (0.0, 0.0, 0.5, 0.0), (0.0, 0.0, 0.0, 0.6)]
    ros = read_ros_controls(write_mcap(tmp_path / "axes.mcap", cmds))
    v = ros.series.values
    assert v[0].tolist() == [0.0, 0.3, 0.0, 0.0]  # forward -> pitch +
    assert v[1].tolist() == [-0.4, 0.0, 0.0, 0.0]  # left -> roll -
    assert v[2].tolist() == [0.0, 0.0, 0.0, 0.5]  # up -> altitude +
    assert v[3].tolist() == [0.0, 0.0, -0.6, 0.0]  # counterclockwise -> yaw -


def test_mcap_twist_stamped_uses_header_stamp(tmp_path: Path) -> None:
    stamps = [EPOCH_NS - 50_000_000 + k for k in (0, 10_000_000, 30_000_000, 31_000_499, 60_000_500)]
    path = write_mcap(tmp_path / "stamped.mcap", stamped=True, stamps_ns=stamps)
    ros = read_ros_controls(path)
    assert ros.message_type == "geometry_msgs/msg/TwistStamped"
    assert ros.time_source == "header.stamp"
    assert ros.start_ns == stamps[0]
    # rounded to whole microseconds
    assert ros.series.times_us.tolist() == [0, 10_000, 30_000, 31_000, 60_001]
    np.testing.assert_array_equal(ros.series.values, expected_default(COMMANDS))
    # time=log forces the log time
    by_log = read_ros_controls(path, mapping="time=log")
    assert by_log.time_source == "log time"
    assert by_log.start_ns == EPOCH_NS
    assert by_log.series.times_us.tolist() == expected_times_us(len(COMMANDS))


def test_mcap_twist_stamped_zero_stamps_fall_back_to_log_time(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = write_mcap(tmp_path / "zero.mcap", stamped=True, stamps_ns=[0] * len(COMMANDS))
    with caplog.at_level(logging.WARNING, logger="stabcli.io.logs.roscollect"):
        ros = read_ros_controls(path)
    assert ros.time_source == "log time"
    assert ros.start_ns == EPOCH_NS
    assert "header.stamp is zero" in caplog.text


def test_mcap_stamped_out_of_order_is_sorted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    stamps = [EPOCH_NS + k * STEP_NS for k in (0, 2, 1, 3, 4)]
    path = write_mcap(tmp_path / "order.mcap", stamped=True, stamps_ns=stamps)
    with caplog.at_level(logging.WARNING, logger="stabcli.io.logs.roscollect"):
        ros = read_ros_controls(path)
    assert ros.series.times_us.tolist() == expected_times_us(5)
    np.testing.assert_array_equal(ros.series.values, expected_default([COMMANDS[i] for i in (0, 2, 1, 3, 4)]))
    assert "out of header.stamp order" in caplog.text


def test_mcap_mapping_spec_and_twist_prefix(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "map.mcap", stamped=True)
    ros = read_ros_controls(path, mapping="roll=0.5*linear.y, yaw=twist.angular.z,altitude=0")
    lx, ly, _lz, az = np.array(COMMANDS).T
    np.testing.assert_allclose(ros.series.values[:, 0], 0.5 * ly)
    np.testing.assert_allclose(ros.series.values[:, 1], lx)  # default kept
    np.testing.assert_allclose(ros.series.values[:, 2], az)
    np.testing.assert_allclose(ros.series.values[:, 3], 0.0)
    assert ros.mapping.spec() == "roll=0.5*linear.y,pitch=linear.x,yaw=twist.angular.z,altitude=0.0"
    # a Twist accepts the TwistStamped-style path too
    plain = read_ros_controls(write_mcap(tmp_path / "plain.mcap"), mapping="pitch=twist.linear.x")
    np.testing.assert_allclose(plain.series.values[:, 1], lx)


def test_mcap_unknown_field_lists_fields(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "f.mcap")
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path, mapping="roll=linear.w")
    msg = str(err.value)
    assert msg.startswith(f"{path}: topic '/cmd_vel' message 0: no field 'linear.w'")
    assert "linear.x" in msg and "angular.z" in msg


def test_mcap_clipping_counted_and_logged(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cmds = [(2.0, 0.0, 0.0, 0.0), (0.0, -3.0, 0.0, 1.5), (0.2, 0.0, 0.0, 0.0)]
    path = write_mcap(tmp_path / "clip.mcap", cmds)
    with caplog.at_level(logging.WARNING, logger="stabcli.io.logs.series"):
        ros = read_ros_controls(path)
    assert ros.clipped == 3
    assert ros.clipped_by_command == {"roll": 1, "pitch": 1, "yaw": 1, "altitude": 0}
    assert ros.series.values.tolist() == [[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, -1.0, 0.0], [0.0, 0.2, 0.0, 0.0]]
    assert "3 command values outside [-1, 1] clipped" in caplog.text
    # scaling can push values out of range too
    ros2 = read_ros_controls(path, mapping="pitch=10*linear.x")
    assert ros2.clipped_by_command["pitch"] == 2


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_mcap_non_finite_value_names_file_topic_and_index(tmp_path: Path, bad: float) -> None:
    cmds = [(0.0, 0.0, 0.0, 0.0), (0.1, 0.0, 0.0, 0.0), (bad, 0.0, 0.0, 0.0)]
    path = write_mcap(tmp_path / "nan.mcap", cmds)
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: topic '/cmd_vel' message 2: pitch (linear.x = ")
    assert "not finite" in msg


def test_mcap_other_topic(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "t.mcap", topic="/drone/cmd_vel")
    ros = read_ros_controls(path, topic="/drone/cmd_vel")
    assert ros.topic == "/drone/cmd_vel"
    assert ros.count == len(COMMANDS)


@pytest.mark.parametrize("indexed", [False, True])
def test_mcap_without_summary_is_scanned(tmp_path: Path, indexed: bool) -> None:
    """No summary section at all, or a summary with chunk indexes but no channels."""
    twist = TWIST_MSGDEF.encode()
    from mcap_ros2._dynamic import serialize_dynamic

    enc = serialize_dynamic("geometry_msgs/msg/Twist", TWIST_MSGDEF)["geometry_msgs/msg/Twist"]
    msgs = [(0, EPOCH_NS + i * STEP_NS, enc(twist_dict(*c))) for i, c in enumerate(COMMANDS)]
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    path = tmp_path / "nosummary.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE, use_summary_offsets=False,
                   repeat_channels=False, repeat_schemas=False, use_statistics=False,
                   use_chunking=indexed, index_types=IndexType.ALL if indexed else IndexType.NONE)
        w.start(profile="ros2", library="t")
        sid = w.register_schema("geometry_msgs/msg/Twist", "ros2msg", twist)
        cid = w.register_channel("/cmd_vel", "cdr", sid)
        for _, t, data in msgs:
            w.add_message(cid, t, data, t)
        w.finish()  # type: ignore[no-untyped-call]
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert (summary is not None and not summary.channels) if indexed else summary is None
    ros = read_ros_controls(path)
    np.testing.assert_array_equal(ros.series.values, expected_default(COMMANDS))
    with pytest.raises(ControlLogError, match=r"no topic '/x' \(topics: /cmd_vel \[geometry_msgs/msg/Twist\]\)"):
        read_ros_controls(path, topic="/x")


# ---------------------------------------------------------------- MCAP (JSON)


def test_mcap_json_channel_with_schema(tmp_path: Path) -> None:
    schema = json.dumps({"type": "object", "title": "geometry_msgs/msg/Twist"}).encode()
    msgs = [(0, EPOCH_NS + i * STEP_NS, json.dumps(twist_dict(*c)).encode()) for i, c in enumerate(COMMANDS)]
    path = write_raw_mcap(
        tmp_path / "json.mcap", [("/cmd_vel", "json", "geometry_msgs/msg/Twist", "jsonschema", schema)], msgs
    )
    ros = read_ros_controls(path)
    assert ros.message_type == "geometry_msgs/msg/Twist"
    assert ros.start_ns == EPOCH_NS
    assert ros.series.times_us.tolist() == expected_times_us(len(COMMANDS))
    np.testing.assert_array_equal(ros.series.values, expected_default(COMMANDS))


def test_mcap_json_twist_stamped_without_schema(tmp_path: Path) -> None:
    def msg(i: int, c: tuple[float, float, float, float]) -> bytes:
        stamp = {"sec": 1_600_000_000 + i, "nanosec": 500}
        return json.dumps({"header": {"stamp": stamp, "frame_id": ""}, "twist": twist_dict(*c)}).encode()

    msgs = [(0, EPOCH_NS + i, msg(i, c)) for i, c in enumerate(COMMANDS)]
    path = write_raw_mcap(tmp_path / "json2.mcap", [("/cmd_vel", "json", "", "", b"")], msgs, chunked=False)
    ros = read_ros_controls(path)
    assert ros.time_source == "header.stamp"
    assert ros.start_ns == 1_600_000_000 * 1_000_000_000 + 500
    assert ros.series.times_us.tolist() == [i * 1_000_000 for i in range(len(COMMANDS))]
    np.testing.assert_array_equal(ros.series.values, expected_default(COMMANDS))


@pytest.mark.parametrize(
    ("payload", "problem"),
    [
        (b'{"linear": {"x": "fast", "y": 0, "z": 0}, "angular": {"z": 0}}', "pitch (linear.x) is not a number"),
        (b'{"linear": {"x": 0, "y": 0, "z": 0}, "angular": {"z": NaN}}', "yaw (angular.z = nan) is not finite"),
        (b'{"linear": {"x": 0, "y": 0}, "angular": {"z": 0}}', "no field 'linear.z'"),
        (b"{not json", "cannot decode"),
    ],
)
def test_mcap_json_bad_message(tmp_path: Path, payload: bytes, problem: str) -> None:
    good = json.dumps(twist_dict(0.1, 0.1, 0.1, 0.1)).encode()
    path = write_raw_mcap(
        tmp_path / "bad.mcap", [("/cmd_vel", "json", "geometry_msgs/msg/Twist", "jsonschema", b"{}")],
        [(0, EPOCH_NS, good), (0, EPOCH_NS + 1, payload)],
    )
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    assert str(err.value).startswith(f"{path}: topic '/cmd_vel' message 1: ")
    assert problem in str(err.value)


# ---------------------------------------------------------------- rosbags


def test_ros1_bag(tmp_path: Path) -> None:
    path = write_bag1(tmp_path / "flight.bag")
    assert detect_format(path) == "rosbag1"
    ros = read_ros_controls(path)
    assert ros.format == "rosbag1"
    assert ros.message_type == "geometry_msgs/msg/Twist"
    assert ros.start_ns == EPOCH_NS
    assert ros.time_source == "log time"
    assert ros.series.times_us.tolist() == expected_times_us(len(COMMANDS))
    np.testing.assert_array_equal(ros.series.values, expected_default(COMMANDS))


def test_ros1_bag_twist_stamped(tmp_path: Path) -> None:
    path = write_bag1(tmp_path / "stamped.bag", msgtype="geometry_msgs/msg/TwistStamped")
    ros = read_ros_controls(path, mapping="roll=twist.linear.y")
    assert ros.time_source == "header.stamp"
    assert ros.start_ns == 1_600_000_000_250_000_000
    assert ros.series.times_us.tolist() == [i * 1_000_000 for i in range(len(COMMANDS))]
    np.testing.assert_array_equal(ros.series.values[:, 0], [c[1] for c in COMMANDS])
    np.testing.assert_array_equal(ros.series.values[:, 1:], expected_default(COMMANDS)[:, 1:])


def test_ros1_bag_errors(tmp_path: Path) -> None:
    path = write_bag1(tmp_path / "flight.bag")
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path, topic="/nope")
    assert str(err.value) == (
        f"{path}: no topic '/nope' (topics: /cmd_vel [geometry_msgs/msg/Twist], /status [std_msgs/msg/String])"
    )
    wrong = write_bag1(tmp_path / "wrong.bag", msgtype="std_msgs/msg/String")
    with pytest.raises(ControlLogError, match=r"^.*wrong\.bag: topic '/cmd_vel' has message type std_msgs/msg/String"):
        read_ros_controls(wrong)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ControlLogError, match=r"^.*cut\.bag: "):
        read_ros_controls(cut)
    renamed = tmp_path / "flight.dat"  # recognised by its first bytes
    renamed.write_bytes(data)
    assert detect_format(renamed) == "rosbag1"
    assert read_ros_controls(renamed).count == len(COMMANDS)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bag_folder(tmp_path: Path, storage: str) -> None:
    path = write_bag2(tmp_path / "bag2", storage=storage)
    assert detect_format(path) == "rosbag2"
    ros = read_ros_controls(path)
    assert ros.format == "rosbag2"
    assert ros.start_ns == EPOCH_NS
    assert ros.series.times_us.tolist() == expected_times_us(len(COMMANDS))
    np.testing.assert_array_equal(ros.series.values, expected_default(COMMANDS))
    with pytest.raises(ControlLogError, match=r"no topic '/x' \(topics: /cmd_vel \[geometry_msgs/msg/Twist\]\)"):
        read_ros_controls(path, topic="/x")


def test_ros2_bag_folder_empty_topic(tmp_path: Path) -> None:
    path = write_bag2(tmp_path / "empty", cmds=[])
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    assert str(err.value) == f"{path}: topic '/cmd_vel' [geometry_msgs/msg/Twist] has no messages"


# ---------------------------------------------------------------- MCAP errors


def test_missing_topic_lists_topics_and_types(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "log.mcap", topic="/drone/cmd")
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    assert str(err.value) == (
        f"{path}: no topic '/cmd_vel' (topics: /drone/cmd [geometry_msgs/msg/Twist], "
        "/status [std_msgs/msg/String], /wind [geometry_msgs/msg/Vector3])"
    )


def test_empty_topic(tmp_path: Path) -> None:
    path = write_raw_mcap(
        tmp_path / "empty.mcap",
        [("/cmd_vel", "cdr", "geometry_msgs/msg/Twist", "ros2msg", TWIST_MSGDEF.encode())],
        [],
    )
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    assert str(err.value) == f"{path}: topic '/cmd_vel' [geometry_msgs/msg/Twist] has no messages"


def test_wrong_type_on_topic(tmp_path: Path) -> None:
    from mcap_ros2.writer import Writer

    path = tmp_path / "wrong.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        s = w.register_msgdef("std_msgs/msg/String", STRING_MSGDEF)
        w.write_message("/cmd_vel", s, {"data": "go"}, log_time=EPOCH_NS)
        w.finish()  # type: ignore[no-untyped-call]
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    assert str(err.value) == (
        f"{path}: topic '/cmd_vel' has message type std_msgs/msg/String, which is not supported "
        "(supported: geometry_msgs/msg/Twist, geometry_msgs/msg/TwistStamped)"
    )


def test_unsupported_message_encoding(tmp_path: Path) -> None:
    path = write_raw_mcap(
        tmp_path / "pb.mcap", [("/cmd_vel", "protobuf", "geometry_msgs/msg/Twist", "protobuf", b"x")],
        [(0, EPOCH_NS, b"\x00")],
    )
    with pytest.raises(ControlLogError, match="message encoding 'protobuf' is not supported"):
        read_ros_controls(path)


@pytest.mark.parametrize("fraction", [0.5, 0.1, 0.9])
def test_truncated_mcap(tmp_path: Path, fraction: float) -> None:
    data = write_mcap(tmp_path / "full.mcap").read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    assert str(err.value).startswith(f"{path}: truncated or incomplete MCAP file")


def test_not_an_mcap_and_random_bytes(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(rng.bytes(4096))
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(junk)
    assert str(err.value) == f"{junk}: not an MCAP file (it does not start with the MCAP magic bytes)"
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ControlLogError, match="empty file"):
        read_ros_controls(empty)
    bag = tmp_path / "junk.bag"
    bag.write_bytes(rng.bytes(4096))
    with pytest.raises(ControlLogError, match=r"not a ROS 1 bag"):
        read_ros_controls(bag)
    with pytest.raises(ControlLogError, match="no such file"):
        read_ros_controls(tmp_path / "missing.mcap")


def test_corrupted_chunk_is_a_control_log_error(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    full = write_mcap(tmp_path / "full.mcap", COMMANDS * 20, extra_topics=False)
    with open(full, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[0]
    data = bytearray(full.read_bytes())
    # flip bytes in the middle of the compressed records of the chunk
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    for k in range(middle, middle + 16):
        data[k] ^= 0xFF
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(ControlLogError) as err:
        read_ros_controls(path)
    assert str(err.value).startswith(f"{path}: corrupt MCAP file (")


def test_missing_package_is_actionable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_mcap(tmp_path / "x.mcap")
    monkeypatch.setitem(sys.modules, "mcap.reader", None)
    with pytest.raises(ConfigError, match=r"pip install 'stabcli\[ros\]'"):
        read_ros_controls(path)


_VALID_MCAP: list[bytes] = []


def _valid_mcap_bytes(tmp: Path) -> bytes:
    if not _VALID_MCAP:
        _VALID_MCAP.append(write_mcap(tmp / "valid.mcap").read_bytes())
    return _VALID_MCAP[0]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    body=st.binary(max_size=2048),
    prefix=st.sampled_from([b"", b"\x89MCAP0\r\n", b"#ROSBAG V2.0\n"]),
    suffix=st.sampled_from([b"", b"\x89MCAP0\r\n"]),
    ext=st.sampled_from([".mcap", ".bag"]),
)
def test_random_bytes_raise_only_control_log_error(
    tmp_path: Path, body: bytes, prefix: bytes, suffix: bytes, ext: str
) -> None:
    path = tmp_path / f"random{ext}"
    path.write_bytes(prefix + body + suffix)
    try:
        read_ros_controls(path)
    except ControlLogError as exc:
        assert str(exc).startswith(str(path))
        assert "\n" not in str(exc)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_mcap_raises_only_control_log_error(tmp_path: Path, data: st.DataObject) -> None:
    valid = bytearray(_valid_mcap_bytes(tmp_path))
    edits = data.draw(st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)), max_size=8))
    for pos, byte in edits:
        valid[pos] = byte
    end = data.draw(st.integers(0, len(valid)))
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(valid[:end]))
    try:
        read_ros_controls(path)
    except ControlLogError as exc:
        assert str(exc).startswith(str(path))
        assert "\n" not in str(exc)


# ---------------------------------------------------------------- mapping specs


def test_default_mapping_spec() -> None:
    assert DEFAULT_MAPPING.spec() == "roll=-linear.y,pitch=linear.x,yaw=-angular.z,altitude=linear.z"
    assert parse_mapping(DEFAULT_MAPPING.spec()) == DEFAULT_MAPPING


@pytest.mark.parametrize(
    ("spec", "field", "expected"),
    [
        ("roll=linear.y", "roll", Source("linear.y", 1.0)),
        (" roll = -linear.y ", "roll", Source("linear.y", -1.0)),
        ("roll=-0.5*linear.y", "roll", Source("linear.y", -0.5)),
        ("roll=0.5*-linear.y", "roll", Source("linear.y", -0.5)),
        ("yaw=+2e-1 * twist.angular.z", "yaw", Source("twist.angular.z", 0.2)),
        ("altitude=0", "altitude", Source(None, 0.0)),
        ("altitude=-0.25", "altitude", Source(None, -0.25)),
        ("pitch=Pitch (deg)", "pitch", Source("Pitch (deg)", 1.0)),
        ("time=0.001*t_ms", "time", Source("t_ms", 0.001)),
    ],
)
def test_parse_mapping_good(spec: str, field: str, expected: Source) -> None:
    m = parse_mapping(spec)
    assert getattr(m, field) == expected
    for other in ("roll", "pitch", "yaw", "altitude"):
        if other != field:
            assert getattr(m, other) == getattr(DEFAULT_MAPPING, other)
    assert parse_mapping(m.spec()) == m  # round trip


def test_parse_mapping_base() -> None:
    m = parse_mapping("roll=-Roll", base=CSV_MAPPING)
    assert m == Mapping(Source("Roll", -1.0), Source("pitch"), Source("yaw"), Source("altitude"))


@pytest.mark.parametrize(
    ("spec", "problem"),
    [
        ("", "empty control mapping"),
        ("   ", "empty control mapping"),
        ("roll", "is not NAME=SOURCE"),
        ("=x", "is not NAME=SOURCE"),
        ("roll=x,", "is not NAME=SOURCE"),
        ("thrust=linear.z", "unknown name 'thrust'"),
        ("Roll=linear.y", "unknown name 'Roll'"),
        ("roll=x,roll=y", "'roll' is given more than once"),
        ("roll=", "missing source"),
        ("roll=-", "missing source"),
        ("roll=abc*x", "scale factor 'abc' is not a number"),
        ("roll=nan*x", "scale factor 'nan' is not a number"),
        ("roll=1e999*x", "scale factor is not finite"),
        ("roll=2*3*x", "at most one '*'"),
        ("roll=--x", "more than one sign"),
        ("roll=2", "constant command must be within [-1, 1]"),
        ("roll=3*0.5", "constant command must be within [-1, 1]"),
        ("time=0", "time must come from a column"),
        ("roll=a\tb", "non-printable"),
    ],
)
def test_parse_mapping_bad(spec: str, problem: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_mapping(spec)
    assert problem in str(err.value)
    assert "\n" not in str(err.value)


def test_ros_time_mapping_must_be_log_or_stamp(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "t.mcap")
    with pytest.raises(ConfigError, match="time must be 'log' or 'header.stamp'"):
        read_ros_controls(path, mapping="time=t")
    with pytest.raises(ControlLogError, match=r"message 0: Twist has no header.stamp"):
        read_ros_controls(path, mapping="time=header.stamp")


# ---------------------------------------------------------------- CSV


CSV_OTHER = (
    "# exported by the ground station\n"
    "t_ms,Roll,Pitch,Yaw,Thrust,battery\n"
    "0,0.1,0.2,0.3,0.4,12.0\n"
    "40,-0.5,0.0,1.0,-1.0,11.9\n"
    "80,0.9,-0.9,0.0,0.5,11.9\n"
)


def test_csv_mapped_other_columns(tmp_path: Path) -> None:
    path = tmp_path / "gs.csv"
    path.write_text(CSV_OTHER)
    mapping = parse_mapping("time=0.001*t_ms,roll=Roll,pitch=-Pitch,yaw=2*Yaw,altitude=Thrust", base=CSV_MAPPING)
    series = read_csv_mapped(path, mapping, offset_s=0.5)
    assert series.times_us.tolist() == [500_000, 540_000, 580_000]
    np.testing.assert_allclose(
        series.values, [[0.1, -0.2, 0.6, 0.4], [-0.5, 0.0, 1.0, -1.0], [0.9, 0.9, 0.0, 0.5]]
    )
    # a spec string works too, and through read_controls
    series2, info = read_controls(path, mapping="time=0.001*t_ms,roll=Roll,pitch=-Pitch,yaw=2*Yaw,altitude=Thrust")
    assert info["format"] == "csv"
    assert info["clipped"] == 1 and info["clipped_by_command"]["yaw"] == 1
    assert info["time_source"] == "column 0.001*t_ms"
    assert info["start_ns"] is None
    np.testing.assert_allclose(series2.values, series.values)


def test_csv_mapped_partial_override_and_missing_column(tmp_path: Path) -> None:
    path = tmp_path / "std.csv"
    path.write_text("time,roll,pitch,yaw,altitude\n0.0,0.1,0.2,0.3,0.4\n0.1,0.2,0.3,0.4,0.5\n")
    series = read_csv_mapped(path, "roll=-roll,altitude=0")
    assert series.values.tolist() == [[-0.1, 0.2, 0.3, 0.0], [-0.2, 0.3, 0.4, 0.0]]
    with pytest.raises(ControlLogError) as err:
        read_csv_mapped(path, "roll=Roll")
    assert str(err.value).startswith(f"{path}: missing column(s) 'Roll' (for roll=Roll)")
    assert "header has: time, roll, pitch, yaw, altitude" in str(err.value)


def test_csv_mapped_errors_keep_line_numbers(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("T,r,p,y,a\n0,0,0,0,0\n1,nan,0,0,0\n")
    with pytest.raises(ControlLogError, match=r"bad\.csv line 3: column 'r' is NaN"):
        read_csv_mapped(path, "time=T,roll=r,pitch=p,yaw=y,altitude=a")
    path.write_text("T,r,p,y,a\n1,0,0,0,0\n0,0,0,0,0\n")
    with pytest.raises(ControlLogError, match=r"bad\.csv line 3: time goes backwards"):
        read_csv_mapped(path, "time=T,roll=r,pitch=p,yaw=y,altitude=a")


def test_read_controls_csv_without_mapping_is_the_strict_reader(tmp_path: Path) -> None:
    path = tmp_path / "c.csv"
    path.write_text("time,roll,pitch,yaw,altitude\n0.0,0.1,0.2,0.3,0.4\n0.1,0.2,0.3,0.4,0.5\n")
    series, info = read_controls(path, offset_s=0.25)
    ref = read_controls_csv(path, 0.25)
    assert series.times_us.tolist() == ref.times_us.tolist()
    np.testing.assert_array_equal(series.values, ref.values)
    assert info["mapping"] == "roll=roll,pitch=pitch,yaw=yaw,altitude=altitude,time=time"
    assert info["count"] == 2 and info["topic"] is None
    path.write_text("time,roll,pitch,yaw,altitude\n0.0,1.5,0.2,0.3,0.4\n")
    with pytest.raises(ControlLogError, match="outside"):  # strict: no clipping without a mapping
        read_controls(path)


# ---------------------------------------------------------------- dispatch


def test_read_controls_ros_offset_and_info(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "f.mcap")
    series, info = read_controls(path, offset_s=2.5)
    assert series.times_us.tolist() == [2_500_000 + t for t in expected_times_us(len(COMMANDS))]
    assert info == {
        "format": "mcap",
        "path": str(path),
        "offset_s": 2.5,
        "topic": "/cmd_vel",
        "message_type": "geometry_msgs/msg/Twist",
        "count": len(COMMANDS),
        "time_source": "log time",
        "start_ns": EPOCH_NS,
        "clipped": 0,
        "clipped_by_command": {"roll": 0, "pitch": 0, "yaw": 0, "altitude": 0},
        "mapping": DEFAULT_MAPPING.spec(),
    }
    with pytest.raises(ConfigError):
        read_controls(path, offset_s=math.nan)


def test_read_controls_bag_and_folder(tmp_path: Path) -> None:
    s1, i1 = read_controls(write_bag1(tmp_path / "a.bag"), mapping="yaw=angular.z")
    assert i1["format"] == "rosbag1"
    np.testing.assert_array_equal(s1.values[:, 2], [c[3] for c in COMMANDS])
    s2, i2 = read_controls(write_bag2(tmp_path / "b"), offset_s=-1.0)
    assert i2["format"] == "rosbag2"
    assert s2.start_us == -1_000_000


def test_detect_format(tmp_path: Path) -> None:
    mcap = write_mcap(tmp_path / "a.mcap")
    other = tmp_path / "a.log"
    other.write_bytes(mcap.read_bytes())
    assert detect_format(mcap) == "mcap"
    assert detect_format(other) == "mcap"  # by content
    csv_path = tmp_path / "a.csv"
    csv_path.write_text("time,roll,pitch,yaw,altitude\n")
    assert detect_format(csv_path) == "csv"
    bag2 = write_bag2(tmp_path / "bag2")
    assert detect_format(bag2) == "rosbag2"
    db3 = next(bag2.glob("*.db3"))
    assert detect_format(db3) == "rosbag2"
    assert read_ros_controls(db3).count == len(COMMANDS)
    with pytest.raises(ControlLogError, match="no metadata.yaml"):
        detect_format(tmp_path)
    with pytest.raises(ControlLogError, match="no such file"):
        detect_format(tmp_path / "nope.mcap")
    with pytest.raises(ConfigError, match="not a ROS log"):
        read_ros_controls(csv_path)
