"""The measures of ``bench_videos.py``: Liu's stability score and sharpness (as the issues quote them), ITF, zoom.

* :func:`load_score_tool` imports ``../shared/tools/stability_score.py`` (the figures the issues quote come
  from it) and falls back to :data:`LOCAL_COPY`, a verbatim copy of that tool's measure, when the file is
  absent. ``bench_videos.py`` records which one ran (and the tool's sha256) in its JSON.
* :func:`itf_and_samples` is one pass over a video: ITF (eq. 8-9) of the luma with 10 % cut from each side,
  the frame count, and every 5th grey frame for :func:`zoom`.
* :func:`zoom` registers output frames to their input frames (ORB + RANSAC similarity), median scale.
"""

from __future__ import annotations

import hashlib
import importlib.util
import math
import types
from collections.abc import Sequence
from pathlib import Path

import av
import cv2
import numpy as np

# --- a verbatim copy of ../shared/tools/stability_score.py (grey_frames, similarity, low_share, measure) -------
# Keep it identical to the tool: it only runs where the tool is absent, and its figures must be the same.


def grey_frames(path):
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for f in c.decode(s):
            yield f.to_ndarray(format="gray")


def similarity(a, b):
    pts = cv2.goodFeaturesToTrack(a, 400, 0.01, 8)
    if pts is None or len(pts) < 8:
        return None
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None)
    ok = st.ravel() == 1
    if ok.sum() < 8:
        return None
    m, _ = cv2.estimateAffinePartial2D(pts[ok], nxt[ok], method=cv2.RANSAC, ransacReprojThreshold=2.0)
    return m


def low_share(x):
    e = np.abs(np.fft.fft(np.asarray(x, float))) ** 2
    e = e[1:len(e) // 2 + 1]
    return float(np.sum(e[:5]) / max(np.sum(e), 1e-20))


def measure(path):
    prev, tr, rot, sharp = None, [], [], []
    for k, g in enumerate(grey_frames(path)):
        if prev is not None:
            m = similarity(prev, g)
            if m is None:
                m = np.array([[1.0, 0, 0], [0, 1.0, 0]])
            tr.append(math.hypot(m[0, 2], m[1, 2]))
            rot.append(math.atan2(m[1, 0], m[0, 0]))
        if k % 5 == 0:
            h, w = g.shape
            sharp.append(float(np.abs(cv2.Laplacian(g[h // 10:h - h // 10, w // 10:w - w // 10], cv2.CV_32F)).mean()))
        prev = g
    return {"video": str(path), "ss_trans": round(low_share(tr), 4), "ss_rot": round(low_share(rot), 4),
            "sharpness": round(float(np.mean(sharp)), 2)}

# --- end of the copy ------------------------------------------------------------------------------------------


#: The fallback of :func:`load_score_tool`: the copy above, with the tool's interface (``measure(path)``).
LOCAL_COPY = types.SimpleNamespace(measure=measure)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_score_tool(path: Path) -> tuple[types.ModuleType | types.SimpleNamespace, dict[str, str]]:
    """The shared stability-score tool at ``path`` (imported with importlib), else :data:`LOCAL_COPY`.

    Returns the module (its ``measure(path)`` gives ``ss_trans``, ``ss_rot``, ``sharpness``) and a record
    of which one it is, for the JSON.
    """
    if path.is_file():
        spec = importlib.util.spec_from_file_location("stability_score", path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module, {"source": "shared tool", "path": str(path), "sha256": sha256(path)}
    return LOCAL_COPY, {"source": "local copy (benchmarks/_video_measures.py)", "path": str(path),
                        "sha256": sha256(Path(__file__))}


def itf_and_samples(path: Path, crop: float = 0.1, step: int = 5) -> tuple[float, int, list[np.ndarray]]:
    """ITF in dB (mean PSNR of consecutive frames, eq. 8-9, ``crop`` cut from each side), the frame count
    and every ``step``-th grey frame (from frame 0), in one pass, decoded as the score tool decodes."""
    vals, samples = [], []
    prev = None
    n = 0
    for k, g in enumerate(grey_frames(path)):
        n = k + 1
        if k % step == 0:
            samples.append(g)
        h, w = g.shape
        dy, dx = int(h * crop), int(w * crop)
        cur = g[dy:h - dy, dx:w - dx].astype(np.float64)
        if prev is not None:
            mse = float(np.mean((cur - prev) ** 2))
            vals.append(10 * math.log10(255.0**2 / max(mse, 1e-10)))
        prev = cur
    return (float(np.mean(vals)) if vals else math.nan), n, samples


def zoom(inp: Sequence[np.ndarray], out: Sequence[np.ndarray]) -> float:
    """Median scale of output frames against their input frames (ORB + RANSAC similarity).

    ``inp`` and ``out`` are the same frames of the two videos (every 5th, :func:`itf_and_samples`).
    NaN when no pair registers (fewer than 20 matches or inliers in every pair).
    """
    orb = cv2.ORB_create(2000)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    scales = []
    for a, b in zip(inp, out):
        if a.shape != b.shape:
            b = cv2.resize(b, (a.shape[1], a.shape[0]))
        ka, da = orb.detectAndCompute(a, None)
        kb, db = orb.detectAndCompute(b, None)
        if da is None or db is None:
            continue
        m = bf.match(da, db)
        if len(m) < 20:
            continue
        pa = np.float32([ka[i.queryIdx].pt for i in m])
        pb = np.float32([kb[i.trainIdx].pt for i in m])
        mat, inl = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=2.0)
        if mat is None or inl.sum() < 20:
            continue
        scales.append(math.hypot(mat[0, 0], mat[1, 0]))
    return float(np.median(scales)) if scales else math.nan
