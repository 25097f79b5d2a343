"""Stability score and sharpness of a video's own pictures (no stabcli records needed).

:func:`video_stability` measures any video, stabcli output or not, as the
project's issues quote it (their ``stability_score.py`` script):

* ``ss_trans``, ``ss_rot``: Liu et al. 2013 style stability scores of the
  video's inter-frame motion. A similarity between each pair of consecutive
  luma frames (:func:`frame_similarity`: Shi-Tomasi corners, pyramidal
  Lucas-Kanade, RANSAC partial affine), the series of its translation
  magnitude ``hypot(tx, ty)`` and of its rotation ``atan2(m10, m00)``, and
  for each series the share of its spectral energy in the 5 lowest non-zero
  frequencies (:func:`stabcli.evaluate.transform_metrics.frequency_energy_ratio`).
  1 is perfectly smooth; unlike ITF, blur does not raise it.
* ``sharpness``: mean ``|Laplacian|`` of the luma of every 5th frame, 10 %
  cut from each side (:func:`sharpness_of`), grey levels per pixel.

Unlike :func:`stabcli.evaluate.transform_metrics.stability_score` of the
``stability`` of ``stabcli metrics``, which scores the output *path* built
from a stabcli output's recorded corrections, this scores the motion seen in
the pictures, so it compares a stabilized video with its input or with any
other stabilizer's output.

The frames are the coded luma (``DecodedFrame.planes[0]``, as ITF uses),
where the issues' script takes PyAV's ``to_ndarray(format="gray")``, a grey
computed back from RGB (about 1.5 grey levels away from the luma, depending
on the colour). The sharpness agrees; the similarity does not always: where
a clip shows two motions of similar support (a near and a far layer), RANSAC
may pick the other one on a frame pair, and the scores can differ by a few
hundredths (``gopro_hero7.mp4``: 0.687 / 0.202 here, 0.711 / 0.179 there).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from stabcli.evaluate.transform_metrics import frequency_energy_ratio
from stabcli.io.videoreader import VideoReader
from stabcli.types import FloatArray, GreyImage

#: Corners looked for in each frame (``cv2.goodFeaturesToTrack``): count, quality level, minimum distance (px).
CORNERS = 400
CORNER_QUALITY = 0.01
CORNER_DISTANCE_PX = 8
#: Fewer corners, or fewer tracked ones, than this: the pair's motion is taken as the identity.
MIN_TRACKS = 8
#: RANSAC inlier threshold of ``cv2.estimateAffinePartial2D``, pixels.
RANSAC_PX = 2.0
#: Low frequencies counted by the stability score (DFT bins 1..5).
LOW_FREQUENCIES = 5
#: Sharpness: every ``SHARPNESS_STEP``-th frame, without ``1 / SHARPNESS_MARGIN`` of each side.
SHARPNESS_STEP = 5
SHARPNESS_MARGIN = 10


class VideoStability(NamedTuple):
    """Stability scores and sharpness of one video (:func:`video_stability`).

    Attributes
    ----------
    ss_trans, ss_rot : float
        Share, in [0, 1], of the spectral energy of the inter-frame translation
        magnitude (rotation) in its 5 lowest non-zero frequencies; 1 is
        perfectly smooth. NaN when the video is too short to have more than
        5 non-zero frequencies (fewer than 13 frames).
    sharpness : float
        Mean absolute Laplacian of the luma, grey levels (NaN without frames).
    frames : int
        Frames decoded.
    """

    ss_trans: float
    ss_rot: float
    sharpness: float
    frames: int


def frame_similarity(prev: GreyImage, cur: GreyImage) -> FloatArray | None:
    """Similarity (rotation, uniform scale, translation) taking ``prev`` to ``cur``.

    Up to :data:`CORNERS` Shi-Tomasi corners of ``prev`` (quality
    :data:`CORNER_QUALITY`, :data:`CORNER_DISTANCE_PX` apart) followed into
    ``cur`` by pyramidal Lucas-Kanade (OpenCV's defaults: 21 px window, 3
    levels), then ``cv2.estimateAffinePartial2D`` with RANSAC
    (:data:`RANSAC_PX`).

    Parameters
    ----------
    prev, cur : arrays, shape (H, W), uint8
        Consecutive luma frames.

    Returns
    -------
    array, shape (2, 3), float64, or None
        ``[[s cos a, -s sin a, tx], [s sin a, s cos a, ty]]`` (the
        ``cv2.warpAffine`` form, pixels); None with fewer than
        :data:`MIN_TRACKS` corners or tracks, or when RANSAC finds no model.
    """
    pts = cv2.goodFeaturesToTrack(prev, CORNERS, CORNER_QUALITY, CORNER_DISTANCE_PX)
    if pts is None or len(pts) < MIN_TRACKS:
        return None
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None)
    ok = status.ravel() == 1
    if int(ok.sum()) < MIN_TRACKS:
        return None
    m, _ = cv2.estimateAffinePartial2D(pts[ok], nxt[ok], method=cv2.RANSAC, ransacReprojThreshold=RANSAC_PX)
    return None if m is None else np.asarray(m, dtype=np.float64)


def sharpness_of(grey: GreyImage) -> float:
    """Mean absolute Laplacian of a luma frame without a tenth of each side.

    Parameters
    ----------
    grey : array, shape (H, W), uint8
        Luma frame.

    Returns
    -------
    float
        ``mean |cv2.Laplacian(grey, CV_32F)|`` over rows ``H // 10 .. H - H // 10``
        and columns ``W // 10 .. W - W // 10``, grey levels.
    """
    h, w = grey.shape
    dy, dx = h // SHARPNESS_MARGIN, w // SHARPNESS_MARGIN
    lap = cv2.Laplacian(grey[dy: h - dy, dx: w - dx], cv2.CV_32F)
    return float(np.mean(np.abs(lap)))


def _low_share(series: list[float]) -> float:
    """:func:`frequency_energy_ratio` of a motion series; NaN when it has too few samples."""
    try:
        return frequency_energy_ratio(np.asarray(series, dtype=np.float64), LOW_FREQUENCIES)
    except ValueError:  # fewer than 2 (LOW_FREQUENCIES + 1) samples: no score
        return math.nan


def stability_of_greys(greys: Iterable[GreyImage]) -> VideoStability:
    """:class:`VideoStability` of a sequence of luma frames (streamed).

    Parameters
    ----------
    greys : iterable of arrays, shape (H, W), uint8
        Luma frames in order; only the previous frame is kept.

    Returns
    -------
    VideoStability
        See :func:`video_stability`.
    """
    prev: GreyImage | None = None
    trans: list[float] = []
    rot: list[float] = []
    sharp: list[float] = []
    frames = 0
    for k, grey in enumerate(greys):
        if prev is not None:
            m = frame_similarity(prev, grey)
            if m is None:
                trans.append(0.0)
                rot.append(0.0)
            else:
                trans.append(math.hypot(m[0, 2], m[1, 2]))
                rot.append(math.atan2(m[1, 0], m[0, 0]))
        if k % SHARPNESS_STEP == 0:
            sharp.append(sharpness_of(grey))
        prev = grey
        frames = k + 1
    return VideoStability(_low_share(trans), _low_share(rot), float(np.mean(sharp)) if sharp else math.nan,
                          frames)


def video_stability(path: Path) -> VideoStability:
    """Stability scores (translation, rotation) and sharpness of a video's pictures.

    The inter-frame similarity of each pair of consecutive luma frames
    (:func:`frame_similarity`; the identity where it fails) gives two series,
    the translation magnitude ``hypot(tx, ty)`` (px) and the rotation
    ``atan2(m10, m00)`` (rad); each score is the share of the series'
    non-DC spectral energy (``|FFT|^2`` of bins 1..N/2) in bins 1..5. A
    series that does not vary scores 1. With N motion samples the score is
    1 by construction for N < 12 (every non-zero frequency is among the 5
    lowest), so a video of fewer than 13 frames gets NaN. Sharpness is
    :func:`sharpness_of` averaged over frames 0, 5, 10, ...

    Parameters
    ----------
    path : Path
        Any video stabcli reads (:class:`~stabcli.io.videoreader.VideoReader`);
        decoded once, streamed (memory does not grow with its length but for
        two floats per frame).

    Returns
    -------
    VideoStability
        ``(ss_trans, ss_rot, sharpness, frames)``.

    Raises
    ------
    VideoError
        ``path`` is not a readable video.
    """
    with VideoReader(path) as reader:
        return stability_of_greys(frame.planes[0] for frame in reader.frames())
