"""Video in with PyAV: streaming decode to yuv420p planes, frame times, the first frame looked at once per file.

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
import stat
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Self

import av
import numpy as np

from stabcli.errors import VideoError
from stabcli.io.containers import pix_fmt_depth
from stabcli.io.files import describe_os_error
from stabcli.io.frames import ColorTags, ffmpeg_url, frame_planes
from stabcli.io.threads import THREADS, prefetched
from stabcli.types import GreyImage, Planes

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
    color : ColorTags
        The first frame's value range and colour tags (the outputs carry them).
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
    color: ColorTags = ColorTags()
    #: Bits per component of the input's pixel format (8, 10, 12).
    bit_depth: int = 8

    @property
    def nominal_dt_s(self) -> float:
        return float(1 / self.rate) if self.rate else 1 / 30


@dataclass(frozen=True)
class DecodedFrame:
    """One decoded frame: its pts and its yuv420p planes (even size; 10-bit in uint16 when the reader's
    ``depth`` is 10)."""

    index: int
    pts: int
    timestamp_us: int
    planes: Planes

    @property
    def grey(self) -> GreyImage:
        """The 8-bit luma the analysis works on (a 10-bit plane's top 8 bits)."""
        y = self.planes[0]
        return y if y.dtype == np.uint8 else (y >> 2).astype(np.uint8)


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
        rotation, first_pts, color = self._first_frame()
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
            rotation_deg=rotation, color=color, bit_depth=pix_fmt_depth(str(cc.pix_fmt)) if cc.pix_fmt else 8,
        )
        #: Bits of the planes :meth:`items` yields: 8, or 10 (uint16; set by the encoding pass of a deeper
        #: input encoded at its depth).
        self.depth = 8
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
        #: Data streams (GPMF and other telemetry, timecode): copied into the stabilized video.
        self.data = list(self.container.streams.data)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._peeked.clear()
        self.container.close()

    def _first_frame(self) -> tuple[int, int | None, ColorTags]:
        """Display rotation (degrees counter-clockwise), pts and colour tags of the first frame.

        ``(0, None, ColorTags())`` if it is unreadable.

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
        streams = [self.stream] + ([self.audio] if self.audio is not None else []) + self.data
        answer: tuple[int, int | None, ColorTags] | None = None
        try:
            for packet in self.container.demux(*streams):
                frames = list(packet.decode()) if packet.stream.type == "video" else []
                self._peeked.append((packet, frames))
                first = next((f for f in frames if isinstance(f, av.VideoFrame)), None)
                if first is not None:
                    answer = (round(first.rotation or 0), first.pts, ColorTags.of_frame(first))
                    break
        except (av.error.FFmpegError, ValueError, AttributeError):
            answer = None
        if answer is None:
            # No frame, or damaged data: start again on a fresh container (items() reports it).
            self._peeked.clear()
            self.container.close()
            self._open()
            answer = (0, None, ColorTags())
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

    def items(self, audio: bool = True, data: bool = False) -> Iterator[DecodedFrame | av.Packet[Any]]:
        """Decoded video frames and (optionally) audio and data packets, in demux order.

        Frame pts (and audio and data packet times) include :attr:`pts_offset`. Decoding
        stops, with :attr:`decode_error` set, at damaged data and at a change of
        the frame size (stabcli does not follow one: the frames before it are
        kept, as for a truncated file).
        """
        streams = ([self.stream] + ([self.audio] if (audio and self.audio is not None) else [])
                   + (self.data if data else []))
        index = 0
        first_pts: int | None = None
        last_pts: int | None = None
        default_step = max(1, round(1 / (self.info.rate * self.info.time_base))) if self.info.rate else 1
        info = self.info
        offset = self.pts_offset
        #: The offset in each passed-through stream's time base.
        shifts = {s.index: round(offset * info.time_base / s.time_base) if offset and s.time_base else 0
                  for s in streams[1:]}
        #: Video packets with data, and those an edit list hides (decoded, not shown).
        packets = hidden = 0
        try:
            for packet, decoded in self._packets(streams):
                if packet.stream.type != "video":
                    if packet.dts is not None:
                        shift = shifts[packet.stream.index]
                        if shift:
                            packet.dts += shift
                            if packet.pts is not None:
                                packet.pts += shift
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
                        logger.info("%s: %s", self.path, self.decode_error)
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
                                       frame_planes(frame, info.out_width, info.out_height, self.depth))
                    index += 1
        except av.error.FFmpegError as exc:
            # Damaged data: keep what was decoded, report where it stopped.
            self.decode_error = f"decoding stopped after frame {index}: {describe_os_error(exc)}"
            logger.info("%s: %s", self.path, self.decode_error)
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
            logger.info("%s: %s", self.path, self.decode_error)

    def frames(self, prefetch: bool = True) -> Iterator[DecodedFrame]:
        """Only the decoded video frames (decoded ahead in a background thread: :func:`~stabcli.io.threads.prefetched`)."""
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
_FIRST_FRAMES: dict[tuple[str, int, int, int], tuple[int, int | None, ColorTags]] = {}


def probe_timestamps(path: Path) -> list[float]:
    """Presentation times (s) of every frame of ``path``, in decode order (for tests)."""
    out = []
    with av.open(ffmpeg_url(path)) as c:
        s = c.streams.video[0]
        tb = s.time_base or Fraction(1, 90000)
        for f in c.decode(s):
            out.append(float(f.pts * tb) if f.pts is not None else math.nan)
    return out


def creation_time_tag(path: Path) -> str | None:
    """The container's (or the video stream's) ``creation_time`` tag, None if absent."""
    check_video_file(path)
    try:
        with av.open(ffmpeg_url(path)) as c:
            tag = c.metadata.get("creation_time") or c.streams.video[0].metadata.get("creation_time")
    except (av.error.FFmpegError, IndexError, OSError) as exc:
        raise VideoError(f"{path}: not a readable video ({describe_os_error(exc)})") from None
    return str(tag) if tag else None
