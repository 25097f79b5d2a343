"""Video in and out with PyAV: streaming decode, yuv420p planes, encode, audio remux.

Frames travel as yuv420p planes (Y full size, U and V half size): the luma
plane is the grey image the analysis needs, and warping three planes costs
half of warping BGR. Odd widths or heights are padded by one replicated
row/column to the even size yuv420p requires (as ``pad=ceil(iw/2)*2`` would);
the padded size is the output size and is reported in the summary.

Timestamps are the container's pts in the stream's time base; the output
keeps every frame's pts (and so variable frame rates), in the same order and
count as decoded. AVI files carry no presentation times, so their frame
times are rebuilt from the frame rate; a missing or non-increasing pts in
other containers is replaced by the previous one plus one frame interval and
counted (summary ``video.timestamps``). A video whose first frame has a
negative pts (an MPEG-TS whose clock wrapped, a trimmed copy) is shifted,
with its audio, so that the first frame is at 0: an MP4 edit list would
otherwise hide every frame before 0 from players. A display rotation (phone videos'
display matrix) is carried over to the outputs, so players show them turned
as they show the input; the pixels, and every coordinate in the CSVs, stay in
the coded orientation.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import stat
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Self, TypeVar

import av
import numpy as np
from numpy.typing import NDArray

from stabcli.errors import OutputError, VideoError
from stabcli.io.files import describe_os_error, temporary_path
from stabcli.types import Planes

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class VideoInfo:
    """What the input stream says about itself.

    Attributes
    ----------
    width, height : int
        Decoded size.
    out_width, out_height : int
        Even size used for analysis and output.
    time_base : Fraction
    rate : Fraction
        Average frame rate (nominal; real times come from the pts).
    frames : int
        Frame count from the container (0 when unknown).
    duration_s : float or None
    codec, pix_fmt : str
    has_audio : bool
    """

    path: Path
    width: int
    height: int
    out_width: int
    out_height: int
    time_base: Fraction
    rate: Fraction
    frames: int
    duration_s: float | None
    codec: str
    pix_fmt: str
    has_audio: bool
    audio_codec: str | None
    rotation_deg: int = 0

    @property
    def nominal_dt_s(self) -> float:
        return float(1 / self.rate) if self.rate else 1 / 30


@dataclass(frozen=True)
class DecodedFrame:
    """One decoded frame: its pts and its yuv420p planes (even size)."""

    index: int
    pts: int
    timestamp_us: int
    planes: Planes


def ffmpeg_url(path: Path) -> str:
    """The FFmpeg URL of a local file: ``file:`` and the absolute path.

    FFmpeg reads the part of a name before a ``:`` as a protocol, so a plain
    ``2024-05-01T10:30:00.mp4`` would be "Protocol not found"; every video
    stabcli opens or writes goes through this.
    """
    return "file:" + os.path.abspath(path)


def check_video_file(path: Path) -> None:
    """Refuse, without opening it, a path that cannot be a seekable video file.

    Raises
    ------
    VideoError
        Missing, a folder, not a regular file (a FIFO, a pipe such as
        ``/dev/stdin``, a device: stabcli reads a video more than once and
        probes it, so it needs to seek), or empty.
    """
    if not path.exists():
        raise VideoError(f"{path}: no such file")
    if path.is_dir():
        raise VideoError(f"{path}: is a directory, not a video file")
    try:
        st = path.stat()
    except OSError as exc:
        raise VideoError(f"{path}: cannot read ({describe_os_error(exc)})") from None
    if not stat.S_ISREG(st.st_mode):
        raise VideoError(f"{path}: not a regular file (a pipe or device); stabcli needs a seekable video file")
    if st.st_size == 0:
        raise VideoError(f"{path}: empty file")


def _plane_array(plane: Any) -> NDArray[np.uint8]:
    buf = np.frombuffer(memoryview(plane), dtype=np.uint8)
    return buf.reshape(plane.height, plane.line_size)[:, : plane.width]


def frame_planes(frame: av.VideoFrame, out_w: int, out_h: int) -> Planes:
    """yuv420p planes of ``frame``, padded to the even size ``out_w`` x ``out_h``."""
    if frame.format.name != "yuv420p":
        frame = frame.reformat(format="yuv420p")
    y = _plane_array(frame.planes[0])
    u = _plane_array(frame.planes[1])
    v = _plane_array(frame.planes[2])
    if y.shape != (out_h, out_w):
        y = np.pad(y, ((0, out_h - y.shape[0]), (0, out_w - y.shape[1])), mode="edge")
    cu = (out_h // 2, out_w // 2)
    if u.shape != cu:
        u = np.ascontiguousarray(u[: cu[0], : cu[1]])
        v = np.ascontiguousarray(v[: cu[0], : cu[1]])
    return (np.ascontiguousarray(y), u, v)


def planes_frame(planes: Planes) -> av.VideoFrame:
    """A yuv420p ``av.VideoFrame`` from three planes (even size)."""
    y, u, v = planes
    h, w = y.shape
    frame = av.VideoFrame(w, h, "yuv420p")
    for plane, arr in zip(frame.planes, (y, u, v)):
        ls = plane.line_size
        if arr.shape[1] != ls:
            arr = np.pad(arr, ((0, 0), (0, ls - arr.shape[1])))
        plane.update(np.ascontiguousarray(arr).tobytes())
    return frame


class VideoReader:
    """Streaming reader of one video file (use as a context manager).

    Iterating yields :class:`DecodedFrame` objects and, when ``audio=True``,
    the audio ``av.Packet`` objects in demux order (for remuxing). Memory does
    not grow with the video's length.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        check_video_file(path)
        self._open()
        cc = self.stream.codec_context
        w, h = int(cc.width), int(cc.height)
        if w <= 0 or h <= 0:
            self.container.close()
            raise VideoError(f"{path}: video stream has no frame size")
        #: Packets demuxed (with the frames they decoded to) while looking for
        #: the first frame: :meth:`items` hands them out before demuxing on.
        self._peeked: list[tuple[av.Packet[Any], list[Any]]] = []
        rotation, first_pts = self._first_frame()
        cc = self.stream.codec_context  # a new one if the container was opened again
        rate = self.stream.average_rate or self.stream.guessed_rate or Fraction(30, 1)
        tb = self.stream.time_base or Fraction(1, 90000)
        dur = None
        if self.stream.duration is not None:
            dur = float(self.stream.duration * tb)
        elif self.container.duration is not None:
            dur = self.container.duration / 1e6
        self.info = VideoInfo(
            path=path, width=w, height=h, out_width=w + (w % 2), out_height=h + (h % 2),
            time_base=Fraction(tb), rate=Fraction(rate), frames=int(self.stream.frames or 0), duration_s=dur,
            codec=cc.name, pix_fmt=str(cc.pix_fmt), has_audio=self.audio is not None,
            audio_codec=self.audio.codec_context.name if self.audio is not None else None,
            rotation_deg=rotation,
        )
        self.decode_error: str | None = None
        #: AVI stores no presentation times (FFmpeg's guesses come out of
        #: order with B-frames): frame times are rebuilt from the frame rate.
        self.synthesize_pts = self.container.format.name == "avi"
        #: Added to every frame's pts (and, in its own time base, to every
        #: audio packet's) so that a negative first pts becomes 0; else 0.
        self.pts_offset = -first_pts if (first_pts is not None and first_pts < 0 and not self.synthesize_pts) else 0
        #: Frames whose pts was missing or not increasing and was repaired.
        self.pts_repaired = 0

    def _open(self) -> None:
        path = self.path
        try:
            self.container = av.open(ffmpeg_url(path), mode="r")
        except (av.error.FFmpegError, UnicodeDecodeError, ValueError) as exc:
            raise VideoError(f"{path}: not a readable video ({describe_os_error(exc)})") from None
        if not self.container.streams.video:
            self.container.close()
            raise VideoError(f"{path}: contains no video stream")
        self.stream = self.container.streams.video[0]
        self.stream.thread_type = "AUTO"
        if THREADS.per_codec:
            self.stream.codec_context.thread_count = THREADS.per_codec
        self.audio = self.container.streams.audio[0] if self.container.streams.audio else None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._peeked.clear()
        self.container.close()

    def _first_frame(self) -> tuple[int, int | None]:
        """Display rotation (degrees counter-clockwise) and pts of the first frame; (0, None) if unreadable.

        The first reader of a file decodes its first frame from its own
        container, and keeps what it demuxed and decoded on the way for
        :meth:`items`: no second open and decode of the file only to look at
        its first frame (about 0.1 s of start-up). The answer is remembered
        per file, so later readers (the encoding pass) only open it. Where
        that decode fails, the container is opened again, so iterating starts
        from the beginning as if nothing had been read.
        """
        key = _file_key(self.path)
        if key is not None and key in _FIRST_FRAMES:
            return _FIRST_FRAMES[key]
        streams = [self.stream] + ([self.audio] if self.audio is not None else [])
        answer: tuple[int, int | None] | None = None
        try:
            for packet in self.container.demux(*streams):
                frames = list(packet.decode()) if packet.stream.type == "video" else []
                self._peeked.append((packet, frames))
                first = next((f for f in frames if isinstance(f, av.VideoFrame)), None)
                if first is not None:
                    answer = (round(first.rotation or 0), first.pts)
                    break
        except (av.error.FFmpegError, ValueError, AttributeError):
            answer = None
        if answer is None:
            # No frame, or damaged data: start again on a fresh container (items() reports it).
            self._peeked.clear()
            self.container.close()
            self._open()
            answer = (0, None)
        if key is not None:
            if len(_FIRST_FRAMES) > 256:
                _FIRST_FRAMES.clear()
            _FIRST_FRAMES[key] = answer
        return answer

    def _packets(self, streams: list[Any]) -> Iterator[tuple[av.Packet[Any], Iterable[Any]]]:
        """Demuxed packets of ``streams`` with their decoded frames (video; none for audio),
        the ones :meth:`_first_frame` read first."""
        wanted = {s.index for s in streams}
        # A short video's first frame may come only with the decoder's flush (the
        # empty packet at the end): the end was reached, and must not be flushed again.
        flushed = any(p.stream.type == "video" and not p.size for p, _ in self._peeked)
        while self._peeked:
            packet, frames = self._peeked.pop(0)
            if packet.stream.index in wanted:
                yield packet, frames
        for packet in self.container.demux(*streams):
            video = packet.stream.type == "video" and not (flushed and not packet.size)
            yield packet, (packet.decode() if video else ())

    def _to_us(self, pts: int, first: int) -> int:
        return round((pts - first) * self.info.time_base * 1_000_000)

    @property
    def timestamps_note(self) -> str:
        """How the frame times were obtained (summary ``video.timestamps``)."""
        if self.synthesize_pts:
            return "rebuilt from the frame rate (AVI has no presentation times)"
        note = f"{self.pts_repaired} repaired" if self.pts_repaired else "from the container"
        if self.pts_offset:
            note += (f", shifted by +{float(self.pts_offset * self.info.time_base):.6f} s (with the audio) "
                     f"so the first frame, at a negative time in the input, is at 0")
        return note

    def items(self, audio: bool = True) -> Iterator[DecodedFrame | av.Packet[Any]]:
        """Decoded video frames and (optionally) audio packets, in demux order.

        Frame pts (and audio packet times) include :attr:`pts_offset`. Decoding
        stops, with :attr:`decode_error` set, at damaged data and at a change of
        the frame size (stabcli does not follow one: the frames before it are
        kept, as for a truncated file).
        """
        streams = [self.stream] + ([self.audio] if (audio and self.audio is not None) else [])
        index = 0
        first_pts: int | None = None
        last_pts: int | None = None
        default_step = max(1, round(1 / (self.info.rate * self.info.time_base))) if self.info.rate else 1
        info = self.info
        offset = self.pts_offset
        audio_offset = 0
        if offset and self.audio is not None and self.audio.time_base:
            audio_offset = round(offset * info.time_base / self.audio.time_base)
        #: Video packets with data, and those an edit list hides (decoded, not shown).
        packets = hidden = 0
        try:
            for packet, decoded in self._packets(streams):
                if packet.stream.type == "audio":
                    if packet.dts is not None:
                        if audio_offset:
                            packet.dts += audio_offset
                            if packet.pts is not None:
                                packet.pts += audio_offset
                        yield packet
                    continue
                if packet.size:
                    packets += 1
                    hidden += int(packet.is_discard)
                for frame in decoded:
                    if not isinstance(frame, av.VideoFrame):
                        continue
                    if (frame.width, frame.height) != (info.width, info.height):
                        self.decode_error = (
                            f"frame size changes from {info.width}x{info.height} to {frame.width}x{frame.height} "
                            f"at frame {index}; stopped there (stabcli does not follow a size change: split the "
                            f"video at that frame)")
                        logger.warning("%s: %s", self.path, self.decode_error)
                        return
                    pts = frame.pts
                    if self.synthesize_pts:
                        pts = index * default_step
                    elif pts is None or (last_pts is not None and pts <= last_pts):
                        # Missing or non-increasing pts: keep order and count.
                        pts = (last_pts + default_step) if last_pts is not None else 0
                        self.pts_repaired += 1
                    if first_pts is None:
                        first_pts = pts
                    last_pts = pts
                    yield DecodedFrame(index, pts + offset, self._to_us(pts, first_pts),
                                       frame_planes(frame, info.out_width, info.out_height))
                    index += 1
        except av.error.FFmpegError as exc:
            # Damaged data: keep what was decoded, report where it stopped.
            self.decode_error = f"decoding stopped after frame {index}: {describe_os_error(exc)}"
            logger.warning("%s: %s", self.path, self.decode_error)
            return
        expected = self.info.frames
        # The header's count includes the frames an edit list hides (a trimmed
        # copy, ``ffmpeg -ss ... -c copy``): those are demuxed and decoded but
        # not shown, and are not missing.
        shown = expected - hidden
        if expected and index < shown:
            if packets < expected:
                # The container promised more frames than the data held (a cut-off file).
                self.decode_error = (f"input ends after {index} of the {shown} frames its header announces "
                                     f"(truncated file?)")
            else:
                self.decode_error = (f"only {index} of the {shown} frames its header announces could be decoded "
                                     f"(damaged data?)")
            logger.warning("%s: %s", self.path, self.decode_error)

    def frames(self, prefetch: bool = True) -> Iterator[DecodedFrame]:
        """Only the decoded video frames (decoded ahead in a background thread: :func:`prefetched`)."""
        frames = (item for item in self.items(audio=False) if isinstance(item, DecodedFrame))
        yield from (prefetched(frames) if prefetch else frames)


def _file_key(path: Path) -> tuple[str, int, int, int] | None:
    """What identifies a file's content for :data:`_FIRST_FRAMES` (None when it cannot be stat'ed)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (str(path), st.st_size, st.st_mtime_ns, st.st_ino)


#: Display rotation (degrees counter-clockwise) and pts of the first frame of
#: each file read in this process ((0, None) if it could not be decoded),
#: keyed by path, size, modification time and inode: a run opens its input up
#: to three times (the probe, the fitted crop's first pass, the encoding pass).
_FIRST_FRAMES: dict[tuple[str, int, int, int], tuple[int, int | None]] = {}


def encoder_options(codec: str, crf: int, preset: str) -> dict[str, str]:
    """Encoder options for a quality/speed request, per encoder family."""
    if codec in ("libx264", "libx265"):
        return {"crf": str(crf), "preset": preset}
    if codec in ("libvpx-vp9", "libvpx"):
        return {"crf": str(crf), "b": "0", "row-mt": "1"}
    if codec in ("libaom-av1", "libsvtav1"):
        return {"crf": str(crf)}
    if codec == "mpeg4":
        return {"qscale": str(max(1, min(31, round(crf / 2))))}
    return {}


def available_encoders() -> set[str]:
    """Video encoders of the PyAV build that stabcli can drive."""
    out = set()
    for name in ("libx264", "libx265", "libvpx-vp9", "libaom-av1", "libsvtav1", "mpeg4", "libopenh264"):
        try:
            codec = av.Codec(name, "w")
        except (av.error.FFmpegError, ValueError):
            continue
        if codec.type == "video":
            out.add(name)
    return out


class VideoWriter:
    """Encodes yuv420p planes (and remuxes audio) into a temporary file.

    ``commit()`` renames the temporary file to the final name; ``abort()``
    (and leaving the ``with`` block on an exception) removes it. Nothing ever
    appears under the final name unless the whole file was written.
    """

    def __init__(
        self,
        final_path: Path,
        width: int,
        height: int,
        time_base: Fraction,
        rate: Fraction,
        codec: str = "libx264",
        crf: int = 18,
        preset: str = "medium",
        audio_template: Any = None,
        metadata: dict[str, str] | None = None,
        rotation_deg: int = 0,
    ) -> None:
        self.final_path = final_path
        self.tmp_path = temporary_path(final_path)
        fmt = "mp4" if final_path.suffix.lower() in (".mp4", ".m4v", ".mov") else None
        try:
            self.container = av.open(ffmpeg_url(self.tmp_path), mode="w", format=fmt or final_path.suffix.lstrip(".") or "mp4",
                                     options={"movflags": "+faststart"} if fmt == "mp4" else {})
        except (av.error.FFmpegError, ValueError, OSError) as exc:
            raise OutputError(f"{final_path}: cannot create output ({describe_os_error(exc)})") from None
        problem = video_encoder_problem(codec)
        if problem is not None:
            self._discard()
            raise OutputError(f"{final_path}: {problem}")
        try:
            stream = self.container.add_stream(codec, rate=rate, options=encoder_options(codec, crf, preset))
        except (av.error.FFmpegError, ValueError) as exc:
            self._discard()
            raise OutputError(f"{final_path}: encoder {codec!r} not available ({describe_os_error(exc)})") from None
        if not isinstance(stream, av.video.stream.VideoStream):
            self._discard()
            raise OutputError(f"{final_path}: {codec!r} is not a video encoder")
        self.stream = stream
        if THREADS.per_codec:
            self.stream.codec_context.thread_count = THREADS.per_codec
        self.stream.width = width
        self.stream.height = height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = time_base
        self.stream.codec_context.time_base = time_base
        if rotation_deg:
            # Carry the input's display matrix over: players show the output
            # turned as they show the input (the pixels stay as coded).
            self.stream.set_display_rotation(rotation_deg)
        self.time_base = time_base
        for key, value in (metadata or {}).items():
            self.container.metadata[key] = value
        self.audio_out = None
        self.audio_note = "none in input" if audio_template is None else "remuxed"
        if audio_template is not None:
            try:
                self.audio_out = self.container.add_stream_from_template(audio_template)
            except (av.error.FFmpegError, ValueError) as exc:
                self.audio_note = f"dropped: {describe_os_error(exc)}"
                logger.warning("%s: audio not copied (%s)", final_path, self.audio_note)
        self.frames_written = 0
        self._closed = False

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is not None or not self._closed:
            self.abort()

    def write(self, planes: Planes, pts: int) -> None:
        frame = planes_frame(planes)
        frame.pts = pts
        frame.time_base = self.time_base
        try:
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
        except (av.error.FFmpegError, OSError) as exc:
            raise OutputError(f"{self.final_path}: cannot write ({describe_os_error(exc)})") from None
        self.frames_written += 1

    def mux_audio(self, packet: av.Packet[Any]) -> None:
        if self.audio_out is None:
            return
        packet.stream = self.audio_out
        try:
            self.container.mux(packet)
        except av.error.FFmpegError as exc:
            if "dropped" not in self.audio_note:
                self.audio_note = f"dropped: {describe_os_error(exc)}"
                logger.warning("%s: audio packet not muxed (%s)", self.final_path, self.audio_note)
            self.audio_out = None

    def finish(self) -> None:
        """Flush the encoder and close the temporary file (not yet renamed)."""
        try:
            for packet in self.stream.encode(None):
                self.container.mux(packet)
            self.container.close()
        except (av.error.FFmpegError, OSError) as exc:
            self.abort()
            raise OutputError(f"{self.final_path}: cannot write ({describe_os_error(exc)})") from None
        self._closed = True

    def commit(self) -> None:
        """Rename the finished temporary file to its final name."""
        os.replace(self.tmp_path, self.final_path)

    def _discard(self) -> None:
        try:
            self.container.close()
        except Exception:
            pass
        self.tmp_path.unlink(missing_ok=True)

    def abort(self) -> None:
        """Close and delete the temporary file."""
        if not self._closed:
            self._closed = True
            self._discard()
        else:
            self.tmp_path.unlink(missing_ok=True)


def probe_timestamps(path: Path) -> list[float]:
    """Presentation times (s) of every frame of ``path``, in decode order (for tests)."""
    out = []
    with av.open(ffmpeg_url(path)) as c:
        s = c.streams.video[0]
        tb = s.time_base or Fraction(1, 90000)
        for f in c.decode(s):
            out.append(float(f.pts * tb) if f.pts is not None else math.nan)
    return out


@dataclass
class ThreadBudget:
    """Threads each decoder and encoder of this process may use (0: FFmpeg's own choice, by the cores).

    Set by :func:`set_thread_budget` in the workers of a batch (``--jobs N``):
    N processes whose codecs each start a thread per core would oversubscribe
    the machine.
    """

    per_codec: int = 0


THREADS = ThreadBudget()


def set_thread_budget(threads: int) -> None:
    """Give each codec of this process ``threads`` threads (OpenCV's count is set by the
    parent before it forks the workers: ``cv2.setNumThreads`` hangs in a forked child)."""
    THREADS.per_codec = max(1, threads)


_T = TypeVar("_T")
_END = object()


def prefetched(items: Iterable[_T], depth: int = 4) -> Iterator[_T]:
    """``items`` produced by a background thread, at most ``depth`` ahead.

    Decoding (FFmpeg releases the GIL) then runs on the other core while this
    thread analyses or warps the previous frame. The order, the items and the
    exceptions are those of ``items`` (an exception is re-raised here, at the
    point where the item would have come). Closing this generator early (a
    ``break``, an error in the consumer, Ctrl-C) stops the producer after at
    most one more item and waits for it, so the reader can be closed safely.
    """
    q: queue.Queue[Any] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()
    failure: list[BaseException] = []

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        except BaseException as exc:
            failure.append(exc)
        finally:
            close = getattr(items, "close", None)
            if stop.is_set() and close is not None:
                close()  # finish the source generator in its own thread
            while not stop.is_set():
                try:
                    q.put(_END, timeout=0.1)
                    break
                except queue.Full:
                    continue

    thread = threading.Thread(target=produce, name="stabcli-decode", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                break
            yield item
        if failure:
            raise failure[0]
    finally:
        stop.set()
        thread.join()


class EncodeThread:
    """Runs the encoders in a background thread while the next frame is analysed.

    PyAV releases the GIL while encoding, so analysis (OpenCV, also GIL-free)
    and encoding overlap. The queue is bounded: memory does not grow with the
    video. The writers are touched only by this thread until :meth:`close` or
    :meth:`cancel` returns, and the first exception raised here is re-raised in
    the caller.

    Parameters
    ----------
    work : callable
        Called with each item given to :meth:`put`.
    maxsize : int
        Items queued at most (frames in flight).
    """

    def __init__(self, work: Callable[..., None], maxsize: int = 4) -> None:
        self._work = work
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(maxsize=maxsize)
        self.error: BaseException | None = None
        self._cancelled = False
        self._thread = threading.Thread(target=self._loop, name="stabcli-encode", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self.error is not None or self._cancelled:
                continue  # drain after a failure or a cancel
            try:
                self._work(*item)
            except BaseException as exc:
                self.error = exc

    def put(self, *item: Any) -> None:
        """Queue one item (blocks while the queue is full); re-raises the thread's error."""
        if self.error is not None:
            raise self.error
        self._queue.put(item)

    def close(self) -> None:
        """Wait for the queued work; re-raise its first error."""
        self._queue.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error

    def cancel(self) -> None:
        """Drop the queued work and wait until the thread has stopped.

        Called on the way out of an error or a signal, before the writers are
        aborted: closing a container while this thread still encodes into it
        crashes FFmpeg. A second Ctrl-C or SIGTERM during the wait does not
        cut it short (the wait is at most one frame's encoding).
        """
        self._cancelled = True
        while self._thread.is_alive():
            try:
                while True:
                    self._queue.get_nowait()
            except queue.Empty:
                pass
            try:
                self._queue.put_nowait(None)
                self._thread.join()
            except queue.Full:
                continue
            except BaseException:
                continue


def creation_time_tag(path: Path) -> str | None:
    """The container's (or the video stream's) ``creation_time`` tag, None if absent."""
    check_video_file(path)
    try:
        with av.open(ffmpeg_url(path)) as c:
            tag = c.metadata.get("creation_time") or c.streams.video[0].metadata.get("creation_time")
    except (av.error.FFmpegError, IndexError, OSError) as exc:
        raise VideoError(f"{path}: not a readable video ({describe_os_error(exc)})") from None
    return str(tag) if tag else None


def video_encoder_problem(codec: str) -> str | None:
    """Why ``codec`` cannot encode video in this PyAV build, or None when it can."""
    try:
        kind = av.Codec(codec, "w").type
    except (ValueError, av.error.FFmpegError):
        return f"encoder {codec!r} is not available in this FFmpeg build"
    if kind != "video":
        return f"{codec!r} is not a video encoder (it encodes {kind})"
    return None


def copy_packet(packet: av.Packet[Any]) -> av.Packet[Any]:
    """A new packet with the same data and timing (muxing hands a packet's data to the muxer,
    so one packet cannot go into two files)."""
    out = av.Packet(bytes(packet))
    out.pts, out.dts, out.time_base = packet.pts, packet.dts, packet.time_base
    out.duration = packet.duration
    return out
