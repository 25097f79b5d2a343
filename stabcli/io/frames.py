"""Frames as yuv420p planes: PyAV frames to planes and back, and the FFmpeg URL of a local file.

Frames travel as yuv420p planes (Y full size, U and V half size): the luma
plane is the grey image the analysis needs, and warping three planes costs
half of warping BGR. Odd widths or heights are padded by one replicated
row/column to the even size yuv420p requires (as ``pad=ceil(iw/2)*2`` would);
the padded size is the output size and is reported in the summary.

The planes keep the input's value range: a full-range input (GoPro and
phone footage, MJPEG: ``yuvj420p`` or a ``color_range`` of ``pc``) stays
full range, and the writer tags its outputs with the input's
:class:`ColorTags`, so players and decoders show them with the input's
levels. (Untagged, a full-range output is read as limited range: its
contrast stretched by 255/219 and its shadows and highlights clipped.)

A deeper input (10 or 12 bits) encoded at its depth travels as yuv420p10le
planes in uint16 (:data:`PLANES_FORMATS`); the analysis reads their top 8 bits.

These are what the reader (:mod:`stabcli.io.videoreader`) and the writer
(:mod:`stabcli.io.videowriter`) share.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
from numpy.typing import NDArray

from stabcli.types import Planes


def ffmpeg_url(path: Path) -> str:
    """The FFmpeg URL of a local file: ``file:`` and the absolute path.

    FFmpeg reads the part of a name before a ``:`` as a protocol, so a plain
    ``2024-05-01T10:30:00.mp4`` would be "Protocol not found"; every video
    stabcli opens or writes goes through this.
    """
    return "file:" + os.path.abspath(path)


#: AVColorRange values (FFmpeg's, as PyAV's ``ColorRange``).
RANGE_UNSPECIFIED, RANGE_LIMITED, RANGE_FULL = 0, 1, 2
_RANGE_NAMES = {RANGE_UNSPECIFIED: "unspecified", RANGE_LIMITED: "limited (tv)", RANGE_FULL: "full (pc)"}
#: AVColorSpace/Primaries/TransferCharacteristic "unspecified".
_UNSPECIFIED = 2


@dataclass(frozen=True)
class ColorTags:
    """A video's colour description: value range and the matrix, primaries and transfer tags (FFmpeg's codes).

    ``range`` is the range of the yuv420p planes stabcli works on (see
    :func:`frame_planes`), which is what the outputs are tagged with.
    """

    range: int = RANGE_UNSPECIFIED
    space: int = _UNSPECIFIED
    primaries: int = _UNSPECIFIED
    trc: int = _UNSPECIFIED

    @classmethod
    def of_frame(cls, frame: av.VideoFrame) -> ColorTags:
        """The tags of a decoded frame, with the range its planes will have as yuv420p."""
        # An RGB frame's matrix tag (RGB) does not describe the YUV it becomes.
        space = int(frame.colorspace or _UNSPECIFIED) if _is_yuv(frame.format.name) else _UNSPECIFIED
        return cls(_planes_range(frame), space,
                   int(frame.color_primaries or _UNSPECIFIED), int(frame.color_trc or _UNSPECIFIED))

    @property
    def range_name(self) -> str:
        return _RANGE_NAMES.get(self.range, str(self.range))


def _is_yuv(name: str) -> bool:
    return name.startswith(("yuv", "nv", "p0", "p2", "y2", "uyv", "yuyv"))


def _planes_range(frame: av.VideoFrame) -> int:
    """The value range of ``frame`` once it is yuv420p: a YUV frame keeps its own, anything else becomes limited."""
    name = frame.format.name
    if name.startswith("yuvj"):
        return RANGE_FULL
    if _is_yuv(name):
        return int(frame.color_range or RANGE_UNSPECIFIED)
    return RANGE_LIMITED


def _plane_array(plane: Any, dtype: type[np.unsignedinteger[Any]] = np.uint8) -> NDArray[Any]:
    buf = np.frombuffer(memoryview(plane), dtype=dtype)
    return buf.reshape(plane.height, plane.line_size // buf.itemsize)[:, : plane.width]


#: The planes' format at each working depth: 8 bits, or 10 (in uint16) for a deeper input.
PLANES_FORMATS = {8: "yuv420p", 10: "yuv420p10le"}


def frame_depth(frame: av.VideoFrame) -> int:
    """The working depth of a frame's planes: 10 for a 9- to 16-bit input, else 8."""
    try:
        bits = int(frame.format.components[0].bits)
    except (IndexError, AttributeError):
        bits = 8
    return 10 if bits > 8 else 8


def frame_planes(frame: av.VideoFrame, out_w: int, out_h: int, depth: int = 8) -> Planes:
    """yuv420p planes of ``frame`` (``depth`` 10: yuv420p10le in uint16), padded to the even size
    ``out_w`` x ``out_h``.

    A YUV frame keeps its value range (full stays full, limited stays
    limited: no requantization); RGB and grey frames are converted to
    limited-range yuv420p.
    """
    fmt = PLANES_FORMATS[depth]
    if frame.format.name != fmt:
        name = frame.format.name
        if _is_yuv(name):
            rng = _planes_range(frame)
            frame = frame.reformat(format=fmt, src_color_range=rng, dst_color_range=rng)
        else:
            frame = frame.reformat(format=fmt, dst_color_range=RANGE_LIMITED)
    if depth != 8:
        dtype: type[np.unsignedinteger[Any]] = np.uint16
        y16 = _plane_array(frame.planes[0], dtype)
        u16 = _plane_array(frame.planes[1], dtype)
        v16 = _plane_array(frame.planes[2], dtype)
        return _padded(y16, u16, v16, out_w, out_h)
    return _padded(_plane_array(frame.planes[0]), _plane_array(frame.planes[1]), _plane_array(frame.planes[2]),
                   out_w, out_h)


def _padded(y: NDArray[Any], u: NDArray[Any], v: NDArray[Any], out_w: int, out_h: int) -> Planes:
    if y.shape != (out_h, out_w):
        y = np.pad(y, ((0, out_h - y.shape[0]), (0, out_w - y.shape[1])), mode="edge")
    cu = (out_h // 2, out_w // 2)
    if u.shape != cu:
        u = np.ascontiguousarray(u[: cu[0], : cu[1]])
        v = np.ascontiguousarray(v[: cu[0], : cu[1]])
    return (np.ascontiguousarray(y), u, v)


def planes_frame(planes: Planes, color: ColorTags | None = None) -> av.VideoFrame:
    """A yuv420p (uint16 planes: yuv420p10le) ``av.VideoFrame`` from three planes (even size), tagged with
    ``color`` when given."""
    y, u, v = planes
    h, w = y.shape
    frame = av.VideoFrame(w, h, "yuv420p" if y.dtype == np.uint8 else "yuv420p10le")
    if color is not None:
        frame.color_range = color.range
        frame.colorspace = color.space
        frame.color_primaries = color.primaries
        frame.color_trc = color.trc
    for plane, arr in zip(frame.planes, (y, u, v)):
        ls = plane.line_size // arr.itemsize
        if arr.shape[1] != ls:
            arr = np.pad(arr, ((0, 0), (0, ls - arr.shape[1])))
        plane.update(np.ascontiguousarray(arr).tobytes())
    return frame
