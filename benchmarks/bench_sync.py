"""Log-to-video sync on random synthetic pairs: the flight controller's log on its own clock.

Issue 27's figures. Each pair is one ``stabcli synth --fc-log`` flight of a random length (20-300 s
by default), with its log written on the flight controller's clock: a random offset in +-60 s
(the log starting before or after the video; one started after it still covers half of it), ground idle before take-off, a hover throttle, a
clock drift in +-50 ms per minute and a camera uptilt. Each pair is synced twice, from what
``stabilize`` measures of the video (its analysis pass):

* **gyro**: :func:`stabcli.intention.gyro.sync_by_gyro` on the log's ``gyroADC``;
* **commands**: :func:`stabcli.intention.sync.estimate_offset`, the command-model correlation, with
  the vehicle's shipped model (what a log without gyro has), on the commands stabcli's reader
  reads from the log.

With ``--rmse N`` the first N pairs per vehicle are also stabilized with ``--model auto`` twice:
from the flight-controller log with ``--controls-offset auto`` (synced by its gyro) and from the
flight's own ``controls.csv`` (the log on the video's clock), and both are scored by
:func:`stabcli.evaluate.path_error.intended_path_error` against ``truth.csv`` (issue 27: within
5 %).

The truth is the flight's ``synth.json`` (``fc_log.offset_s``, ``fc_log.drift_ms_per_min``). The
command sync finds one offset, which holds at the video's centre under a drift: it is scored
there. A sync that refuses (too weak) is counted as refused; one that accepts a wrong offset
(beyond one frame) is a false sync. Prints a Markdown table per pair and the counts the issue
states its targets in; writes every pair as JSON lines to ``WORK/sync.jsonl``. Flights are cached
in the work folder (delete it to redraw).

    python benchmarks/bench_sync.py --pairs 40 --work /tmp/bench_sync
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stabcli.analysis.measure import measure_motion  # noqa: E402
from stabcli.config import StabilizerConfig  # noqa: E402
from stabcli.errors import ControlLogError  # noqa: E402
from stabcli.evaluate.path_error import intended_path_error  # noqa: E402
from stabcli.intention.gyro import frame_steps, sync_by_gyro  # noqa: E402
from stabcli.intention.sync import estimate_offset  # noqa: E402
from stabcli.io.logs.reader import read_controls  # noqa: E402
from stabcli.io.models import builtin_model  # noqa: E402
from stabcli.io.records import read_params_poses, read_truth_csv  # noqa: E402
from stabcli.synth.config import SynthConfig  # noqa: E402
from stabcli.synth.fclog import FcLogConfig  # noqa: E402
from stabcli.synth.flight import synthesize  # noqa: E402


def draw(vehicle: str, i: int, lo_s: float, hi_s: float, seed: int) -> tuple[SynthConfig, FcLogConfig]:
    """The i-th random pair of a vehicle: flight length, offset, idle, hover, drift, uptilt."""
    rng = np.random.default_rng([seed, i, 0 if vehicle == "default" else 1])
    seconds = float(np.exp(rng.uniform(math.log(lo_s), math.log(hi_s))))
    # A positive offset is a log started after the video: it must still cover half of it, as any
    # sync needs (and as the synth allows: the log runs to 1 s past the last frame).
    offset = float(rng.uniform(-60.0, min(60.0, seconds / 2.0 - 1.0)))
    idle = float(rng.uniform(0.0, min(15.0, -offset))) if offset < 0 else 0.0
    fc = FcLogConfig(offset_s=round(offset, 3), idle_s=round(idle, 2),
                     hover_throttle=float(round(rng.uniform(1250, 1500))),
                     drift_ms_per_min=round(float(rng.uniform(-50.0, 50.0)), 2),
                     gyro_rate_hz=float(rng.choice([1000.0, 2000.0])),
                     uptilt_deg=round(float(rng.uniform(0.0, 40.0)), 1) if vehicle == "fpv" else 0.0)
    cfg = SynthConfig(seconds=round(seconds, 2), fps=30.0, width=320, height=180, seed=int(rng.integers(1 << 30)),
                      shake="random")
    return cfg, fc


def gyro_columns(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``time (us)`` (from the first sample, s) and ``gyroADC[0..2]`` (rad/s) of a blackbox_decode CSV."""
    with path.open() as f:
        rows = csv.reader(f, skipinitialspace=True)
        head = next(rows)
        it, ig = head.index("time (us)"), [head.index(f"gyroADC[{k}]") for k in range(3)]
        data = np.array([[float(r[it])] + [float(r[k]) for k in ig] for r in rows])
    return (data[:, 0] - data[0, 0]) / 1e6, np.radians(data[:, 1:])


def path_error(folder: Path, name: str, *options: str) -> float:
    """``stabilize --model auto`` with ``options`` (the log and its offset), scored against the truth."""
    out = folder / "runs" / name
    subprocess.run([sys.executable, "-m", "stabcli", "stabilize", str(folder / "flight.mp4"), "-o", str(out), "-q",
                    "--no-side-by-side", "--model", "auto", *options], check=True, capture_output=True)
    true, intended = read_truth_csv(folder / "truth.csv")
    cfg = json.loads((folder / "synth.json").read_text())["config"]
    return intended_path_error(true, intended, read_params_poses(out / "flight.params.csv"), int(cfg["width"]),
                               int(cfg["height"]))


def one(vehicle: str, i: int, args: argparse.Namespace) -> dict[str, object]:
    cfg, fc = draw(vehicle, i, args.min_seconds, args.max_seconds, args.seed)
    folder = args.work / f"{vehicle}_{i:02d}"
    cached = json.loads((folder / "synth.json").read_text()).get("fc_log", {}) if (folder / "synth.json").exists() else {}
    if cached.get("offset_s") != fc.offset_s or cached.get("drift_ms_per_min") != fc.drift_ms_per_min:
        shutil.rmtree(folder, ignore_errors=True)  # drawn anew (another seed or draw): render it again
        synthesize(folder, cfg, vehicle, fc)
    truth = json.loads((folder / "synth.json").read_text())["fc_log"]
    row: dict[str, object] = {"pair": folder.name, "seconds": cfg.seconds, "offset_s": truth["offset_s"],
                              "drift_ms_per_min": truth["drift_ms_per_min"], "uptilt_deg": truth["uptilt_deg"]}
    t0 = time.perf_counter()
    m = measure_motion(folder / "flight.mp4", replace(StabilizerConfig(), use_controls=True))
    track = m.track
    dt = float(np.median(np.diff(track.time_s)))
    row["measure_s"] = round(time.perf_counter() - t0, 1)
    window = (-args.window, args.window)
    steps, valid = frame_steps(track.poses, track.valid, track.width, track.height)
    gt, gr = gyro_columns(folder / "fc_log.csv")
    t0 = time.perf_counter()
    try:
        g = sync_by_gyro(track.time_s, steps, gt, gr, window_s=window, valid=valid, source=folder.name)
        row.update(gyro_offset_s=g.offset_s, gyro_error_ms=(g.offset_s - truth["offset_s"]) * 1e3,
                   gyro_drift=g.drift_ms_per_min, gyro_drift_error=g.drift_ms_per_min - truth["drift_ms_per_min"],
                   gyro_confidence=g.confidence)
    except ControlLogError as exc:
        row.update(gyro_refused=str(exc))
    row["gyro_s"] = round(time.perf_counter() - t0, 1)
    series, _ = read_controls(folder / "fc_log.csv")
    t_log = series.times_us / 1e6
    centre = 0.5 * float(track.time_s[0] + track.time_s[-1])
    true_centre = truth["offset_s"] - truth["drift_ms_per_min"] / 60_000.0 * centre
    try:
        c = estimate_offset(track.time_s, track.poses, track.width, t_log, series.values, builtin_model(vehicle),
                            window_s=window, source=folder.name, valid=track.valid)
        row.update(cmd_offset_s=c.offset_s, cmd_error_frames=(c.offset_s - true_centre) / dt,
                   cmd_confidence=c.confidence)
    except ControlLogError as exc:
        row.update(cmd_refused=str(exc))
    if i < args.rmse:
        synced = path_error(folder, "synced", "--controls", str(folder / "fc_log.csv"), "--controls-offset", "auto")
        on_clock = path_error(folder, "on_clock", "--controls", str(folder / "controls.csv"))
        row.update(rmse_synced=synced, rmse_on_clock=on_clock, rmse_ratio=synced / on_clock)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=40, help="pairs per vehicle [40]")
    ap.add_argument("--vehicles", default="default,fpv")
    ap.add_argument("--min-seconds", type=float, default=20.0)
    ap.add_argument("--max-seconds", type=float, default=300.0)
    ap.add_argument("--window", type=float, default=61.0, help="offsets searched within +- this, s [61]")
    ap.add_argument("--seed", type=int, default=27)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_sync"))
    ap.add_argument("--rmse", type=int, default=0, help="also score --model auto on the first N pairs [0]")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    out = (args.work / "sync.jsonl").open("w")
    print("| pair | s | offset | drift | gyro error ms | drift error | gyro conf | cmd error frames | cmd conf |")
    print("|---|---|---|---|---|---|---|---|---|")
    totals: dict[str, dict[str, int]] = {}
    for vehicle in args.vehicles.split(","):
        t = totals.setdefault(vehicle, {"pairs": 0, "gyro_ok": 0, "cmd_ok": 0, "cmd_false": 0, "cmd_refused": 0})
        for i in range(args.pairs):
            row = one(vehicle, i, args)
            out.write(json.dumps(row) + "\n")
            out.flush()
            t["pairs"] += 1
            g_ok = "gyro_error_ms" in row and abs(float(row["gyro_error_ms"])) <= 2.0 \
                and abs(float(row["gyro_drift_error"])) <= 2.0  # type: ignore[arg-type]
            t["gyro_ok"] += g_ok
            if "cmd_error_frames" in row:
                good = abs(float(row["cmd_error_frames"])) <= 1.0  # type: ignore[arg-type]
                t["cmd_ok" if good else "cmd_false"] += 1
            else:
                t["cmd_refused"] += 1

            def f(key: str, fmt: str) -> str:
                return format(row[key], fmt) if key in row else "refused"
            print(f"| {row['pair']} | {row['seconds']:.0f} | {row['offset_s']:+.3f} | {row['drift_ms_per_min']:+.1f} | "
                  f"{f('gyro_error_ms', '+.2f')} | {f('gyro_drift_error', '+.2f')} | {f('gyro_confidence', '.2f')} | "
                  f"{f('cmd_error_frames', '+.2f')} | {f('cmd_confidence', '.2f')} |", flush=True)
    print()
    for vehicle, t in totals.items():
        print(f"{vehicle}: gyro within 2 ms and 2 ms/min on {t['gyro_ok']}/{t['pairs']}; commands within one frame "
              f"on {t['cmd_ok']}/{t['pairs']}, refused {t['cmd_refused']}, false syncs {t['cmd_false']}")
    rows = [json.loads(line) for line in (args.work / "sync.jsonl").read_text().splitlines()]
    ratios = [r["rmse_ratio"] for r in rows if "rmse_ratio" in r]
    if ratios:
        print(f"--model auto, synced log over the log on the video's clock (rmse_center-style path error): "
              f"mean {np.mean(ratios):.4f}, max {max(ratios):.4f} over {len(ratios)} pairs; "
              f"within 5 % on {sum(abs(x - 1) <= 0.05 for x in ratios)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
