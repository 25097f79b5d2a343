"""Video out with PyAV: planes encoded, audio and data streams remuxed, into a temporary file renamed once complete.

:class:`VideoWriter` keeps every frame's pts as given (and so variable frame
rates), carries a display rotation over as the output's display matrix, and
copies what :class:`Passthrough` names (audio, data streams such as GoPro's
GPMF, container metadata and the video's tags: see
:mod:`stabcli.io.containers`). Frames are converted to the encoder's pixel
format (4:2:2 for ProRes and DNxHR, 10 bits) with their levels kept.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Self

import av

from stabcli.errors import OutputError
from stabcli.io.containers import encoder_options, muxer, muxer_options, quiet_encoder_libraries, video_encoder_problem
from stabcli.io.files import describe_os_error, temporary_path
from stabcli.io.frames import ColorTags, ffmpeg_url, planes_frame
from stabcli.io.threads import THREADS
from stabcli.types import Planes

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Passthrough:
    """What a writer copies from the input besides the pictures: its audio stream's template, its data
    streams' templates (GPMF, ...), the container's metadata and the video stream's tags."""

    audio: Any = None
    data: tuple[Any, ...] = ()
    metadata: dict[str, str] = field(default_factory=dict)
    video_metadata: dict[str, str] = field(default_factory=dict)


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
        passthrough: Passthrough | None = None,
        rotation_deg: int = 0,
        color: ColorTags | None = None,
        output_format: str = "mp4",
        pix_fmt: str = "yuv420p",
    ) -> None:
        self.final_path = final_path
        self.tmp_path = temporary_path(final_path)
        keep = passthrough or Passthrough()
        try:
            self.container = av.open(ffmpeg_url(self.tmp_path), mode="w", format=muxer(output_format),
                                     options=muxer_options(output_format))
        except (av.error.FFmpegError, ValueError, OSError) as exc:
            raise OutputError(f"{final_path}: cannot create output ({describe_os_error(exc)})") from None
        problem = video_encoder_problem(codec)
        if problem is not None:
            self._discard()
            raise OutputError(f"{final_path}: {problem}")
        quiet_encoder_libraries()
        try:
            stream = self.container.add_stream(codec, rate=rate, options=encoder_options(codec, crf, preset, pix_fmt))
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
        self.stream.pix_fmt = pix_fmt
        self.pix_fmt = pix_fmt
        self.stream.time_base = time_base
        self.stream.codec_context.time_base = time_base
        if rotation_deg:
            # Carry the input's display matrix over: players show the output
            # turned as they show the input (the pixels stay as coded).
            self.stream.set_display_rotation(rotation_deg)
        self.color = color
        if color is not None:
            cc = self.stream.codec_context
            cc.color_range = color.range
            cc.colorspace = color.space
            cc.color_primaries = color.primaries
            cc.color_trc = color.trc
        self.time_base = time_base
        for key, value in keep.metadata.items():
            self.container.metadata[key] = value
        for key, value in keep.video_metadata.items():
            self.stream.metadata[key] = value
        self.audio_out = None
        self.audio_note = "none in input" if keep.audio is None else "remuxed"
        if keep.audio is not None:
            try:
                self.audio_out = self.container.add_stream_from_template(keep.audio)
                for key, value in keep.audio.metadata.items():
                    self.audio_out.metadata[key] = value
            except (av.error.FFmpegError, ValueError) as exc:
                self.audio_note = f"dropped: {describe_os_error(exc)}"
                logger.warning("%s: audio not copied (%s)", final_path, self.audio_note)
        #: Output data stream of each copied input data stream, by the input's index, and the packets
        #: muxed into each.
        self.data_out: dict[int, Any] = {}
        self.data_packets: dict[int, int] = {}
        for template in keep.data:
            out = self.container.add_stream_from_template(template)
            for key, value in template.metadata.items():
                out.metadata[key] = value
            self.data_out[template.index] = out
        self.frames_written = 0
        self._closed = False

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is not None or not self._closed:
            self.abort()

    def write(self, planes: Planes, pts: int) -> None:
        frame = planes_frame(planes, self.color)
        if frame.format.name != self.pix_fmt:
            # ProRes, DNxHR (4:2:2), a deeper or shallower --pix-fmt: the same levels, converted.
            rng = self.color.range if self.color is not None else None
            frame = frame.reformat(format=self.pix_fmt, src_color_range=rng, dst_color_range=rng)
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

    def mux_data(self, packet: av.Packet[Any]) -> None:
        """A packet of a copied data stream (GPMF, ...); packets of streams not copied are ignored."""
        index = packet.stream.index
        out = self.data_out.get(index)
        if out is None:
            return
        packet.stream = out
        try:
            self.container.mux(packet)
        except av.error.FFmpegError as exc:
            logger.warning("%s: data stream not copied further (%s)", self.final_path, describe_os_error(exc))
            self.data_out.pop(index, None)
            return
        self.data_packets[index] = self.data_packets.get(index, 0) + 1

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


def copy_packet(packet: av.Packet[Any]) -> av.Packet[Any]:
    """A new packet with the same data and timing (muxing hands a packet's data to the muxer,
    so one packet cannot go into two files)."""
    out = av.Packet(bytes(packet))
    out.pts, out.dts, out.time_base = packet.pts, packet.dts, packet.time_base
    out.duration = packet.duration
    return out
