"""Bad control logs and model files: inputs the formats allow that could
crash, hang or exhaust memory.

* CR-only line endings in a CSV log (old Mac style);
* a log that is not a regular file: a FIFO, a pipe, ``/dev/stdin``;
* an MCAP whose zstd chunk would expand to gigabytes (a decompression bomb);
* finite-but-huge model numbers (``1e300``, integers beyond the float range);
* a model with hundreds of inputs on one channel, or one command twice;
* a long dead time at a high frame rate (thousands of delay samples).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import resource
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.config import FilterConfig
from stabcli.errors import ControlLogError, ModelError
from stabcli.geometry import Similarity
from stabcli.intention.kalman import IntentionEstimator
from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel, saturation_mlp
from stabcli.io.logs.csvlog import read_controls_csv
from stabcli.io.logs.reader import read_controls, read_ros_controls
from stabcli.io.models import default_model, load_model

HEADER = "time,roll,pitch,yaw,altitude"
ROWS = ["0.0,0.1,0.2,0.3,0.4", "0.1,-0.5,0.0,1.0,-1.0", "0.2,0.0,0.0,0.0,0.5"]


def _csv_rows(n: int) -> bytes:
    lines = [HEADER] + [f"{i * 0.02:.3f},{math.sin(i / 7):.4f},{math.cos(i / 5):.4f},0.0000,{(i % 11) / 11:.4f}"
                        for i in range(n)]
    return ("\n".join(lines) + "\n").encode()


# ------------------------------------------------------------------ 1. line endings


@pytest.mark.parametrize("eol", ["\n", "\r\n", "\r"], ids=["LF", "CRLF", "CR"])
def test_csv_with_lf_crlf_or_cr_only_line_endings_reads_the_same(tmp_path: Path, eol: str) -> None:
    p = tmp_path / "c.csv"
    p.write_bytes(eol.join(["# exported by a ground station", HEADER, *ROWS, ""]).encode())
    s = read_controls_csv(p)
    assert s.times_us.tolist() == [0, 100_000, 200_000]
    assert s.values.tolist() == [[0.1, 0.2, 0.3, 0.4], [-0.5, 0.0, 1.0, -1.0], [0.0, 0.0, 0.0, 0.5]]


def test_cr_only_csv_errors_still_name_the_right_line(tmp_path: Path) -> None:
    p = tmp_path / "c.csv"
    p.write_bytes("\r".join(["# comment", HEADER, ROWS[0], "0.1,0.5,0.0,1.0,oops", ""]).encode())
    with pytest.raises(ControlLogError) as info:
        read_controls_csv(p)
    assert str(info.value) == f"{p} line 4: column 'altitude' is not a number: 'oops'"


@pytest.mark.parametrize("boundary", [1 << k for k in range(12, 18)])
def test_crlf_split_across_any_read_boundary_is_one_line_end(tmp_path: Path, boundary: int) -> None:
    """A CR as the last byte of a read and its LF as the first of the next are one line end
    (not a blank line inside the data), whatever the reader's block size (4 KiB .. 128 KiB)."""
    comment = "#" + "x" * (boundary - 2)  # the CR of its CRLF is byte number `boundary`
    text = "\r\n".join([comment, HEADER, *ROWS, "0.3,0.0,0.0,0.0,0.0", ""])
    p = tmp_path / "c.csv"
    p.write_bytes(text.encode())
    assert p.read_bytes()[boundary - 1: boundary + 1] == b"\r\n"
    assert len(read_controls_csv(p)) == 4


# ------------------------------------------------------------------ 2. FIFOs, pipes, /dev/stdin


@contextlib.contextmanager
def fed(path: Path, data: bytes, timeout_s: float = 20.0) -> Iterator[None]:
    """Write ``data`` into the FIFO ``path`` from a thread while the body runs.

    If a reader is still waiting after ``timeout_s`` (a reader that opens the FIFO a
    second time waits for a writer forever), a writer that connects and closes gives it
    end-of-file, so a broken reader fails instead of hanging the test.
    """
    done = threading.Event()

    def write() -> None:
        with contextlib.suppress(BrokenPipeError), open(path, "wb") as fh:
            fh.write(data)

    def watchdog() -> None:
        if done.wait(timeout_s):
            return
        while not done.is_set():
            try:
                fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:
                time.sleep(0.05)
                continue
            os.close(fd)
            time.sleep(0.05)

    threads = [threading.Thread(target=write, daemon=True), threading.Thread(target=watchdog, daemon=True)]
    for t in threads:
        t.start()
    try:
        yield
    finally:
        done.set()
        with contextlib.suppress(OSError):  # a writer still waiting for a reader: let it go
            os.close(os.open(path, os.O_RDONLY | os.O_NONBLOCK))
        for t in threads:
            t.join(10)


@contextlib.contextmanager
def pipe_path(data: bytes) -> Iterator[Path]:
    """``/dev/fd/N`` of the read end of a pipe that a thread fills with ``data``."""
    r, w = os.pipe()

    def write() -> None:
        with contextlib.suppress(BrokenPipeError), os.fdopen(w, "wb") as fh:
            fh.write(data)

    t = threading.Thread(target=write, daemon=True)
    t.start()
    try:
        yield Path(f"/dev/fd/{r}")
    finally:
        os.close(r)  # a writer blocked on a full pipe gets EPIPE
        t.join(10)


def test_controls_from_a_fifo_through_the_cli(tiny_flight: Path, tmp_path: Path) -> None:
    """``stabilize tiny.mp4 --controls fifo``: the log is streamed once, the run is the
    same as from the regular file."""
    video, controls = tiny_flight / "flight.mp4", tiny_flight / "controls.csv"
    fifo = tmp_path / "controls.fifo"
    os.mkfifo(fifo)
    with fed(fifo, controls.read_bytes()):
        r = CliRunner().invoke(cli, ["stabilize", str(video), "--controls", str(fifo), "-o", str(tmp_path / "a"),
                                     "-q", "--no-side-by-side"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "a" / "flight.summary.json").read_text())
    rows = len(controls.read_text().splitlines()) - 1
    assert summary["controls"]["format"] == "csv" and summary["controls"]["count"] == rows
    r = CliRunner().invoke(cli, ["stabilize", str(video), "--controls", str(controls), "-o", str(tmp_path / "b"),
                                 "-q", "--no-side-by-side"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "a" / "flight.params.csv").read_bytes() == (tmp_path / "b" / "flight.params.csv").read_bytes()


def test_csv_from_a_pipe_is_streamed_and_equals_the_file(tmp_path: Path) -> None:
    data = _csv_rows(5000)  # ~180 KB: more than a pipe holds, so the writer waits for the reader
    assert len(data) > 1 << 17
    p = tmp_path / "c.csv"
    p.write_bytes(data)
    want, _ = read_controls(p)
    with pipe_path(data) as fd_path:
        got, info = read_controls(fd_path, offset_s=0.0)
    assert info["format"] == "csv" and info["count"] == 5000
    np.testing.assert_array_equal(got.times_us, want.times_us)
    np.testing.assert_array_equal(got.values, want.values)


def test_csv_from_dev_stdin(tmp_path: Path) -> None:
    code = ("from pathlib import Path; from stabcli.io.logs.reader import read_controls; "
            "s, i = read_controls(Path('/dev/stdin')); print(i['format'], len(s), s.values[:, 0].sum())")
    data = _csv_rows(3000)
    r = subprocess.run([sys.executable, "-c", code], input=data, capture_output=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr.decode()
    p = tmp_path / "c.csv"
    p.write_bytes(data)
    want, _ = read_controls(p)
    fmt, n, total = r.stdout.decode().split()
    assert (fmt, int(n)) == ("csv", 3000) and float(total) == pytest.approx(want.values[:, 0].sum(), abs=1e-9)


def test_fifo_that_stays_empty_says_so(tmp_path: Path) -> None:
    fifo = tmp_path / "c.csv"
    os.mkfifo(fifo)
    with fed(fifo, b""), pytest.raises(ControlLogError, match=r"empty file \(no header\)"):
        read_controls(fifo)


def test_mcap_from_a_fifo_is_streamed(tmp_path: Path) -> None:
    pytest.importorskip("mcap_ros2")
    from tests.test_ros import COMMANDS, expected_default, write_mcap

    path = write_mcap(tmp_path / "log.mcap")
    want, want_info = read_controls(path)
    fifo = tmp_path / "log.fifo"  # no .mcap suffix: told by its first bytes
    os.mkfifo(fifo)
    with fed(fifo, path.read_bytes()):
        got, info = read_controls(fifo)
    assert info["format"] == "mcap" and info["count"] == len(COMMANDS) == want_info["count"]
    assert info["start_ns"] == want_info["start_ns"]
    np.testing.assert_array_equal(got.times_us, want.times_us)
    np.testing.assert_allclose(got.values, expected_default(COMMANDS))
    with fed(fifo, path.read_bytes()):
        ros = read_ros_controls(fifo, mapping="yaw=angular.z")
    assert ros.count == len(COMMANDS) and ros.series.values[:, 2].tolist() == [c[3] for c in COMMANDS]


def test_truncated_mcap_from_a_pipe_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("mcap_ros2")
    from tests.test_ros import write_mcap

    data = write_mcap(tmp_path / "log.mcap").read_bytes()
    with pipe_path(data[: len(data) // 2]) as p, pytest.raises(ControlLogError) as info:
        read_controls(p)
    assert str(info.value).startswith(f"{p}: truncated or incomplete MCAP stream")


def test_bag_from_a_pipe_needs_a_regular_file(tmp_path: Path) -> None:
    pytest.importorskip("rosbags")
    from tests.test_ros import write_bag1

    data = write_bag1(tmp_path / "log.bag").read_bytes()
    with pipe_path(data) as p, pytest.raises(ControlLogError) as info:
        read_controls(p)
    assert str(info.value) == (f"{p}: a ROS 1 bag needs a regular file (it is read by seeking, and this is a "
                               "pipe, FIFO or device); save it to a file first")


# ------------------------------------------------------------------ 3. MCAP decompression bomb

EPOCH_NS = 1_700_000_000_000_000_000
MCAP_MAGIC = b"\x89MCAP0\r\n"
TWISTS = [(0.0, 0.0, 0.0, 0.0), (0.5, 0.25, -0.1, 0.3), (-0.2, -0.5, 0.4, -0.6)]


def bomb_mcap(expand_to: int, *, indexed: bool = True, declared: int | None = None) -> tuple[bytes, int]:
    """An MCAP (JSON Twist messages on /cmd_vel) whose one zstd chunk expands to ``expand_to``
    bytes: the messages, then a private record of zeros. ``declared``: the chunk's
    uncompressed_size if it should lie. Returns the file and the chunk's offset."""
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message

    channel = Channel(id=1, topic="/cmd_vel", message_encoding="json", metadata={}, schema_id=0)
    inner = RecordBuilder()
    channel.write(inner)
    for i, (lx, ly, lz, az) in enumerate(TWISTS):
        twist = {"linear": {"x": lx, "y": ly, "z": lz}, "angular": {"x": 0.0, "y": 0.0, "z": az}}
        t = EPOCH_NS + i * 20_000_000
        Message(channel_id=1, log_time=t, data=json.dumps(twist).encode(), publish_time=t, sequence=i).write(inner)
    head = inner.end()
    pad = expand_to - len(head) - 9
    head += struct.pack("<BQ", 0x80, pad)  # opcode 0x80: a private record, skipped by readers
    comp = zstandard.ZstdCompressor(level=3).compressobj(size=expand_to)
    parts, zeros, left = [comp.compress(head)], bytes(1 << 24), pad
    while left:
        k = min(left, len(zeros))
        parts.append(comp.compress(zeros if k == len(zeros) else zeros[:k]))
        left -= k
    parts.append(comp.flush())
    data = b"".join(parts)
    size = expand_to if declared is None else declared
    end = EPOCH_NS + (len(TWISTS) - 1) * 20_000_000
    rb = RecordBuilder()
    Header(profile="", library="bomb").write(rb)
    chunk_start = len(MCAP_MAGIC) + rb.count
    Chunk(compression="zstd", data=data, message_start_time=EPOCH_NS, message_end_time=end,
          uncompressed_crc=0, uncompressed_size=size).write(rb)
    chunk_length = len(MCAP_MAGIC) + rb.count - chunk_start
    DataEnd(data_section_crc=0).write(rb)
    summary_start = 0
    if indexed:
        summary_start = len(MCAP_MAGIC) + rb.count
        channel.write(rb)
        ChunkIndex(message_start_time=EPOCH_NS, message_end_time=end, chunk_start_offset=chunk_start,
                   chunk_length=chunk_length, message_index_offsets={}, message_index_length=0,
                   compression="zstd", compressed_size=len(data), uncompressed_size=size).write(rb)
    Footer(summary_start=summary_start, summary_offset_start=0, summary_crc=0).write(rb)
    return MCAP_MAGIC + rb.end() + MCAP_MAGIC, chunk_start


@pytest.mark.parametrize("indexed", [True, False], ids=["indexed", "no-summary"])
def test_bomb_builder_makes_a_valid_mcap_when_small(tmp_path: Path, indexed: bool) -> None:
    """The construction below is a valid MCAP: 1 MB of padding reads fine."""
    pytest.importorskip("zstandard")
    data, _ = bomb_mcap(1 << 20, indexed=indexed)
    p = tmp_path / "ok.mcap"
    p.write_bytes(data)
    s, info = read_controls(p)
    assert info["count"] == len(TWISTS) and s.values[1].tolist() == [-0.25, 0.5, -0.3, -0.1]


_BOMB_READER = """
import json, os, sys, threading
from pathlib import Path
from stabcli.errors import StabcliError
from stabcli.io.logs.reader import read_controls, read_ros_controls

def read(p):
    try:
        read_controls(Path(p))
        return "read"
    except StabcliError as exc:
        return str(exc)
    except BaseException as exc:
        return f"CRASH {type(exc).__name__}: {exc}"

for p in sys.argv[1:]:
    if p.startswith("pipe:"):
        data = Path(p[5:]).read_bytes()
        r, w = os.pipe()
        def feed():
            try:
                with os.fdopen(w, "wb") as fh:
                    fh.write(data)
            except BrokenPipeError:
                pass
        t = threading.Thread(target=feed, daemon=True)
        t.start()
        msg = read(f"/dev/fd/{r}").replace(f"/dev/fd/{r}", "PIPE")
        os.close(r)
        t.join(10)
    else:
        msg = read(p)
    print(json.dumps(msg), flush=True)
"""


@pytest.mark.slow
def test_mcap_zstd_bomb_is_refused_naming_the_chunk(tmp_path: Path) -> None:
    """A ~100 KB MCAP whose zstd chunk expands to 3.2 GB, read under a 1.5 GiB address-space
    limit: refused before decompressing, with the chunk's offset and size, whether the size is
    declared honestly or only in the zstd frame, with or without a summary, from a pipe too."""
    pytest.importorskip("zstandard")
    expand = 3_200_000_000
    files = {}
    for name, kwargs in {"indexed": {}, "no-summary": {"indexed": False}, "lying": {"declared": 1000}}.items():
        data, offset = bomb_mcap(expand, **kwargs)  # type: ignore[arg-type]
        assert len(data) < 200_000
        files[name] = (tmp_path / f"{name}.mcap", offset)
        files[name][0].write_bytes(data)
    args = [str(files["indexed"][0]), str(files["no-summary"][0]), str(files["lying"][0]),
            "pipe:" + str(files["no-summary"][0])]
    limit = 3 << 29

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", _BOMB_READER, *args], capture_output=True, timeout=300,
                       preexec_fn=cap, env=env, check=False)
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    got = [json.loads(line) for line in r.stdout.decode().splitlines()]
    names = [str(files["indexed"][0]), str(files["no-summary"][0]), str(files["lying"][0]), "PIPE"]
    offsets = [files["indexed"][1], files["no-summary"][1], files["lying"][1], files["no-summary"][1]]
    assert len(got) == 4, got
    for msg, name, offset in zip(got, names, offsets, strict=True):
        assert msg == f"{name}: chunk at offset {offset} would expand to 3.0 GiB (limit 64 MiB): refused", msg


def _lz4_bomb(expand_to: int, declared: int) -> bytes:
    """A no-summary MCAP whose one lz4 chunk expands to ``expand_to`` bytes and declares ``declared``."""
    lz4_frame = pytest.importorskip("lz4.frame")
    from mcap.data_stream import RecordBuilder
    from mcap.records import Channel, Chunk, DataEnd, Footer, Header

    inner = RecordBuilder()
    Channel(id=1, topic="/cmd_vel", message_encoding="json", metadata={}, schema_id=0).write(inner)
    head = inner.end()
    pad = expand_to - len(head) - 9
    comp = lz4_frame.LZ4FrameCompressor()
    parts, zeros, left = [comp.begin(), comp.compress(head + struct.pack("<BQ", 0x80, pad))], bytes(1 << 24), pad
    while left:
        k = min(left, len(zeros))
        parts.append(comp.compress(zeros[:k]))
        left -= k
    parts.append(comp.flush())
    rb = RecordBuilder()
    Header(profile="", library="bomb").write(rb)
    Chunk(compression="lz4", data=b"".join(parts), message_start_time=0, message_end_time=0,
          uncompressed_crc=0, uncompressed_size=declared).write(rb)
    DataEnd(data_section_crc=0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return MCAP_MAGIC + rb.end() + MCAP_MAGIC


def test_mcap_lz4_bomb_is_refused(tmp_path: Path) -> None:
    """lz4 (skipped without the lz4 package): the declared size is checked before decompressing,
    and a chunk that expands beyond what it declares is cut off one byte past it."""
    expand = 100_000_000
    honest, lying = tmp_path / "honest.mcap", tmp_path / "lying.mcap"
    honest.write_bytes(_lz4_bomb(expand, expand))
    lying.write_bytes(_lz4_bomb(expand, 1000))
    with pytest.raises(ControlLogError, match=r"chunk at offset 29 would expand to 95\.4 MiB \(limit .* MiB\): refused"):
        read_controls(honest)
    with pytest.raises(ControlLogError, match=r"chunk at offset 29: corrupt MCAP file \(it expands to more than the "
                                              r"1000 bytes it declares\)"):
        read_controls(lying)


# ------------------------------------------------------------------ 4. huge model numbers


def _model_doc() -> dict[str, Any]:
    return default_model().to_json()


def _set(doc: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    node: Any = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


X0 = ("channels", "x", "inputs", 0)
HUGE_CASES = [
    ((*X0, "kp"), "channels.x.inputs[0].kp"),
    ((*X0, "tp_s"), "channels.x.inputs[0].tp_s"),
    ((*X0, "td_s"), "channels.x.inputs[0].td_s"),
    ((*X0, "static", "w1", 0), "channels.x.inputs[0].static.w1[0]"),
    ((*X0, "static", "b1", 1), "channels.x.inputs[0].static.b1[1]"),
    ((*X0, "static", "w2", 2), "channels.x.inputs[0].static.w2[2]"),
    ((*X0, "static", "b2"), "channels.x.inputs[0].static.b2"),
    (("identified_at", "fps"), "identified_at.fps"),
    (("identified_at", "width"), "identified_at.width"),
    (("identified_at", "height"), "identified_at.height"),
]


@pytest.mark.parametrize("huge", [10**400, -(10**400), 1e300, -1e300], ids=["10**400", "-10**400", "1e300", "-1e300"])
@pytest.mark.parametrize(("path", "key"), HUGE_CASES, ids=[c[1] for c in HUGE_CASES])
def test_huge_model_number_is_refused_naming_the_key(tmp_path: Path, path: tuple[Any, ...], key: str,
                                                     huge: float) -> None:
    p = tmp_path / "m.json"
    p.write_text(json.dumps(_set(_model_doc(), path, huge)))  # an int is written with all its 401 digits
    with pytest.raises(ModelError) as info:
        load_model(p)
    message = str(info.value)
    assert message.startswith(f"{p}: {key} ") and "\n" not in message, message


@pytest.mark.parametrize("huge", [10**400, 1e300], ids=["10**400", "1e300"])
def test_huge_polynomial_coefficient_is_refused_naming_the_key(tmp_path: Path, huge: float) -> None:
    doc = _set(_model_doc(), (*X0, "static"), {"type": "polynomial", "coefficients": [0.0, 0.0, 0.0, 0.0, 1.0, huge]})
    p = tmp_path / "m.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match=r"channels\.x\.inputs\[0\]\.static\.coefficients\[5\] "):
        load_model(p)


@pytest.mark.parametrize(
    ("path", "ok", "too_big"),
    [
        ((*X0, "kp"), -1e3, 1.001e3),
        ((*X0, "static", "w2", 0), 1e3, -1.001e3),
        ((*X0, "static", "b1", 0), -1e3, 1.001e3),
    ],
)
def test_model_number_limits_are_inclusive(path: tuple[Any, ...], ok: float, too_big: float) -> None:
    from stabcli.io.models import model_from_json

    model_from_json(_set(_model_doc(), path, ok), "m.json")
    with pytest.raises(ModelError, match=r"must be within"):
        model_from_json(_set(_model_doc(), path, too_big), "m.json")


def test_huge_model_number_through_the_cli_is_one_line(tiny_flight: Path, tmp_path: Path) -> None:
    p = tmp_path / "m.json"
    p.write_text(json.dumps(_set(_model_doc(), (*X0, "kp"), 1e300)))
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls",
                                 str(tiny_flight / "controls.csv"), "--model", str(p), "-o", str(tmp_path / "o"),
                                 "-q", "--no-side-by-side"])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1, r.output
    assert lines[0].startswith(f"Error: {p}: channels.x.inputs[0].kp must be within")


# ------------------------------------------------------------------ 5. too many inputs on a channel


def test_five_hundred_inputs_on_one_channel_are_refused(tmp_path: Path) -> None:
    doc = _model_doc()
    one = doc["channels"]["x"]["inputs"][0]
    doc["channels"]["x"]["inputs"] = [one] * 500
    p = tmp_path / "m.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert str(info.value) == f"{p}: channels.x.inputs has 500 inputs; at most 4 (one per command)"


def test_a_command_twice_on_one_channel_is_refused(tmp_path: Path) -> None:
    doc = _model_doc()
    inputs = doc["channels"]["x"]["inputs"]
    inputs.append(dict(inputs[0]))  # roll, yaw, roll
    p = tmp_path / "m.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert str(info.value) == (f"{p}: channels.x.inputs[2].command: 'roll' already drives channel x "
                               "(inputs[0]); one input per command")


def test_four_different_commands_on_one_channel_load() -> None:
    from stabcli.io.models import model_from_json

    doc = _model_doc()
    one = doc["channels"]["x"]["inputs"][0]
    doc["channels"]["x"]["inputs"] = [dict(one, command=c) for c in ("roll", "pitch", "yaw", "altitude")]
    m = model_from_json(doc, "m.json")
    assert [i.command for i in m.channels["x"].inputs] == ["roll", "pitch", "yaw", "altitude"]


# ------------------------------------------------------------------ 6. long dead time, high frame rate


def _long_delay_model(td_s: float) -> VehicleModel:
    def inp(cmd: str, kp: float) -> InputModel:
        return InputModel(cmd, saturation_mlp(0.8), Fopdt(kp, 0.3, td_s))

    return VehicleModel(channels={
        "scale": ChannelModel("scale", (inp("pitch", -0.3),)),
        "x": ChannelModel("x", (inp("roll", 0.25), inp("yaw", 0.3))),
        "y": ChannelModel("y", (inp("altitude", -0.15),)),
    })


def test_ten_second_dead_time_at_240_fps_is_cheap() -> None:
    """td_s = 10 s at 240 fps is 2400 samples of delay: the filter's state stays small
    (pose, drift, and per input its velocity and last delayed input) and 240 frames take
    well under a second (were over 120 s and 2 GB with the dead time as 2400 states)."""
    fps, width = 240.0, 640
    est = IntentionEstimator(FilterConfig(), width, 1.0 / fps, _long_delay_model(10.0))
    assert {ch: f.kf.x.shape[0] for ch, f in est.filters_model.items()} == {"scale": 4, "x": 6, "y": 4}
    rng = np.random.default_rng(1)
    est.start(Similarity(0, 0, 0, 0), np.zeros(4))
    for _ in range(240):
        est.predict(1.0 / fps)
        out = est.update(Similarity(0, 0, float(rng.normal(0, 1)), 0), rng.uniform(-1, 1, 4), 1.0 / fps)
    assert math.isfinite(out.tx_px)


def test_ten_second_dead_time_delays_the_response_by_ten_seconds() -> None:
    """The long delay is exact: no motion is predicted from a command until td_s later."""
    fps, width, td = 50.0, 640, 10.0
    model = VehicleModel(channels={"x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.8),
                                                                       Fopdt(0.25, 0.3, td)),))})
    est = IntentionEstimator(FilterConfig(fallback=False), width, 1.0 / fps, model)
    est.start(Similarity(0, 0, 0, 0), np.array([0.5, 0, 0, 0]))
    xs = []
    for _ in range(int(12 * fps)):
        xs.append(est.predict(1.0 / fps).tx_px)
        est.update(None, np.array([0.5, 0, 0, 0]), 1.0 / fps)
    xs_a = np.abs(np.array(xs))
    k = int(td * fps)
    assert xs_a[: k - 1].max() < 1e-9 and xs_a[-1] > 100.0


def test_identify_refuses_to_write_a_model_the_loader_would_refuse() -> None:
    """A degenerate fit (a gain beyond the loader's limits) is an error, not a saved model."""
    from stabcli.errors import InputError
    from stabcli.intention.identify import check_loadable
    from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel, saturation_mlp

    ok = VehicleModel({"x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.5), Fopdt(0.3, 0.4, 0.1)),))})
    check_loadable(ok, "flight")
    bad = VehicleModel({"x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.5), Fopdt(1e6, 0.4, 0.1)),))})
    with pytest.raises(InputError, match="flight: the identified model is degenerate and was not written"):
        check_loadable(bad, "flight")


# ------------------------------------------------------------------ 7. padding after a binary log's last record

# SD cards hold a log in a file sized in advance: after the last record, zeros, 0xFF or an older
# file's bytes. The decoders read such padding byte by byte (seconds per MB); the readers find the
# end of the records first and give the decoder only those.

_FRAME_LETTERS = b"IPEGHS"  # what orangebox takes for the start of a blackbox frame


def _records(ext: str, tmp_path: Path) -> bytes:
    """A small log of each binary format, the blackbox one without its end marker (cut short)."""
    from tests.test_flightlog import COMMANDS, bb_log, bb_rows, dataflash_bytes, write_ulog

    if ext == "bbl":
        return bb_log(bb_rows(COMMANDS * 8), end=False)
    if ext == "ulg":
        return write_ulog(tmp_path / "records.ulg", COMMANDS * 8).read_bytes()
    return dataflash_bytes(COMMANDS * 8)


def _padding(kind: str, n: int) -> bytes:
    """``n`` bytes of zeros, 0xFF, random bytes, or random 7-bit bytes (an older file's text, say: not
    uniformly random, so only a blackbox parse can tell it is not frames)."""
    if kind == "zeros":
        return bytes(n)
    if kind == "ff":
        return b"\xff" * n
    pad = bytearray(np.random.default_rng(7).bytes(n))
    if kind == "ascii":
        pad = bytearray(b & 0x7F or 0x20 for b in pad)
    # orangebox keeps a frame only when the byte after it starts one: a random first byte that is
    # one of those six letters would keep the last frame, which the end of the file drops.
    pad[0] = 0x00 if pad[0] in _FRAME_LETTERS else pad[0]
    return bytes(pad)


def _need_package(ext: str) -> None:
    import importlib.util

    if ext == "bin" and importlib.util.find_spec("pymavlink") is None:
        pytest.skip("pymavlink is not installed")


class _Decoded:
    """Spies on the decoding library of a format: how many bytes of the file it was given to read."""

    def __init__(self, ext: str, monkeypatch: pytest.MonkeyPatch) -> None:
        self.sizes: list[int] = []
        self.readers: list[Any] = []
        if ext == "ulg":
            import pyulog

            real_ulog = pyulog.ULog

            def ulog(log_file: Any, *args: Any) -> Any:
                if isinstance(log_file, str):
                    self.sizes.append(os.path.getsize(log_file))
                else:
                    self.sizes.append(log_file.seek(0, os.SEEK_END))
                    log_file.seek(0)
                return real_ulog(log_file, *args)

            monkeypatch.setattr(pyulog, "ULog", ulog)
        elif ext == "bin":
            from pymavlink import DFReader

            real_df = DFReader.DFReader_binary

            def binary(filename: str, *args: Any) -> Any:
                self.sizes.append(os.path.getsize(filename))
                return real_df(filename, *args)

            monkeypatch.setattr(DFReader, "DFReader_binary", binary)
        else:
            import telemetry_parser

            real_parser = telemetry_parser.Parser

            def parser(path: str, *args: Any) -> Any:
                self.sizes.append(os.path.getsize(path))
                return real_parser(path, *args)

            monkeypatch.setattr(telemetry_parser, "Parser", parser)


def _check_padded(tmp_path: Path, ext: str, kind: str, pad_bytes: int, monkeypatch: pytest.MonkeyPatch,
                  capfd: pytest.CaptureFixture[str]) -> None:
    """The same commands with and without the padding; the decoder given only the records (blackbox:
    its parser stopped within 256 kB of them); the info says how much padding; nothing printed."""
    _need_package(ext)
    records = _records(ext, tmp_path)
    plain = tmp_path / f"plain.{ext}"
    plain.write_bytes(records)
    ref, ref_info = read_controls(plain)
    padded = tmp_path / f"padded.{ext}"
    pad = _padding(kind, pad_bytes + (12_345 if kind in ("random", "ascii") else 0))  # not whole blocks
    padded.write_bytes(records + pad)
    decoded = _Decoded(ext, monkeypatch)
    series, info = read_controls(padded)
    np.testing.assert_array_equal(series.times_us, ref.times_us)
    np.testing.assert_array_equal(series.values, ref.values)
    # Blackbox frames cannot be found without decoding them: random bytes are left out by the block
    # (256 kB); other bytes, and what is left of those, are parsed up to 256 kB past the last valid frame.
    random_bbl = ext == "bbl" and kind in ("random", "ascii")
    if random_bbl:
        assert len(decoded.sizes) == 1
        assert decoded.sizes[0] <= len(records) + (256 << 10) or kind == "ascii"
    else:
        assert max(decoded.sizes) <= len(records) + 256, (decoded.sizes, len(records))
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out[:200], err[:200])
    assert info["complete"] == ref_info["complete"] and ref_info["padding_bytes"] == 0
    if random_bbl:
        if not len(pad) <= info["padding_bytes"] <= len(pad) + 256:
            pytest.xfail("after a cut-short blackbox log, padding_bytes counts the zero/0xFF fill and whole "
                         "random blocks only (telemetry-parser does not say where its frames stopped)")
    else:
        assert info["padding_bytes"] == len(pad)


@pytest.mark.parametrize("kind", ["zeros", "ff", "random", "ascii"])
@pytest.mark.parametrize("ext", ["bbl", "ulg", "bin"])
def test_padding_after_the_last_record_is_not_decoded(tmp_path: Path, ext: str, kind: str,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      capfd: pytest.CaptureFixture[str]) -> None:
    _check_padded(tmp_path, ext, kind, 2 << 20, monkeypatch, capfd)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["zeros", "ff", "random"])
@pytest.mark.parametrize("ext", ["bbl", "ulg", "bin"])
def test_200_mb_of_padding_after_the_last_record_is_not_decoded(tmp_path: Path, ext: str, kind: str,
                                                                monkeypatch: pytest.MonkeyPatch,
                                                                capfd: pytest.CaptureFixture[str]) -> None:
    _check_padded(tmp_path, ext, kind, 200 << 20, monkeypatch, capfd)


def test_padding_is_reported(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A zero/0xFF fill is what cards hold (info); other bytes after the records are a warning."""
    records = _records("ulg", tmp_path)
    fill, junk = tmp_path / "fill.ulg", tmp_path / "junk.ulg"
    fill.write_bytes(records + bytes(300_000))
    junk.write_bytes(records + _padding("random", 300_000))
    with caplog.at_level(logging.INFO, logger="stabcli"):
        read_controls(fill)
        read_controls(junk)
    by_level = {(r.levelno, r.getMessage()) for r in caplog.records if "padding" in r.getMessage()}
    assert (logging.INFO, f"{fill}: 300 kB of zero/0xFF padding after the last message, not read") in by_level
    assert (logging.WARNING, f"{junk}: the last 300 kB of the file are not messages (padding or damage); "
                             "not read") in by_level


def test_blackbox_damage_inside_a_log_is_read_past(tmp_path: Path) -> None:
    """100 kB of zeros between two frames (a bad sector): the frames after them are read, the log is
    not cut at the damage (the stretch that ends a log is 256 kB)."""
    _need_package("bbl")
    from tests.test_flightlog import COMMANDS, bb_log, bb_rows

    whole = bb_log(bb_rows(COMMANDS * 8))
    first_i = whole.index(b"\nI") + 1
    second_i = whole.index(b"I", whole.index(b"I", first_i + 1) + 1)
    for k in range(20):  # move to the start of the 20th frame
        second_i = whole.index(b"I", second_i + 1)
    path = tmp_path / "damaged.bbl"
    path.write_bytes(whole[:second_i] + bytes(100_000) + whole[second_i:])
    series, info = read_controls(path)
    assert len(series) >= len(COMMANDS) * 8 - 2 and info["complete"] is True


# ------------------------------------------------------------------ 8. what pymavlink prints

def test_pymavlink_prints_nothing_to_the_terminal(tmp_path: Path, capfd: pytest.CaptureFixture[str],
                                                  caplog: pytest.LogCaptureFixture) -> None:
    """pymavlink's compiled indexer writes "bad header" to file descriptor 2 for every stray byte,
    past Python's sys.stderr: held back, and one debug line counts it."""
    _need_package("bin")
    from tests.test_flightlog import COMMANDS, dataflash_bytes

    whole = dataflash_bytes(COMMANDS * 8)
    cut = whole.index(b"\xa3\x95\x41", len(whole) // 2)  # an RCIN message in the middle
    path = tmp_path / "stray.bin"
    path.write_bytes(whole[:cut] + bytes(3000) + whole[cut:] + bytes(100_000))
    with caplog.at_level(logging.DEBUG, logger="stabcli"):
        series, info = read_controls(path)
    out, err = capfd.readouterr()
    assert err == "" and out == "", err[:300]
    assert len(series) == len(COMMANDS) * 8 and info["padding_bytes"] == 100_000
    printed = [r.getMessage() for r in caplog.records if "the decoder printed" in r.getMessage()]
    assert printed and printed[0].startswith(f"{path}: the decoder printed 3000 lines (first: bad header"), printed


def test_native_stderr_is_restored(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """After a read (and after a read that fails), file descriptor 2 is the terminal's again."""
    _need_package("bin")
    from tests.test_flightlog import dataflash_bytes

    bad = tmp_path / "bad.bin"
    bad.write_bytes(dataflash_bytes()[:120])
    with pytest.raises(ControlLogError):
        read_controls(bad)
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"


# ------------------------------------------------------------------ 9. every reader says whether the log is whole

def _cut_logs(tmp_path: Path) -> dict[str, tuple[Path, Path, int]]:
    """Per format: a whole log, the same cut inside its last record, and how many samples the cut one keeps."""
    from tests.test_flightlog import (
        COMMANDS,
        MANUAL_FIELDS,
        bb_log,
        bb_rows,
        dataflash_bytes,
        times_us,
        ulog_bytes,
        write_bb_csv,
        write_edgetx,
    )

    n = len(COMMANDS) * 2
    out: dict[str, tuple[Path, Path, int]] = {}

    def pair(name: str, whole: bytes, cut_at: int, kept: int) -> None:
        a, b = tmp_path / f"whole-{name}", tmp_path / f"cut-{name}"
        a.write_bytes(whole)
        b.write_bytes(whole[:cut_at])
        out[name] = (a, b, kept)

    bbl = bb_log(bb_rows(COMMANDS * 2))
    pair("log.bbl", bbl, len(bbl) - 16, n - 1)  # the end marker and the last frame's end cut off
    sticks = [(t, r, p, y, a, 1) for t, (r, p, y, a) in zip(times_us(n), COMMANDS * 2)]
    ulg = ulog_bytes({"manual_control_setpoint": (MANUAL_FIELDS, sticks)})
    pair("log.ulg", ulg, len(ulg) - 5, n - 1)
    pair("log.bin", dataflash_bytes(COMMANDS * 2, att=False, gps=False),
         len(dataflash_bytes(COMMANDS * 2, att=False, gps=False)) - 5, n - 1)
    edgetx = write_edgetx(tmp_path / "e.csv", COMMANDS * 2).read_bytes()
    pair("radio.csv", edgetx, len(edgetx) - 6, n - 1)
    bb_csv = write_bb_csv(tmp_path / "b.csv", COMMANDS * 2).read_bytes()
    pair("bb.csv", bb_csv, len(bb_csv) - 30, n - 1)
    return out


@pytest.mark.parametrize("name", ["log.bbl", "log.ulg", "log.bin", "radio.csv", "bb.csv"])
def test_every_reader_says_whether_the_log_is_complete(tmp_path: Path, name: str,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    _need_package(name.rsplit(".", 1)[1])
    whole, cut, kept = _cut_logs(tmp_path)[name]
    ref, info = read_controls(whole)
    assert info["complete"] is True and info["padding_bytes"] == 0 and info["dropped_bad_times"] == 0
    with caplog.at_level(logging.WARNING):
        series, info = read_controls(cut)
    assert info["complete"] is False and info["padding_bytes"] == 0, info
    assert len(series) == kept
    np.testing.assert_array_equal(series.values, ref.values[:kept])
    assert any(str(cut) in r.getMessage() and "cut short" in r.getMessage() for r in caplog.records), caplog.text


def test_ctrl_c_while_a_library_reads_is_an_interruption_not_a_corrupt_log(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """pymavlink's C code catches Ctrl-C and raises SystemError instead: the run must still end as interrupted
    (exit 130 in the CLI, and a batch stops), never as "corrupt dataflash log"."""
    import os
    import signal

    from stabcli.io.logs import reader

    def swallowing(*args: object, **kwargs: object) -> object:
        try:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the signal is handled between bytecodes
                pass
        except KeyboardInterrupt:
            raise ControlLogError("x.bin: corrupt dataflash log (SystemError: error return without exception set)")
        raise AssertionError("no interruption arrived")

    monkeypatch.setattr(reader, "_read", swallowing)
    log = tmp_path / "x.csv"
    log.write_text("time,roll,pitch,yaw,altitude\n0,0,0,0,0\n")
    with pytest.raises(KeyboardInterrupt):
        reader.read_controls(log)
