"""ROS bags: a ROS 1 ``.bag`` file or a ROS 2 bag folder, read with ``rosbags`` (pure Python).

:func:`read_rosbag` feeds the messages of the topic to a
:class:`~stabcli.io.logs.roscollect.Collector`. A bag is read by seeking, so
not from a pipe; :func:`stabcli.io.logs.ros.read_ros_log` is the entry point.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stabcli.errors import ControlLogError, StabcliError
from stabcli.io.logs.messages import clip_text, read_error
from stabcli.io.logs.roscollect import Collector, RosFormat, describe, missing_package, no_topic, ros2_name, typestore

__all__ = ["BAG1_MAGIC", "read_rosbag"]

log = logging.getLogger(__name__)

BAG1_MAGIC = b"#ROSBAG V2.0\n"
"""The first bytes of a ROS 1 bag (format version 2.0, the only one read)."""


def read_rosbag(path: Path, fmt: RosFormat, topic: str, col: Collector) -> None:
    """Feed the messages of ``topic`` in a ROS 1 bag or ROS 2 bag folder to ``col``.

    The messages are decoded with rosbags' built-in definitions of the
    geometry_msgs types, not with the definitions stored in the bag: those
    of other topics are never parsed (rosbags compiles them to Python code),
    so an exotic or damaged type elsewhere in the bag does not matter.
    """
    try:
        from rosbags.rosbag1 import Reader as Reader1
        from rosbags.rosbag2 import Reader as Reader2
    except ImportError as exc:
        raise missing_package("ROS bags", "rosbags") from exc
    name = str(path)
    ros1 = fmt == "rosbag1"
    root = path.parent if fmt == "rosbag2" and not path.is_dir() else path
    if ros1:
        try:
            with open(path, "rb") as fh:
                head = fh.read(len(BAG1_MAGIC))
        except OSError as exc:
            raise read_error(name, exc) from None
        if not head:
            raise ControlLogError(f"{name}: empty file, not a ROS bag")
        if head != BAG1_MAGIC:
            version = " (a ROS bag of an old version; only V2.0 is supported)" if head.startswith(b"#ROSBAG") else ""
            raise ControlLogError(f"{name}: not a ROS 1 bag (it does not start with '#ROSBAG V2.0'){version}")
    what = "ROS 1 bag" if ros1 else "ROS 2 bag"
    try:
        store = typestore(ros1)
        reader: Any = Reader1(root) if ros1 else Reader2(root)
        with reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                topics: dict[str, list[str]] = {}
                for c in reader.connections:
                    types = topics.setdefault(c.topic, [])
                    if c.msgtype not in types:
                        types.append(c.msgtype)
                raise no_topic(name, topic, topics)
            decoders: dict[int, Callable[[bytes], Any]] = {}
            for c in conns:
                col.kind(c.msgtype)
                full = ros2_name(c.msgtype)
                _check_digest(col, store, ros1, full, c.digest)
                decode = store.deserialize_ros1 if ros1 else store.deserialize_cdr
                decoders[c.id] = functools.partial(decode, typename=full)
            for conn, timestamp, raw in reader.messages(connections=conns):
                col.add(conn.msgtype, timestamp, decoders[conn.id], raw)
    except StabcliError:
        raise
    except FileNotFoundError as exc:
        raise ControlLogError(f"{name}: cannot read {what} ({describe(exc)})") from exc
    except Exception as exc:  # rosbags and sqlite raise many kinds on bad files
        hint = " (an interrupted recording? 'rosbag reindex' may repair it)" if ros1 else ""
        raise ControlLogError(f"{name}: cannot read {what} ({describe(exc)}){hint}") from exc


def _check_digest(col: Collector, store: Any, ros1: bool, msgtype: str, digest: str) -> None:
    """Warn when the bag's definition of a type differs from the standard one."""
    if not digest:
        return
    if ros1:
        have = str(store.generate_msgdef(msgtype)[1])
    elif digest.startswith("RIHS01_"):
        have = str(store.hash_rihs01(msgtype))
    else:
        return
    if have != digest:
        log.warning(
            "%s: the bag's definition of %s differs from the standard one (hash %s, expected %s); "
            "decoding it as the standard type",
            col.where, msgtype, clip_text(digest, 80), have,
        )
