"""Control commands from ROS logs: MCAP files, ROS 1 bags and ROS 2 bag folders.

Many drones flown through ROS log the pilot's (or the planner's) commands as
``geometry_msgs/Twist`` messages on ``/cmd_vel``. :func:`read_ros_log` reads
them from

* an ``.mcap`` file: ROS 2 CDR messages (decoded with ``mcap`` and
  ``mcap-ros2-support``), JSON-encoded messages (channels with message
  encoding ``json``) or ROS 1 messages (channels with message encoding
  ``ros1``, decoded with ``rosbags``);
* a ROS 1 ``.bag`` file or a ROS 2 bag folder (a directory holding
  ``metadata.yaml`` and ``.db3`` or ``.mcap`` files), read with ``rosbags``
  (pure Python);

maps each message to the four commands through a
:class:`~stabcli.io.logs.mapping.Mapping` (by default
:data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`, the AR.Drone convention),
clips them to ``[-1, 1]`` and returns a :class:`~stabcli.io.logs.roscollect.RosControls` holding a
:class:`~stabcli.io.logs.series.ControlSeries`. The packages are in stabcli's
default install (pure Python, small; ``stabcli[ros]`` remains as an alias);
they are imported only when a log of that format is read. Telling the format of a file, and reading CSV logs,
is the job of :mod:`stabcli.io.logs.reader` and :mod:`stabcli.io.logs.csvlog`.

The readers live in :mod:`stabcli.io.logs.mcaplog` (MCAP files and streams,
with the bounded decoding of chunks) and :mod:`stabcli.io.logs.rosbag` (ROS 1
and ROS 2 bags); both feed the messages to the collector of
:mod:`stabcli.io.logs.roscollect`, which maps them to commands and times them
(its docstring says how, per message type).

Errors
------
Every problem with a log raises :class:`~stabcli.errors.ControlLogError` with
a one-line message that starts with the path, e.g.
``log.mcap: no topic '/cmd_vel' (topics: /imu [sensor_msgs/msg/Imu])``.
Message indices in messages count from 0, in the order the log stores the
messages of the topic (the series itself is sorted by time). Bad options (a bad
mapping spec, a missing optional package) raise
:class:`~stabcli.errors.ConfigError`.
"""

from __future__ import annotations

from pathlib import Path

from stabcli.errors import ControlLogError
from stabcli.io.logs.mapping import DEFAULT_MAPPING, Mapping, as_mapping
from stabcli.io.logs.mcaplog import read_mcap, read_mcap_stream
from stabcli.io.logs.rosbag import read_rosbag
from stabcli.io.logs.roscollect import Collector, RosControls, RosFormat, check_ros_time
from stabcli.io.logs.stream import Readable

__all__ = [
    "DEFAULT_TOPIC",
    "needs_regular_file",
    "read_ros_log",
    "ros_mapping",
]

DEFAULT_TOPIC = "/cmd_vel"
"""The topic read when none is given."""


def ros_mapping(mapping: Mapping | str | None) -> Mapping:
    """Return the mapping to read a ROS log with, checking its time source.

    Parameters
    ----------
    mapping : Mapping or str or None
        A :class:`~stabcli.io.logs.mapping.Mapping`, a spec for
        :func:`~stabcli.io.logs.mapping.parse_mapping` (overriding
        :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`), or ``None`` for
        :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`.

    Returns
    -------
    Mapping

    Raises
    ------
    ConfigError
        If the spec is bad, or ``time`` is neither ``log`` nor ``header.stamp``.
    """
    maps = as_mapping(mapping, DEFAULT_MAPPING)
    check_ros_time(maps)
    return maps


def read_ros_log(
    path: Path,
    fmt: RosFormat,
    *,
    topic: str = DEFAULT_TOPIC,
    mapping: Mapping | str | None = None,
    stream: Readable | None = None,
) -> RosControls:
    """Read control commands from an MCAP file, a ROS 1 bag or a ROS 2 bag folder of a known format.

    Parameters
    ----------
    path : pathlib.Path
        The log: an MCAP file, a ROS 1 ``.bag``, or a ROS 2 bag folder (or
        its ``metadata.yaml`` or a ``.db3`` file in it).
    fmt : {"mcap", "rosbag1", "rosbag2"}
        Its format (:func:`stabcli.io.logs.reader.detect_format` tells it).
    topic : str, optional
        The topic holding ``Twist`` or ``TwistStamped`` messages.
    mapping : Mapping or str or None, optional
        As for :func:`ros_mapping`.
    stream : Readable or None, optional
        The log already open, when it is not a regular file (a pipe or FIFO,
        read once, front to back); ``path`` then only names it. Only MCAP can
        be read so: it is scanned record by record without its summary.

    Returns
    -------
    RosControls
        The series starts at time 0 (the first message); ``start_ns`` is the
        absolute time of that message.

    Raises
    ------
    ControlLogError
        If the log cannot be read, is not of format ``fmt``, is truncated or
        corrupt, has no such topic, no messages on it or an unsupported type
        on it, or holds a non-finite or non-numeric value; or it is a bag
        given as a stream. The message starts with the path.
    ConfigError
        If the mapping spec is bad or the package needed for the format is
        not installed.
    """
    collector = Collector(str(path), topic, ros_mapping(mapping))
    if stream is not None:
        if fmt != "mcap":
            raise needs_regular_file(str(path), fmt)
        read_mcap_stream(stream, topic, collector)
    elif fmt == "mcap":
        read_mcap(path, topic, collector)
    else:
        read_rosbag(path, fmt, topic, collector)
    return collector.finish(fmt)


def needs_regular_file(name: str, fmt: RosFormat) -> ControlLogError:
    """The error for a bag given as a pipe, FIFO or device (bags are read by seeking)."""
    if fmt == "rosbag1":
        what = "a ROS 1 bag needs a regular file (it is read by seeking"
    else:
        what = "a ROS 2 bag needs its folder (metadata.yaml and its storage files, read by seeking"
    return ControlLogError(f"{name}: {what}, and this is a pipe, FIFO or device); save it to a file first")
