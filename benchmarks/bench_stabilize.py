"""Speed and memory of `stabcli stabilize`, as ratios against a reference run.

On a 1280x720, 30 fps, 10 s synthetic flight (``stabcli synth``), measures in
one script:

* analysis alone (estimation + filter, frames already decoded): frames/s;
* the whole ``stabilize`` with and without the side-by-side video: frames/s;
* a plain PyAV decode + encode of the same video with the same encoder
  settings (libx264, crf 18, preset medium, yuv420p) -- the reference;
* the ratio of ``stabilize`` wall time to the reference (target <= 1.3
  without side-by-side);
* peak memory (max RSS of a child process) of ``stabilize`` on 10 s and on
  60 s of the same kind of flight (target: does not grow with length).

Usage: ``python benchmarks/bench_stabilize.py [--workdir DIR] [--repeat N]``.
Prints a table and writes ``bench_stabilize.json`` in the work dir.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av


def reference_transcode(src: Path, dst: Path, crf: int = 18, preset: str = "medium") -> float:
    """Plain decode + encode with the encoder settings stabilize uses; seconds."""
    t = time.perf_counter()
    with av.open(str(src)) as inp, av.open(str(dst), "w", format="mp4") as out:
        s = inp.streams.video[0]
        s.thread_type = "AUTO"
        o = out.add_stream("libx264", rate=s.average_rate, options={"crf": str(crf), "preset": preset})
        o.width, o.height, o.pix_fmt = s.codec_context.width, s.codec_context.height, "yuv420p"
        o.time_base = s.time_base
        for f in inp.decode(s):
            if f.format.name != "yuv420p":
                f = f.reformat(format="yuv420p")
            for p in o.encode(f):
                out.mux(p)
        for p in o.encode(None):
            out.mux(p)
    return time.perf_counter() - t


def run_stabilize(flight: Path, out: Path, extra: list[str]) -> tuple[float, int, dict]:
    """Run the CLI in a child process; (wall s, peak RSS KiB, summary)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t = time.perf_counter()
    cmd = [sys.executable, "-m", "stabcli", "stabilize", str(flight / "flight.mp4"), "--controls",
           str(flight / "controls.csv"), "-o", str(out), "-q", *extra]
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    summary = json.loads((out / "flight.summary.json").read_text())
    return wall, max(peak, before), summary


def peak_rss_child(cmd: list[str]) -> int:
    """Max RSS (KiB) of one child process, measured with /usr/bin/time-free wait4."""
    import os

    proc = subprocess.Popen(cmd)
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}")
    return int(usage.ru_maxrss)


def analysis_fps(flight: Path) -> float:
    import numpy as np

    from stabcli.config import StabilizerConfig
    from stabcli.controls import read_controls_csv
    from stabcli.pipeline import CausalStabilizer
    from stabcli.vehicle import default_model

    frames = []
    with av.open(str(flight / "flight.mp4")) as c:
        s = c.streams.video[0]
        for f in c.decode(s):
            frames.append((f.to_ndarray(format="gray"), int(round(f.pts * s.time_base * 1e6))))
    series = read_controls_csv(flight / "controls.csv")
    h, w = frames[0][0].shape
    st = CausalStabilizer(StabilizerConfig(), w, h, 1 / 30, default_model())
    t = time.perf_counter()
    for g, ts in frames:
        st.step(g, ts, series.at(ts).command.as_array())
    del np
    return len(frames) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=2, help="repeat timed runs, keep the fastest")
    ap.add_argument("--long-seconds", type=float, default=60.0)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_stabilize_"))
    work.mkdir(parents=True, exist_ok=True)
    short, long_ = work / "flight10", work / "flight60"
    py = sys.executable
    for d, secs in ((short, 10.0), (long_, args.long_seconds)):
        if not (d / "flight.mp4").exists():
            subprocess.run([py, "-m", "stabcli", "synth", str(d), "--seconds", str(secs), "--width", "1280",
                            "--height", "720", "--fps", "30", "--seed", "11"], check=True)
    n = 300
    ref = min(reference_transcode(short / "flight.mp4", work / "reference.mp4") for _ in range(args.repeat))
    no_sbs = min(run_stabilize(short, work / "out_nosbs", ["--no-side-by-side"])[0] for _ in range(args.repeat))
    with_sbs = min(run_stabilize(short, work / "out_sbs", [])[0] for _ in range(args.repeat))
    a_fps = analysis_fps(short)
    cmd = [py, "-m", "stabcli", "stabilize", "--controls", "CTRL", "-o", "OUT", "-q", "--no-side-by-side", "VIDEO"]

    def mem(d: Path) -> int:
        c = [x.replace("CTRL", str(d / "controls.csv")).replace("OUT", str(work / f"mem_{d.name}"))
             .replace("VIDEO", str(d / "flight.mp4")) for x in cmd]
        return peak_rss_child(c)

    m10, m60 = mem(short), mem(long_)
    res = {
        "video": "synthetic 1280x720, 30 fps, 10 s (300 frames), libx264 crf 18 preset medium",
        "reference_decode_encode_s": round(ref, 3),
        "reference_fps": round(n / ref, 2),
        "analysis_only_fps": round(a_fps, 2),
        "stabilize_no_side_by_side_s": round(no_sbs, 3),
        "stabilize_no_side_by_side_fps": round(n / no_sbs, 2),
        "stabilize_with_side_by_side_s": round(with_sbs, 3),
        "stabilize_with_side_by_side_fps": round(n / with_sbs, 2),
        "ratio_no_side_by_side": round(no_sbs / ref, 3),
        "ratio_with_side_by_side": round(with_sbs / ref, 3),
        "peak_rss_10s_mib": round(m10 / 1024, 1),
        f"peak_rss_{int(args.long_seconds)}s_mib": round(m60 / 1024, 1),
        "peak_rss_growth": round(m60 / m10, 3),
    }
    for k, v in res.items():
        print(f"{k:36s} {v}")
    (work / "bench_stabilize.json").write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
