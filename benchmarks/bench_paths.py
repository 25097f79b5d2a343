"""How well stabcli measures the camera path on the public benchmark flights (``../shared/bench``).

``rmse_center`` (``bench_flights.py``) scores the output, where a wrong motion estimate and a
wrong intention look alike. This script checks the motion estimation alone: it runs the
analysis pass of ``stabilize`` (:func:`stabcli.analysis.measure.measure_motion`, the same estimator and
accumulation) on each flight and compares the measured camera pose of every frame with the
truth's (``truth.csv`` through ``score.py``'s ``frame_to_texture``): where the centre of frame
``k`` lands in frame 0, measured against true, and the same for the angle. It prints per flight

* the RMS and worst centre error of the accumulated path (px of frame 0) and its final angle error;
* the RMS error of the frame-to-frame steps (px) and how many steps are off by more than 1 px,
  with the first of those frames: an estimator failure (a moving object taking over the
  tracks, a fast turn) shows there as a handful of frames, where ``rmse_center`` only averages it;
* the analysis speed (frames per second of the pass, decode included).

Nothing is encoded, so a run over the 11 flights takes about a minute. These flights come
from another generator: use them to check that a change generalises, never to tune on.

    python benchmarks/bench_paths.py [--flights v3/mov,v5/mov] [--json OUT.jsonl]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from bench_flights import BENCH, flights, load_score

from stabcli.analysis.measure import measure_motion
from stabcli.geometry import Similarity, image_centre, similarity_matrix


def path_errors(flight: Path, score: Any) -> dict[str, Any]:
    """Measured against true camera path of one flight (see the module docstring)."""
    meta, _, truth = score.load(flight)
    width, height = int(meta["W"]), int(meta["H"])
    m = measure_motion(flight / "flight.mp4")
    n = min(len(m.results), len(truth))
    to_texture = [np.vstack([score.frame_to_texture(width, height, (float(r["x"]), float(r["y"])),
                                                    float(r["scale"]), float(r["theta"])), [0.0, 0.0, 1.0]])
                  for r in truth[:n]]
    centre_px = np.array([width / 2, height / 2, 1.0])
    about = image_centre(width, height)
    err, angle = [], []
    for k in range(n):
        measured = similarity_matrix(Similarity.from_array(m.track.poses[k]), about)  # frame k -> frame 0
        true = np.linalg.solve(to_texture[0], to_texture[k])
        err.append((measured @ centre_px)[:2] - (true @ centre_px)[:2])
        angle.append(m.track.poses[k][0] - math.atan2(true[1, 0], true[0, 0]))
    e = np.array(err)
    steps = np.diff(e, axis=0)
    step_norm = np.hypot(steps[:, 0], steps[:, 1])
    off = np.flatnonzero(step_norm > 1.0) + 1
    return {
        "flight": f"{flight.parent.name}/{flight.name}",
        "frames": n,
        "centre_rms_px": round(float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), 3),
        "centre_max_px": round(float(np.max(np.hypot(e[:, 0], e[:, 1]))), 3),
        "final_angle_deg": round(math.degrees(angle[-1]), 3),
        "step_rms_px": round(float(np.sqrt(np.mean(step_norm**2))), 3),
        "steps_over_1px": len(off),
        "first_bad_frames": [int(k) for k in off[:8]],
        "analysis_fps": round(len(m.results) / m.seconds, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench", type=Path, default=BENCH, help="the benchmark folder (default: ../shared/bench)")
    ap.add_argument("--flights", default=None, help="comma-separated flights (vN/name); default: all but train")
    ap.add_argument("--json", type=Path, default=None, help="also write one JSON line per flight here")
    args = ap.parse_args()
    if not (args.bench / "score.py").is_file():
        print(f"{args.bench}: no benchmark flights (score.py missing): nothing to measure", file=sys.stderr)
        return 0
    score = load_score(args.bench)
    if args.flights:
        chosen = [args.bench / f for f in args.flights.split(",")]
    else:
        chosen = flights(args.bench)
    rows = [path_errors(f, score) for f in chosen]
    print("| flight | centre rms / max (px) | final angle (deg) | step rms (px) | steps > 1 px (first) | analysis fps |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        first = ", ".join(map(str, r["first_bad_frames"]))
        print(f"| {r['flight']} | {r['centre_rms_px']} / {r['centre_max_px']} | {r['final_angle_deg']} | "
              f"{r['step_rms_px']} | {r['steps_over_1px']}{f' ({first})' if first else ''} | {r['analysis_fps']} |")
    if args.json is not None:
        with args.json.open("w") as out:
            for r in rows:
                out.write(json.dumps(r) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
