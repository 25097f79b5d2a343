"""Speed and memory of `stabcli stabilize`, as ratios against a plain transcode, whole processes.

Every figure is the wall time of a whole process (interpreter start-up
included), divided by the wall time of a plain transcode of the same video
with the same encoder settings, run in the same loop:

* reference: ``ffmpeg -i IN -an -c:v libx264 -crf 18 -preset medium OUT``
  when the ffmpeg binary is on PATH, else the same transcode with PyAV in a
  child process (the table says which);
* ``stabcli stabilize --no-side-by-side`` and ``stabcli stabilize`` (the
  defaults: the fitted crop, which reads the video twice, ``--model auto``,
  which identifies the vehicle on the flight, and the side-by-side video),
  plus ``--crop fixed --no-side-by-side`` (one pass) and ``--model default
  --no-side-by-side`` (the shipped model: no identification);
* on a 1280x720, 30 fps synthetic flight (``stabcli synth``) of 10 s and of
  ``--long-seconds`` (60 s by default).

Runs alternate (reference, then each configuration, then again) and the median
of ``--repeat`` runs is kept: the machine is shared and noisy. Also measured:

* start-up: from spawning ``stabcli stabilize`` to its first decoded frame;
* analysis alone (estimation + filter on frames already decoded, in this
  process): frames/s;
* throughput of ``--jobs 1`` against ``--jobs 2`` on 4 inputs (10 s each);
* peak memory (the child's own ``VmHWM``) at 720p for 10 s and for the long
  flight, and at 3840x2160 (``--uhd-seconds``).

With ``--gyro`` only the cost of ``--gyro`` is measured (issue 28): a 720p flight
(``--gyro-seconds``, 10 by default) with a 2 kHz flight-controller gyro (``synth --fc-log
blackbox --fc-gyro-rate 2000``), stabilized with ``--no-side-by-side``, alternating, the median
of ``--repeat`` runs each: with ``controls.csv``, without and with ``--gyro fc_log.csv`` (the
file read and synced over the whole log), and with the log itself as ``--controls``
(``--controls-offset auto``, synced by its gyro), without and with ``--gyro auto`` (the FPV case).

With ``--resolutions 720p30,1080p60,2160p30`` only issue 31's ratios are measured, at each of those
sizes and rates (10, 5 and 3 s flights unless ``NAME=SECONDS``; identification needs 8 s), against
the ffmpeg CLI's transcode and the same transcode through PyAV (stabcli's own libx264 build): one pass (``--crop fixed --model
default --no-side-by-side``: no analysis pass, no identification), the defaults without and with the
side-by-side video, against their limits 1.15, 1.30 and 1.40; ``--model auto``'s identification
(``timings.model_auto_s``) over the transcode; and seconds per second of video.

Usage: ``python benchmarks/bench_stabilize.py [--workdir DIR] [--repeat N] [--gyro] [--resolutions ...]``.
Prints a table and writes ``bench_stabilize.json`` in the work dir.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable

_PYAV_TRANSCODE = """
import sys, av
src, dst = sys.argv[1], sys.argv[2]
with av.open(src) as inp, av.open(dst, "w", format="mp4") as out:
    s = inp.streams.video[0]
    s.thread_type = "AUTO"
    o = out.add_stream("libx264", rate=s.average_rate, options={"crf": "18", "preset": "medium"})
    o.width, o.height, o.pix_fmt = s.codec_context.width, s.codec_context.height, "yuv420p"
    o.time_base = s.time_base
    for f in inp.decode(s):
        # A decoded frame keeps its coded picture type, and libx264 honours it: without this
        # reset the encoder copies the source's frame types (about 10 % less CPU and a 16 %
        # smaller file here than the ffmpeg CLI, which clears them, and than stabcli's fresh frames).
        f.pict_type = 0
        for p in o.encode(f if f.format.name == "yuv420p" else f.reformat(format="yuv420p")):
            out.mux(p)
    for p in o.encode(None):
        out.mux(p)
"""

#: Runs the CLI and reports, at exit, the peak resident memory (VmHWM, KiB)
#: and the wall-clock time of the first decoded frame.
_WRAPPER = """
import atexit, os, sys, time
import stabcli.io.videoreader as video
_first = []
_items = video.VideoReader.items
def items(self, *a, **k):
    for item in _items(self, *a, **k):
        if not _first and isinstance(item, video.DecodedFrame):
            _first.append(time.time())
        yield item
video.VideoReader.items = items
def _report():
    with open('/proc/self/status') as fh:
        hwm = [l for l in fh if l.startswith('VmHWM:')][0].split()[1]
    with open(os.environ['STABCLI_BENCH_REPORT'], 'w') as out:
        out.write(f"{hwm} {_first[0] if _first else 'nan'}")
atexit.register(_report)
from stabcli.cli import main
sys.argv = ['stabcli'] + sys.argv[1:]
main()
"""


def timed(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def reference_cmd(src: Path, dst: Path) -> list[str]:
    if shutil.which("ffmpeg"):
        return ["ffmpeg", "-y", "-v", "error", "-i", str(src), "-an", "-c:v", "libx264", "-crf", "18",
                "-preset", "medium", str(dst)]
    return [PY, "-c", _PYAV_TRANSCODE, str(src), str(dst)]


def stabilize_args(flight: Path, out: Path, *extra: str) -> list[str]:
    return ["stabilize", str(flight / "flight.mp4"), "--controls", str(flight / "controls.csv"), "-o", str(out),
            "-q", *extra]


def stabilize_cmd(flight: Path, out: Path, *extra: str) -> list[str]:
    return [PY, "-m", "stabcli", *stabilize_args(flight, out, *extra)]


def wrapped(args: list[str]) -> tuple[float, int, float]:
    """(wall s, peak RSS KiB, seconds from spawn to the first decoded frame) of a stabcli child."""
    with tempfile.NamedTemporaryFile("r", suffix=".report") as fh:
        env = dict(os.environ, STABCLI_BENCH_REPORT=fh.name)
        t0 = time.time()
        subprocess.run([PY, "-c", _WRAPPER, *args], check=True, env=env, stdout=subprocess.DEVNULL)
        wall = time.time() - t0
        hwm, first = open(fh.name).read().split()
        return wall, int(hwm), float(first) - t0


def analysis_fps(flight: Path) -> float:
    import av

    from stabcli.config import StabilizerConfig
    from stabcli.io.logs.csvlog import read_controls_csv
    from stabcli.io.models import default_model
    from stabcli.stabilizer import CausalStabilizer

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


def synth(d: Path, seconds: float, width: int = 1280, height: int = 720, seed: int = 11, *extra: str,
          fps: float = 30.0) -> Path:
    if not (d / "flight.mp4").exists():
        subprocess.run([PY, "-m", "stabcli", "synth", str(d), "--seconds", str(seconds), "--width", str(width),
                        "--height", str(height), "--fps", str(fps), "--seed", str(seed), "-q", *extra], check=True)
    return d


def gyro_cost(work: Path, repeat: int, seconds: float = 10.0) -> dict[str, object]:
    """Wall time of a 720p run with and without ``--gyro`` (a 2 kHz flight-controller gyro)."""
    flight = synth(work / f"flight{int(seconds)}_gyro", seconds, 1280, 720, 11, "--fc-log", "blackbox",
                   "--fc-gyro-rate", "2000", "--fc-offset", "-5", "--fc-idle", "2")
    log = str(flight / "fc_log.csv")
    # controls.csv with the log as --gyro FILE (read and synced over the whole log), and the FPV case:
    # the blackbox log as --controls (synced by its gyro), with and without fusing that gyro.
    cases = {"without": ("--no-side-by-side",), "with_gyro_file": ("--no-side-by-side", "--gyro", log)}
    log_cases = {"log_without": ("--controls-offset", "auto", "--no-side-by-side"),
                 "log_with_gyro": ("--controls-offset", "auto", "--no-side-by-side", "--gyro", "auto")}
    runs: dict[str, list[float]] = {k: [] for k in (*cases, *log_cases)}
    for _ in range(repeat):
        for name, extra in cases.items():
            runs[name].append(timed(stabilize_cmd(flight, work / f"out_{name}", *extra)))
        for name, extra in log_cases.items():
            cmd = [PY, "-m", "stabcli", "stabilize", str(flight / "flight.mp4"), "--controls", log, "-o",
                   str(work / f"out_{name}"), "-q", *extra]
            runs[name].append(timed(cmd))
    med = {k: statistics.median(v) for k, v in runs.items()}
    used = {n: json.loads((work / f"out_{n}" / "flight.summary.json").read_text())["gyro"]["used"]
            for n in ("with_gyro_file", "log_with_gyro")}
    return {**{f"{k}_s": round(v, 3) for k, v in med.items()},
            "ratio_gyro_file": round(med["with_gyro_file"] / med["without"], 4),
            "ratio_log_gyro": round(med["log_with_gyro"] / med["log_without"], 4), "gyro_used": used,
            "seconds": seconds, "runs_s": {k: [round(x, 3) for x in v] for k, v in runs.items()}}


CONFIGS: dict[str, tuple[str, ...]] = {
    "no_side_by_side": ("--no-side-by-side",),
    "defaults": (),
    "crop_fixed_no_side_by_side": ("--crop", "fixed", "--no-side-by-side"),
    # the defaults identify the vehicle on the flight itself (--model auto); the shipped model skips that
    "no_side_by_side_model_default": ("--no-side-by-side", "--model", "default"),
}


def ratios(flight: Path, work: Path, repeat: int) -> dict[str, object]:
    runs: dict[str, list[float]] = {"reference": [], **{k: [] for k in CONFIGS}}
    for _ in range(repeat):
        runs["reference"].append(timed(reference_cmd(flight / "flight.mp4", work / "reference.mp4")))
        for name, extra in CONFIGS.items():
            runs[name].append(timed(stabilize_cmd(flight, work / f"out_{name}", *extra)))
    med = {k: statistics.median(v) for k, v in runs.items()}
    out: dict[str, object] = {"reference_s": round(med["reference"], 3)}
    for name in CONFIGS:
        out[f"{name}_s"] = round(med[name], 3)
        out[f"ratio_{name}"] = round(med[name] / med["reference"], 3)
    out["runs_s"] = {k: [round(x, 3) for x in v] for k, v in runs.items()}
    return out


#: ``--resolutions``: name -> (width, height, fps, default seconds).
RESOLUTIONS = {"720p30": (1280, 720, 30.0, 10.0), "1080p60": (1920, 1080, 60.0, 5.0), "2160p30": (3840, 2160, 30.0, 3.0)}
#: Issue 31's three configurations: one pass (a fixed crop, a model file: no identification, no
#: analysis pass), the defaults without and with the side-by-side video.
TARGETS: dict[str, tuple[str, ...]] = {
    "one_pass": ("--crop", "fixed", "--model", "default", "--no-side-by-side"),
    "defaults_no_side_by_side": ("--no-side-by-side",),
    "defaults": (),
}
LIMITS = {"one_pass": 1.15, "defaults_no_side_by_side": 1.30, "defaults": 1.40}


def resolution_ratios(work: Path, names: list[str], repeat: int, seconds: dict[str, float],
                      linear: bool = False) -> dict[str, object]:
    """Issue 31's ratios at each resolution: wall time over the transcode's, alternating, medians of
    ``repeat``; and ``--model auto``'s identification (``timings.model_auto_s``) over the transcode.
    ``linear``: also the one pass with ``--interpolation linear`` (the bilinear warp's saving)."""
    out: dict[str, object] = {}
    configs = dict(TARGETS)
    if linear:
        configs["one_pass_linear"] = (*TARGETS["one_pass"], "--interpolation", "linear")
    for name in names:
        w, h, fps, default_s = RESOLUTIONS[name]
        secs = seconds.get(name, default_s)
        flight = synth(work / f"flight_{name}_{secs:g}s", secs, w, h, 11, fps=fps)
        runs: dict[str, list[float]] = {"reference": [], "reference_pyav": [], **{k: [] for k in configs}}
        identify: list[float] = []
        analysis: list[float] = []
        for _ in range(repeat):
            runs["reference"].append(timed(reference_cmd(flight / "flight.mp4", work / f"reference_{name}.mp4")))
            # The same transcode through PyAV: the libx264 build stabcli itself encodes with.
            runs["reference_pyav"].append(timed([PY, "-c", _PYAV_TRANSCODE, str(flight / "flight.mp4"),
                                                 str(work / f"reference_pyav_{name}.mp4")]))
            for config, extra in configs.items():
                dst = work / f"out_{name}_{config}"
                runs[config].append(timed(stabilize_cmd(flight, dst, *extra)))
                timings = json.loads((dst / "flight.summary.json").read_text())["timings"]
                if "model_auto_s" in timings:
                    identify.append(float(timings["model_auto_s"]))
                    analysis.append(float(timings.get("analysis_pass_s", float("nan"))))
        med = {k: statistics.median(v) for k, v in runs.items()}
        ref = med["reference"]
        row: dict[str, object] = {"seconds": secs, "size": f"{w}x{h}", "fps": fps, "reference_s": round(ref, 3),
                                  "reference_pyav_s": round(med["reference_pyav"], 3)}
        for config in configs:
            row[f"{config}_s"] = round(med[config], 3)
            row[f"ratio_{config}"] = round(med[config] / ref, 3)
            row[f"ratio_pyav_{config}"] = round(med[config] / med["reference_pyav"], 3)
            row[f"met_{config}"] = med[config] / ref <= LIMITS[config.removesuffix("_linear")]
        if identify:
            row["model_auto_s"] = round(statistics.median(identify), 3)
            row["ratio_model_auto"] = round(statistics.median(identify) / ref, 3)
            row["analysis_pass_s"] = round(statistics.median(analysis), 3)
        row["seconds_per_video_second"] = {k: round(med[k] / secs, 2) for k in ("reference", "reference_pyav", *configs)}
        row["runs_s"] = {k: [round(x, 3) for x in v] for k, v in runs.items()}
        out[name] = row
        print(json.dumps({name: row}), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=3, help="alternating runs per configuration (median kept)")
    ap.add_argument("--long-seconds", type=float, default=60.0)
    ap.add_argument("--long-repeat", type=int, default=1)
    ap.add_argument("--uhd-seconds", type=float, default=3.0, help="length of the 3840x2160 flight (0: skip)")
    ap.add_argument("--skip-jobs", action="store_true", help="skip the --jobs 1/2 throughput runs")
    ap.add_argument("--gyro", action="store_true", help="measure only what --gyro adds to a 720p run")
    ap.add_argument("--gyro-seconds", type=float, default=10.0, help="length of --gyro's flight")
    ap.add_argument("--linear", action="store_true",
                    help="with --resolutions: also the one pass with --interpolation linear")
    ap.add_argument("--resolutions", default=None,
                    help="measure only issue 31's ratios at these resolutions (comma-separated: "
                         f"{', '.join(RESOLUTIONS)}; NAME=SECONDS for another length)")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_stabilize_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.resolutions:
        names, secs = [], {}
        for item in args.resolutions.split(","):
            name, _, length = item.partition("=")
            names.append(name)
            if length:
                secs[name] = float(length)
        res31 = {"cpus": os.cpu_count(), "reference": "ffmpeg CLI" if shutil.which("ffmpeg") else "PyAV transcode",
                 "limits": LIMITS, **resolution_ratios(work, names, args.repeat, secs, args.linear)}
        print(json.dumps(res31, indent=2))
        (work / "bench_stabilize_resolutions.json").write_text(json.dumps(res31, indent=2) + "\n")
        return
    if args.gyro:
        out = gyro_cost(work, args.repeat, args.gyro_seconds)
        print(json.dumps(out, indent=2))
        (work / "bench_stabilize_gyro.json").write_text(json.dumps(out, indent=2) + "\n")
        return
    short = synth(work / "flight10", 10.0)
    long_ = synth(work / f"flight{int(args.long_seconds)}", args.long_seconds)
    res: dict[str, object] = {
        "video": "synthetic 1280x720, 30 fps; libx264 crf 18 preset medium",
        "reference": "ffmpeg CLI" if shutil.which("ffmpeg") else "PyAV transcode (child process)",
        "cpus": os.cpu_count(),
    }
    res["10s"] = ratios(short, work, args.repeat)
    starts = [wrapped(stabilize_args(short, work / "out_start", "--no-side-by-side"))[2] for _ in range(3)]
    res["startup_to_first_frame_s"] = round(statistics.median(starts), 3)
    res["analysis_only_fps"] = round(analysis_fps(short), 1)
    if not args.skip_jobs:
        inputs = [synth(work / f"batch{k}", 10.0, seed=20 + k) for k in range(4)]
        videos = []
        for k, d in enumerate(inputs):
            link = work / "batch" / f"b{k}.mp4"
            link.parent.mkdir(exist_ok=True)
            if not link.exists():
                link.symlink_to(d / "flight.mp4")
            videos.append(str(link))
        thr = {}
        for j in (1, 2):
            t = timed([PY, "-m", "stabcli", "stabilize", *videos, "-o", str(work / f"out_jobs{j}"), "-q",
                       "--no-side-by-side", "--jobs", str(j)])
            thr[f"jobs{j}_s"] = round(t, 2)
            thr[f"jobs{j}_fps"] = round(4 * 300 / t, 1)
        res["batch_4_inputs"] = thr
    res[f"{int(args.long_seconds)}s"] = ratios(long_, work, args.long_repeat)
    mem = {}
    for name, d in (("10s", short), (f"{int(args.long_seconds)}s", long_)):
        mem[f"720p_{name}_mib"] = round(wrapped(stabilize_args(d, work / "out_mem"))[1] / 1024, 1)
    if args.uhd_seconds > 0:
        uhd = synth(work / "flight_uhd", args.uhd_seconds, 3840, 2160)
        mem["2160p_mib"] = round(wrapped(stabilize_args(uhd, work / "out_mem_uhd"))[1] / 1024, 1)
    res["peak_rss_defaults"] = mem
    print(json.dumps(res, indent=2))
    (work / "bench_stabilize.json").write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
