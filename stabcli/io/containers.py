"""Output containers and encoders: the formats, what each accepts, and what carries over from the input.

stabcli writes MP4 (the default), QuickTime MOV (ProRes, DNxHR: what editors
take) or Matroska. What a pilot's file carries beyond its pictures goes
along, as ``ffmpeg -map 0 -c:a copy -c:d copy -map_metadata 0`` would:

* the container's metadata (creation time, GPS location, make, model,
  firmware) but for the keys the muxer writes itself (brands, ``encoder``);
* each stream's tags (language, timecode) but the encoder's and handler's
  names of the re-encoded video;
* the data streams (GoPro's GPMF telemetry, other cameras' metadata tracks)
  that the chosen container can hold: each is tried in a header written to
  memory first, so a stream MP4 cannot hold (GoPro's ``SOS`` track) is left
  out, and said so, instead of failing the run. A timecode track is not
  copied: the muxer writes it again from the video's ``timecode`` tag.

:func:`check_encoder` opens the chosen encoder once on a frame of the
output's size, in the chosen container and pixel format, before any work:
an encoder this FFmpeg build lacks, a container that cannot hold it, a
pixel format it cannot take, or a hardware encoder without its device is a
one-line error that names a working choice.
"""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import av
import av.logging

from stabcli.io.files import describe_os_error

logger = logging.getLogger(__name__)

#: ``--output-format`` names and FFmpeg's muxer and file suffix for each.
OUTPUT_FORMATS: dict[str, tuple[str, str]] = {"mp4": ("mp4", ".mp4"), "mov": ("mov", ".mov"),
                                              "mkv": ("matroska", ".mkv")}
#: The output format a file name's suffix asks for.
SUFFIX_FORMATS = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "mkv"}
#: Container keys the muxer writes itself (copying them would describe the camera's file, not this one).
MUXER_KEYS = frozenset({"major_brand", "minor_version", "compatible_brands", "encoder"})
#: Stream tags that describe the input's encoder or track, not the re-encoded video.
REENCODED_STREAM_KEYS = frozenset({"encoder", "handler_name", "vendor_id", "duration"})
#: Words in the names of FFmpeg's hardware encoders (they need a device, not only the library).
HARDWARE_WORDS = ("nvenc", "qsv", "vaapi", "amf", "videotoolbox", "v4l2m2m", "mediacodec", "vulkan", "omx", "rkmpp",
                  "mf")



def encoder_log_level() -> str:
    """How loud the encoder libraries' own logs are (x265 and SVT-AV1 print to the terminal themselves):
    ``debug`` or ``info`` when stabcli's logger is at that level (``stabcli --log-level``), else ``error``."""
    level = logging.getLogger("stabcli").getEffectiveLevel()
    return "debug" if level <= logging.DEBUG else "info" if level <= logging.INFO else "error"


def muxer(output_format: str) -> str:
    """FFmpeg's muxer name of an ``--output-format``."""
    return OUTPUT_FORMATS[output_format][0]


def suffix(output_format: str) -> str:
    """The file suffix of an ``--output-format`` (``.mp4``, ``.mov``, ``.mkv``)."""
    return OUTPUT_FORMATS[output_format][1]


def is_hardware(codec: str) -> bool:
    """Whether ``codec`` is one of FFmpeg's hardware encoders (``h264_nvenc``, ``hevc_qsv``, ...)."""
    parts = codec.lower().split("_")
    return len(parts) > 1 and any(p in HARDWARE_WORDS for p in parts[1:])


def encoder_pix_fmts(codec: str) -> list[str]:
    """The pixel formats ``codec`` encodes, as FFmpeg lists them (empty: it does not say)."""
    try:
        formats = av.Codec(codec, "w").video_formats or []
    except (ValueError, av.error.FFmpegError):
        return []
    return [f.name for f in formats]


def pix_fmt_depth(pix_fmt: str) -> int:
    """Bits per component of a pixel format (8 when FFmpeg does not know it)."""
    try:
        return int(av.VideoFormat(pix_fmt).components[0].bits)
    except (ValueError, IndexError, av.error.FFmpegError):
        return 8


#: Pixel formats tried, in order, for an 8-bit and for a deeper input: the input's depth and
#: 4:2:0 first, then more chroma, then (for an encoder without any of those) the other depth.
_PREFERRED_8 = ("yuv420p", "nv12", "yuv422p", "nv16", "yuv444p", "yuv420p10le", "p010le", "yuv422p10le",
                "yuv444p10le")
_PREFERRED_10 = ("yuv420p10le", "p010le", "yuv422p10le", "p210le", "yuv444p10le", "yuv420p12le", "yuv420p",
                 "nv12", "yuv422p", "yuv444p")


def output_pix_fmt(codec: str, input_depth: int, requested: str | None = None) -> str:
    """The pixel format the stabilized video is encoded in.

    ``requested`` (``--pix-fmt``) when given; else the first of the encoder's
    formats with the input's depth (8, or 10 for a 10- or 12-bit input) and
    4:2:0 chroma, then more chroma (ProRes and DNxHR are 4:2:2), then the
    other depth. Raises ``ValueError`` with a one-line reason when
    ``requested`` is not one the encoder takes.
    """
    supported = encoder_pix_fmts(codec)
    if requested is not None:
        if supported and requested not in supported:
            raise ValueError(f"--pix-fmt {requested}: {codec} encodes {', '.join(supported)}; "
                             f"use --pix-fmt {output_pix_fmt(codec, input_depth)}")
        return requested
    if not supported:
        return "yuv420p"
    for name in (_PREFERRED_10 if input_depth > 8 else _PREFERRED_8):
        if name in supported:
            return name
    return supported[0]


def encoder_options(codec: str, crf: int, preset: str, pix_fmt: str = "yuv420p") -> dict[str, str]:
    """Encoder options for a quality/speed request, per encoder family (and its log level)."""
    log = encoder_log_level()
    if codec == "libx264":
        return {"crf": str(crf), "preset": preset}
    if codec == "libx265":
        return {"crf": str(crf), "preset": preset, "x265-params": f"log-level={log}"}
    if codec in ("libvpx-vp9", "libvpx"):
        return {"crf": str(crf), "b": "0", "row-mt": "1"}
    if codec in ("libaom-av1", "libsvtav1"):
        return {"crf": str(crf)}
    if codec == "mpeg4":
        return {"qscale": str(max(1, min(31, round(crf / 2))))}
    if codec in ("prores_ks", "prores", "prores_aw"):
        return {"profile": "4444" if pix_fmt.startswith(("yuv444", "yuva444")) else "hq"}
    if codec == "dnxhd":
        if pix_fmt.startswith(("yuv444", "gbrp")):
            return {"profile": "dnxhr_444"}
        return {"profile": "dnxhr_hqx" if pix_fmt_depth(pix_fmt) > 8 else "dnxhr_hq"}
    if codec.endswith("_nvenc"):
        return {"rc": "vbr", "cq": str(crf)}
    if codec.endswith("_qsv"):
        return {"global_quality": str(crf)}
    if codec.endswith("_vaapi"):
        return {"qp": str(crf)}
    return {}


def quiet_encoder_libraries() -> None:
    """SVT-AV1 prints its banner unless told otherwise (x265 is told through its options)."""
    levels = {"error": "1", "info": "3", "debug": "4"}
    os.environ.setdefault("SVT_LOG", levels[encoder_log_level()])


def available_encoders() -> set[str]:
    """The software video encoders stabcli names options for that this PyAV build has."""
    return {name for name in ("libx264", "libx265", "libvpx-vp9", "libaom-av1", "libsvtav1", "mpeg4", "libopenh264")
            if video_encoder_problem(name) is None}


def video_encoder_problem(codec: str) -> str | None:
    """Why ``codec`` cannot encode video in this PyAV build, or None when it can."""
    try:
        kind = av.Codec(codec, "w").type
    except (ValueError, av.error.FFmpegError):
        return (f"encoder {codec!r} is not available in this FFmpeg build "
                f"(stabcli --list-codecs shows the usable ones)")
    if kind != "video":
        return f"{codec!r} is not a video encoder (it encodes {kind})"
    return None


def _open_problem(codec: str, fmt: str, pix_fmt: str, width: int, height: int, options: Mapping[str, str]) -> str | None:
    """Encode one grey frame of the output's size into ``fmt`` in memory: None if it works, else why not."""
    quiet_encoder_libraries()
    buf = io.BytesIO()
    level = av.logging.get_level()
    av.logging.set_level(av.logging.ERROR)
    try:
        with av.logging.Capture() as logs, av.open(buf, mode="w", format=muxer(fmt)) as out:
            stream = out.add_stream(codec, rate=30, options=dict(options))
            if not isinstance(stream, av.video.stream.VideoStream):
                return f"{codec!r} is not a video encoder"
            stream.width, stream.height, stream.pix_fmt = width, height, pix_fmt
            frame = av.VideoFrame(width, height, "yuv420p").reformat(format=pix_fmt)
            frame.pts = 0
            # Encoding opens the encoder (a device is looked for here); the header is where a muxer
            # refuses a codec. The packets themselves are not muxed: that is the run's business.
            list(stream.encode(frame))
            list(stream.encode(None))
            out.start_encoding()
    except (av.error.FFmpegError, ValueError, OSError) as exc:
        # FFmpeg's own last words say why (``Cannot load libcuda.so.1``); the error code alone does not.
        said = [str(text).strip() for lvl, _, text in logs if lvl <= av.logging.ERROR and str(text).strip()]
        return said[-1] if said else describe_os_error(exc)
    finally:
        av.logging.set_level(level)
    return None


def check_encoder(codec: str, output_format: str, pix_fmt: str, width: int, height: int,
                  options: Mapping[str, str]) -> str | None:
    """Why the stabilized video cannot be written with these choices (a one-line reason that names a
    working choice), or None when a frame of its size encodes into its container."""
    problem = video_encoder_problem(codec)
    if problem is not None:
        return problem
    reason = _open_problem(codec, output_format, pix_fmt, width, height, options)
    if reason is None:
        return None
    if _container_refuses(reason):
        others = {f: _open_problem(codec, f, pix_fmt, width, height, options) for f in OUTPUT_FORMATS
                  if f != output_format}
        works = [f for f, p in others.items() if p is None]
        if works:
            return f"the {output_format} container cannot hold {codec} video; use --output-format {works[0]}"
        held = [(f, p) for f, p in others.items() if p is not None and not _container_refuses(p)]
        if held:
            return (f"the {output_format} container cannot hold {codec} video, and in {held[0][0]} it cannot "
                    f"encode {width}x{height} {pix_fmt} ({held[0][1]}); use --codec libx264")
        return f"the {output_format} container cannot hold {codec} video; use --codec libx264"
    if is_hardware(codec):
        return f"{codec}: no usable device ({reason}); use --codec libx264"
    return f"{codec}: cannot encode {width}x{height} {pix_fmt} ({reason}); use --codec libx264"


def _container_refuses(reason: str) -> bool:
    return "does not support" in reason or "not currently supported in container" in reason


@dataclass(frozen=True)
class EncoderRow:
    """One line of ``stabcli --list-codecs``."""

    name: str
    description: str
    usable: bool
    reason: str
    pix_fmts: tuple[str, ...]
    formats: tuple[str, ...]


def list_encoders(width: int = 256, height: int = 144) -> list[EncoderRow]:
    """Every video encoder of the PyAV build, each tried on a frame of ``width`` x ``height``: whether it
    opens (a hardware encoder needs its device), its pixel formats, and the containers that take it."""
    quiet_encoder_libraries()
    rows = []
    seen = set()
    for available in sorted(av.codecs_available):
        try:
            codec = av.Codec(available, "w")
        except (ValueError, av.error.FFmpegError):
            continue
        # A codec's name opens its default encoder (``hevc``: libx265): list each encoder once.
        name = codec.name
        if codec.type != "video" or name in seen:
            continue
        seen.add(name)
        pix = output_pix_fmt(name, 8)
        opts = encoder_options(name, 23, "veryfast", pix)
        problems = {f: _open_problem(name, f, pix, width, height, opts) for f in OUTPUT_FORMATS}
        formats = tuple(f for f, p in problems.items() if p is None)
        if formats:
            reason = ""
        elif all(_container_refuses(str(p)) for p in problems.values()):
            reason = "none of mp4, mov, mkv can hold it"
        else:
            reason = next(str(p) for p in problems.values() if not _container_refuses(str(p)))
        rows.append(EncoderRow(name, codec.long_name or "", bool(formats), reason, tuple(encoder_pix_fmts(name)),
                               formats))
    return sorted(rows, key=lambda r: r.name)


def container_metadata(source: Mapping[str, str], note: str) -> dict[str, str]:
    """The output's container metadata: the input's (creation time, location, make, model, firmware, ...)
    but the muxer's own keys, and ``note`` as the comment (after the input's own comment, if any)."""
    out = {k: v for k, v in source.items() if k.lower() not in MUXER_KEYS and v}
    comment = out.get("comment")
    out["comment"] = f"{comment} ({note})" if comment else note
    return out


def stream_metadata(source: Mapping[str, str], reencoded: bool) -> dict[str, str]:
    """A stream's tags for its copy: all of them for a copied stream; a re-encoded video's without its
    encoder's and handler's names (the input's camera encoder did not write it)."""
    return {k: v for k, v in source.items() if v and not (reencoded and k.lower() in REENCODED_STREAM_KEYS)}


def is_timecode_track(stream: Any) -> bool:
    """A data stream that is a timecode track (``tmcd``): it carries a ``timecode`` tag and no codec."""
    return stream.type == "data" and stream.name is None and "timecode" in stream.metadata


@dataclass(frozen=True)
class DataStreamChoice:
    """Which of the input's data streams go into the output, and why the others do not."""

    copied: tuple[Any, ...]
    left_out: tuple[tuple[str, str], ...]

    def report(self, packets: dict[int, int] | None = None) -> dict[str, Any]:
        """The summary's ``video.data_streams``; with ``packets`` (the packets muxed per input stream
        index), a stream FFmpeg read no packet from is left out, not copied (GoPro's ``SOS`` track:
        its samples have no codec FFmpeg knows, so only its header would be written)."""
        copied = [s for s in self.copied if packets is None or packets.get(s.index, 0) > 0]
        empty = [s for s in self.copied if s not in copied]
        return {"copied": [describe_stream(s) for s in copied],
                "left_out": [{"stream": name, "why": why} for name, why in self.left_out]
                + [{"stream": describe_stream(s), "why": "no packet to copy (FFmpeg reads none from it)"}
                   for s in empty]}


def describe_stream(stream: Any) -> str:
    """A data stream's name for people: its handler's name (``GoPro MET``) or codec, and index."""
    handler = str(stream.metadata.get("handler_name", "")).strip("\x00\x0b\x20")
    return f"#{stream.index} {handler or stream.name or 'data'}"


def choose_data_streams(streams: Sequence[Any], output_format: str, wanted: bool) -> DataStreamChoice:
    """The data streams of ``streams`` the output takes: each is tried alone in an ``output_format`` header
    written to memory (a muxer refuses a stream only when it writes its header)."""
    copied: list[Any] = []
    left: list[tuple[str, str]] = []
    for s in streams:
        if is_timecode_track(s):
            left.append((describe_stream(s), "a timecode track: written again from the video's timecode tag"))
            continue
        if not wanted:
            left.append((describe_stream(s), "--no-data-streams"))
            continue
        problem = _header_problem(output_format, [s])
        if problem is None:
            copied.append(s)
        else:
            other = [f for f in OUTPUT_FORMATS if f != output_format and _header_problem(f, [s]) is None]
            left.append((describe_stream(s), f"the {output_format} container cannot hold it ({problem})"
                         + (f"; --output-format {other[0]} can" if other else "")))
    return DataStreamChoice(tuple(copied), tuple(left))


def _header_problem(output_format: str, streams: Iterable[Any]) -> str | None:
    try:
        with av.open(io.BytesIO(), mode="w", format=muxer(output_format)) as out:
            for s in streams:
                out.add_stream_from_template(s)
            out.start_encoding()
    except (av.error.FFmpegError, ValueError, OSError) as exc:
        return describe_os_error(exc)
    return None


def muxer_options(output_format: str) -> dict[str, str]:
    """MP4 and MOV: the index at the front (playback starts before the download ends) and every metadata
    key kept (``use_metadata_tags``: make, model, firmware; the plain muxer keeps only its own list)."""
    if output_format in ("mp4", "mov"):
        return {"movflags": "+faststart+use_metadata_tags"}
    return {}
