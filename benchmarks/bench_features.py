"""Accuracy and speed of each feature / RANSAC / analysis-scale option.

Renders (or reuses) 1280x720, 30 fps, 10 s synthetic flights with
``stabcli synth`` -- one without and one with moving objects -- runs the
estimation of every option on the decoded frames and reports, against the
flight's truth:

* drift: the distance between the accumulated measured path and the true
  path at the end of the flight and at its worst (pixels of frame 0);
* the per-frame analysis time (ms) and failed frames.

This is how the default (``--features klt`` at full size) was chosen.
Usage: ``python benchmarks/bench_features.py [--workdir DIR] [--seconds S]``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np

from stabcli.config import EstimationConfig, StabilizerConfig
from stabcli.io.records import read_truth_csv
from stabcli.stabilizer import CausalStabilizer

OPTIONS = [
    ("klt", 1.0, "photometric"),
    ("klt", 0.5, "photometric"),
    ("klt", 1.0, "inliers"),
    ("orb", 0.5, "photometric"),
    ("orb", 1.0, "photometric"),
    ("sift", 0.5, "photometric"),
    ("sift", 0.5, "inliers"),
]


def load(flight: Path) -> list[tuple[np.ndarray, int]]:
    frames = []
    with av.open(str(flight / "flight.mp4")) as c:
        s = c.streams.video[0]
        for f in c.decode(s):
            frames.append((f.to_ndarray(format="gray"), int(round(f.pts * s.time_base * 1e6))))
    return frames


def measure(frames: list[tuple[np.ndarray, int]], true: np.ndarray, features: str, scale: float,
            ransac: str) -> dict[str, float]:
    h, w = frames[0][0].shape
    cfg = StabilizerConfig(estimation=EstimationConfig(features=features, analysis_scale=scale,  # type: ignore[arg-type]
                                                       ransac=ransac), use_controls=False)  # type: ignore[arg-type]
    st = CausalStabilizer(cfg, w, h, 1 / 30, None)
    acc, failed = [], 0
    t = time.perf_counter()
    for g, ts in frames:
        r = st.step(g, ts).result
        failed += int(r.status.failed)
        acc.append(r.accumulated.as_array())
    ms = (time.perf_counter() - t) / len(frames) * 1000
    e = np.array(acc) - true
    d = np.hypot(e[:, 2], e[:, 3])
    return {"final_drift_px": round(float(d[-1]), 2), "max_drift_px": round(float(d.max()), 2),
            "max_angle_err_deg": round(math.degrees(float(np.abs(e[:, 0]).max())), 3),
            "ms_per_frame": round(ms, 1), "failed": failed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_features_"))
    flights = {"static scene": (work / "plain", 0), "5 moving objects": (work / "objects", 5)}
    results = []
    for label, (d, objects) in flights.items():
        if not (d / "flight.mp4").exists():
            subprocess.run([sys.executable, "-m", "stabcli", "synth", str(d), "--seconds", str(args.seconds),
                            "--width", "1280", "--height", "720", "--seed", "8", "--moving-objects", str(objects)],
                           check=True)
        frames = load(d)
        true, _ = read_truth_csv(d / "truth.csv")
        for features, scale, ransac in OPTIONS:
            r = measure(frames, true, features, scale, ransac)
            r |= {"flight": label, "features": features, "analysis_scale": scale, "ransac": ransac}
            results.append(r)
            print(f"{label:17s} {features:4s} x{scale:<4} {ransac:11s} final {r['final_drift_px']:7.2f} px  "
                  f"max {r['max_drift_px']:7.2f} px  angle {r['max_angle_err_deg']:.3f} deg  "
                  f"{r['ms_per_frame']:6.1f} ms/frame  failed {r['failed']}", flush=True)
    (work / "bench_features.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
