"""Frames as yuv420p planes: PyAV frames to planes and back, and the FFmpeg URL of a local file.

Frames travel as yuv420p planes (Y full size, U and V half size): the luma
plane is the grey image the analysis needs, and warping three planes costs
half of warping BGR. Odd widths or heights are padded by one replicated
row/column to the even size yuv420p requires (as ``pad=ceil(iw/2)*2`` would);
the padded size is the output size and is reported in the summary.

These are what the reader (:mod:`stabcli.io.videoreader`) and the writer
(:mod:`stabcli.io.videowriter`) share.
"""

from __future__ import annotations

import os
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
