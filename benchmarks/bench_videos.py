"""stabcli against ffmpeg's vid.stab on the real videos of ``../shared/videos``: ITF and crop zoom.

Real videos have no truth, so the figures are what a user sees:

* ``itf_db``: ITF (eq. 8-9) of the luma with 10 % cut from each side, the same code for
  every column (so a crop zoom does not decide it through the black borders);
* ``zoom``: the median scale of the output against the input, measured by registering
  every 5th output frame to its input frame (ORB + RANSAC similarity), the same way for
  stabcli and vid.stab (vid.stab's ``optzoom`` picks its own);
* stabcli's own ``crop_factor`` from its summary, as a check of the measured zoom;
* ``sharpness``: the mean absolute Laplacian of the luma (same cut, every 5th frame). ITF
  rewards blur, so compare ITF figures at similar sharpness (:func:`sharpness`).

vid.stab runs as ``vidstabdetect=shakiness=8:accuracy=15`` then
``vidstabtransform=smoothing=10:zoom=0`` (its defaults otherwise, ``optzoom=1``), encoded
with libx264 crf 18, when an ``ffmpeg`` with vid.stab is on the PATH; the column is
skipped otherwise.

    python benchmarks/bench_videos.py --work /tmp/bench_videos [--args "--margin 0.03"]
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VIDEOS = ROOT.parent / "shared" / "videos"


def videos(folder: Path) -> list[Path]:
    """Every video file of the shared set, in a fixed order."""
    exts = {".mp4", ".avi", ".mov", ".mkv"}
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in exts and "telemetry" not in p.name)


def greys(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        return [f.to_ndarray(format="gray") for f in c.decode(s)]


def itf(frames: list[np.ndarray], crop: float = 0.1) -> float:
    """Mean PSNR of consecutive frames (eq. 8-9), ``crop`` cut from each side."""
    vals = []
    prev = None
    for g in frames:
        h, w = g.shape
        dy, dx = int(h * crop), int(w * crop)
        cur = g[dy:h - dy, dx:w - dx].astype(np.float64)
        if prev is not None:
            mse = float(np.mean((cur - prev) ** 2))
            vals.append(10 * math.log10(255.0**2 / max(mse, 1e-10)))
        prev = cur
    return float(np.mean(vals)) if vals else math.nan


def sharpness(frames: list[np.ndarray], crop: float = 0.1, step: int = 5) -> float:
    """Mean absolute Laplacian of every ``step``-th frame, ``crop`` cut from each side.

    ITF rewards blur (consecutive blurred frames differ less), so a comparison
    of ITF figures says which output is steadier only at similar sharpness:
    a bicubic warp, for one, gives a visibly sharper video and a lower ITF
    than a bilinear one of the same corrections.
    """
    vals = []
    for g in frames[::step]:
        h, w = g.shape
        dy, dx = int(h * crop), int(w * crop)
        vals.append(float(np.mean(np.abs(cv2.Laplacian(g[dy:h - dy, dx:w - dx], cv2.CV_64F)))))
    return float(np.mean(vals)) if vals else math.nan


def zoom(inp: list[np.ndarray], out: list[np.ndarray], step: int = 5) -> float:
    """Median scale of output frames against their input frames (ORB + RANSAC similarity)."""
    orb = cv2.ORB_create(2000)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    scales = []
    for k in range(0, min(len(inp), len(out)), step):
        a, b = inp[k], out[k]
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


def run_stabcli(video: Path, out: Path, extra: list[str]) -> tuple[Path, float]:
    out.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "stabcli", "stabilize", str(video), "-o", str(out), "-q",
                    "--no-side-by-side", *extra], check=True)
    summary = json.loads((out / f"{video.stem}.summary.json").read_text())
    return out / f"{video.stem}.stabilized.mp4", float(summary["crop_factor"])


def run_vidstab(video: Path, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    trf = out / f"{video.stem}.trf"
    dst = out / f"{video.stem}.vidstab.mp4"
    subprocess.run(["ffmpeg", "-y", "-v", "error", "-i", str(video), "-vf",
                    f"vidstabdetect=shakiness=8:accuracy=15:result={trf}", "-f", "null", "-"], check=True)
    subprocess.run(["ffmpeg", "-y", "-v", "error", "-i", str(video), "-vf",
                    f"vidstabtransform=input={trf}:smoothing=10:zoom=0", "-an", "-c:v", "libx264", "-crf", "18",
                    str(dst)], check=True)
    return dst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("bench_videos_work"))
    ap.add_argument("--args", default="", help="extra options for stabcli stabilize (one string)")
    ap.add_argument("--only", default=None, help="comma-separated video names (stems) to run")
    args = ap.parse_args()
    if not VIDEOS.is_dir():
        print(f"{VIDEOS} is missing: nothing to benchmark", file=sys.stderr)
        return 0
    have_vidstab = shutil.which("ffmpeg") is not None and "vidstabtransform" in subprocess.run(
        ["ffmpeg", "-hide_banner", "-filters"], capture_output=True, text=True, check=False).stdout
    if not have_vidstab:
        print("no ffmpeg with vid.stab on the PATH: the vid.stab columns are skipped", file=sys.stderr)
    extra = shlex.split(args.args)
    chosen = videos(VIDEOS)
    if args.only:
        wanted = set(args.only.split(","))
        chosen = [v for v in chosen if v.stem in wanted or v.name in wanted]
    rows = []
    args.work.mkdir(parents=True, exist_ok=True)
    with (args.work / "scores.jsonl").open("a") as log:
        for v in chosen:
            src = greys(v)
            row: dict[str, object] = {"video": v.name, "input_itf_db": round(itf(src), 2),
                                      "input_sharpness": round(sharpness(src), 2)}
            out, crop = run_stabcli(v, args.work / "stabcli" / v.stem, extra)
            frames = greys(out)
            row.update(stabcli_itf_db=round(itf(frames), 2), stabcli_zoom=round(zoom(src, frames), 3),
                       stabcli_crop_factor=round(crop, 3), stabcli_sharpness=round(sharpness(frames), 2))
            if have_vidstab:
                vs = greys(run_vidstab(v, args.work / "vidstab" / v.stem))
                row.update(vidstab_itf_db=round(itf(vs), 2), vidstab_zoom=round(zoom(src, vs), 3),
                           vidstab_sharpness=round(sharpness(vs), 2))
            log.write(json.dumps({"args": args.args, **row}) + "\n")
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    print(f"stabcli options: {args.args or '(defaults)'}\n")
    print("| video | input ITF / sharpness | stabcli ITF / zoom / sharpness | vid.stab ITF / zoom / sharpness |")
    print("|---|---|---|---|")
    for r in rows:
        vs = (f"{r['vidstab_itf_db']} / {r['vidstab_zoom']} / {r['vidstab_sharpness']}"
              if "vidstab_itf_db" in r else "-")
        print(f"| {r['video']} | {r['input_itf_db']} / {r['input_sharpness']} | {r['stabcli_itf_db']} / "
              f"{r['stabcli_zoom']} / {r['stabcli_sharpness']} | {vs} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
