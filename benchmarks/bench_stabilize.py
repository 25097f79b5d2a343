"""Speed and memory of `stabcli stabilize`, as ratios against a reference run.

On a 1280x720, 30 fps, 10 s synthetic flight (``stabcli synth``), measures in
one script:

* analysis alone (estimation + filter, frames already decoded): frames/s;
* the whole ``stabilize`` job (library call, in this process) with and
  without the side-by-side video: frames/s; and the CLI in a child process
  (adds the interpreter's start-up);
* a plain PyAV decode + encode of the same video with the same encoder
  settings (libx264, crf 18, preset medium, yuv420p) -- the reference;
* the ratio of ``stabilize`` wall time to the reference (target <= 1.3
  without side-by-side);
* peak memory (max RSS of a child process) of ``stabilize`` on 10 s and on
  60 s of the same kind of flight (target: does not grow with length).

Runs are interleaved and repeated (``--repeat``), the fastest of each kept.
Usage: ``python benchmarks/bench_stabilize.py [--workdir DIR] [--repeat N]``.
Prints a table and writes ``bench_stabilize.json`` in the work dir.
"""

from __future__ import annotations

import argparse
import json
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


def run_stabilize(flight: Path, out: Path, side_by_side: bool) -> float:
    """The library's whole stabilize job in this process (same as the CLI minus
    interpreter start-up); wall seconds."""
    from stabcli.config import EncoderConfig
    from stabcli.io.logs.csvlog import read_controls_csv
    from stabcli.jobs import StabilizeJob, stabilize_file
    from stabcli.intention.vehicle import default_model

    t = time.perf_counter()
    job = StabilizeJob(flight / "flight.mp4", out, encoder=EncoderConfig(side_by_side=side_by_side),
                       controls=read_controls_csv(flight / "controls.csv"), model=default_model())
    stabilize_file(job)
    return time.perf_counter() - t


def run_cli(flight: Path, out: Path) -> float:
    """The CLI in a child process (includes interpreter start-up); wall seconds."""
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "stabcli", "stabilize", str(flight / "flight.mp4"), "--controls",
                    str(flight / "controls.csv"), "-o", str(out), "-q", "--no-side-by-side"], check=True)
    return time.perf_counter() - t


_HWM_WRAPPER = """
import atexit, os, sys
def _report():
    with open('/proc/self/status') as fh:
        hwm = [l for l in fh if l.startswith('VmHWM:')][0].split()[1]
    with open(os.environ['STABCLI_HWM_FILE'], 'w') as out:
        out.write(hwm)
atexit.register(_report)
from stabcli.cli import main
sys.argv = ['stabcli'] + sys.argv[1:]
main()
"""


def peak_rss_child(cmd: list[str]) -> int:
    """Peak resident memory (KiB) of a stabcli child process.

    Read from the child's own ``VmHWM`` at exit: ``ru_maxrss`` of a child
    would include the pages it shared with this (large) process at fork.
    """
    import os

    with tempfile.NamedTemporaryFile("r", suffix=".hwm") as fh:
        env = dict(os.environ, STABCLI_HWM_FILE=fh.name)
        subprocess.run([sys.executable, "-c", _HWM_WRAPPER, *cmd], check=True, env=env)
        return int(open(fh.name).read())


def analysis_fps(flight: Path) -> float:
    from stabcli.config import StabilizerConfig
    from stabcli.io.logs.csvlog import read_controls_csv
    from stabcli.stabilizer import CausalStabilizer
    from stabcli.intention.vehicle import default_model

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
    return len(frames) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=3, help="repeat timed runs, keep the fastest")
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
    # Interleaved repeats (the machine is shared and noisy); the fastest of each is kept.
    refs, no_sbs_runs, sbs_runs, cli_runs = [], [], [], []
    for _ in range(args.repeat):
        refs.append(reference_transcode(short / "flight.mp4", work / "reference.mp4"))
        no_sbs_runs.append(run_stabilize(short, work / "out_nosbs", side_by_side=False))
        sbs_runs.append(run_stabilize(short, work / "out_sbs", side_by_side=True))
        cli_runs.append(run_cli(short, work / "out_cli"))
    ref, no_sbs, with_sbs, cli_wall = min(refs), min(no_sbs_runs), min(sbs_runs), min(cli_runs)
    a_fps = analysis_fps(short)
    cmd = ["stabilize", "--controls", "CTRL", "-o", "OUT", "-q", "--no-side-by-side", "VIDEO"]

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
        "cli_no_side_by_side_s": round(cli_wall, 3),
        "ratio_no_side_by_side": round(no_sbs / ref, 3),
        "ratio_cli_no_side_by_side": round(cli_wall / ref, 3),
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
