"""Small test videos written with PyAV (textured, with known pts, optional audio)."""

from __future__ import annotations

from fractions import Fraction
from importlib import resources
from pathlib import Path

import av
import cv2
import numpy as np


def scene(width: int, height: int) -> np.ndarray:
    data = resources.files("stabcli").joinpath("data/scene.jpg").read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return cv2.resize(img, (int(width * 1.3), int(height * 1.3)), interpolation=cv2.INTER_AREA)


def make_video(
    path: Path,
    n: int = 20,
    width: int = 160,
    height: int = 96,
    pts: list[int] | None = None,
    time_base: Fraction = Fraction(1, 1000),
    audio: bool = False,
    codec: str = "libx264",
    pix_fmt: str = "yuv420p",
    seed: int = 0,
) -> list[int]:
    """Write a shaky clip; returns the pts written (``time_base`` units)."""
    rng = np.random.default_rng(seed)
    big = scene(width, height)
    if pts is None:
        pts = [int(round(k / 25 / time_base)) for k in range(n)]
    with av.open(str(path), "w") as out:
        vs = out.add_stream(codec, rate=25)
        vs.width, vs.height, vs.pix_fmt = width, height, pix_fmt
        vs.time_base = time_base
        vs.codec_context.time_base = time_base
        if codec == "libx264":
            vs.options = {"crf": "20", "preset": "ultrafast"}
        as_ = None
        if audio:
            as_ = out.add_stream("aac", rate=16000)
            as_.layout = "mono"
        for k, p in enumerate(pts):
            dx, dy = 0.1 * width + rng.normal(0, 2), 0.1 * height + rng.normal(0, 2)
            m = np.array([[1.0, 0, dx], [0, 1.0, dy]])
            img = cv2.warpAffine(big, m, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            frame = av.VideoFrame.from_ndarray(img, format="bgr24")
            frame.pts = p
            frame.time_base = time_base
            for packet in vs.encode(frame):
                out.mux(packet)
        for packet in vs.encode(None):
            out.mux(packet)
        if as_ is not None:
            duration_s = float(pts[-1] * time_base) + 0.1
            samples = np.sin(2 * np.pi * 440 * np.arange(int(16000 * duration_s)) / 16000).astype(np.float32)
            chunk = 1024
            for i in range(0, len(samples) - chunk, chunk):
                af = av.AudioFrame.from_ndarray(samples[None, i:i + chunk], format="fltp", layout="mono")
                af.sample_rate = 16000
                af.pts = i
                af.time_base = Fraction(1, 16000)
                for packet in as_.encode(af):
                    out.mux(packet)
            for packet in as_.encode(None):
                out.mux(packet)
    return pts
