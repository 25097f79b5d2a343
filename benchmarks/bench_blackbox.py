"""Speed and memory of the binary blackbox reader (telemetry-parser) on a large file.

Builds a file of about ``--mb`` megabytes by concatenating copies of a real
log (default ``../shared/logs/btfl_001.bbl``, three logs; not committed),
then, each in a fresh process so that peak RSS is the call's own:

* ``bytes``: reading the file's bytes (the reference: seconds per MB of a plain read);
* ``list``: the file refused without ``--log`` (every log decoded for the list of durations);
* ``one``: one log read (``--log 1``), commands and gyro;
* ``dicts``: telemetry-parser's default output (one dict per sample) for that one log, for comparison;
* ``single``: one log of about ``--single-mb`` MB, written here (intra frames of ``loopIteration,
  time, rcCommand[0..3], gyroADC[0..2]`` at 8 kHz, Betaflight's highest logging rate, so that 100 MB
  stay within the 35.8 minutes of boot clock that telemetry-parser 0.3 reads): a long flight in one log.

Peak RSS is the child's ``VmHWM`` (``getrusage`` keeps the parent's high-water mark across ``exec``).

Prints seconds, seconds per MB and peak RSS (MB), and each as a ratio to the reference. ::

    python benchmarks/bench_blackbox.py --mb 100 --single-mb 100
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOG = ROOT.parent / "shared" / "logs" / "btfl_001.bbl"


def _child(mode: str, path: str) -> None:
    t0 = time.perf_counter()
    if mode == "bytes":
        n = len(Path(path).read_bytes())
        what = f"{n} bytes"
    elif mode == "list":
        from stabcli.errors import ControlLogError
        from stabcli.io.logs.blackbox import read_blackbox

        try:
            read_blackbox(Path(path))
            what = "one log"
        except ControlLogError as exc:
            what = str(exc)[:160] + "..."
    elif mode == "single":
        from stabcli.io.logs.blackbox import read_blackbox

        fc = read_blackbox(Path(path))
        what = f"{fc.count} frames, {fc.series.end_us / 1e6:.0f} s"
    elif mode == "one":
        from stabcli.io.logs.blackbox import read_blackbox

        fc = read_blackbox(Path(path), log_number=1)
        what = f"{fc.count} frames, gyro {0 if fc.gyro is None else len(fc.gyro.t_us)}"
    else:
        import telemetry_parser

        from stabcli.io.logs.blackbox import _log_starts

        starts = _log_starts(path)
        seg = Path(path).read_bytes()[starts[0]:starts[1] if len(starts) > 1 else None]
        one = Path(path).with_suffix(".one.bbl")
        one.write_bytes(seg)
        logs = telemetry_parser.Parser(str(one)).telemetry()
        what = f"{len(logs)} log, {len(seg) / 1e6:.2f} MB"
        one.unlink()
    seconds = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with contextlib.suppress(OSError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                rss_mb = int(line.split()[1]) / 1024
    print(json.dumps({"mode": mode, "seconds": seconds, "rss_mb": rss_mb, "what": what}))


def _uvb(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if not v:
            out.append(b)
            return bytes(out)
        out.append(b | 0x80)


def _svb(v: int) -> bytes:
    return _uvb(((v << 1) ^ (v >> 31)) & 0xFFFFFFFF)


_FIELDS = ("loopIteration", "time", "rcCommand[0]", "rcCommand[1]", "rcCommand[2]", "rcCommand[3]",
           "gyroADC[0]", "gyroADC[1]", "gyroADC[2]")
_SIGNED = (0, 0, 1, 1, 1, 0, 1, 1, 1)


def _write_single(path: Path, mb: float) -> None:
    """One log of intra frames at 8 kHz: sticks and gyro moving smoothly, about ``mb`` MB, without its end marker."""
    import math

    n = len(_FIELDS)
    head = ["Product:Blackbox flight data recorder by Nicholas Sherlock", "Data version:2", "I interval:1",
            "P interval:1/1", f"Field I name:{','.join(_FIELDS)}", f"Field I signed:{','.join(map(str, _SIGNED))}",
            f"Field I predictor:{','.join(['0'] * n)}", f"Field I encoding:{','.join('0' if s else '1' for s in _SIGNED)}",
            f"Field P predictor:{','.join(['0'] * n)}", f"Field P encoding:{','.join('0' if s else '1' for s in _SIGNED)}",
            "Firmware type:Cleanflight", "Firmware revision:Betaflight 4.4.0 (bench) STM32F7X2",
            "Log start datetime:2024-05-01T10:00:00.000+00:00", "gyro_scale:0x3f800000", "looptime:125"]
    with open(path, "wb") as fh:
        fh.write("".join(f"H {h}\n" for h in head).encode())
        written, i = 0, 0
        while written < mb * 1e6:
            chunk = bytearray()
            for _ in range(10_000):
                s = math.sin(i / 4000)
                row = (i, 5_000_000 + i * 125, round(400 * s), round(-300 * s), round(200 * s), 1350 + round(100 * s),
                       round(300 * s), round(-250 * s), round(150 * s))
                chunk += b"I" + b"".join(_svb(v) if g else _uvb(v) for v, g in zip(row, _SIGNED))
                i += 1
            fh.write(chunk)
            written += len(chunk)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--log", type=Path, default=DEFAULT_LOG)
    ap.add_argument("--mb", type=float, default=100.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/stabcli-bench-blackbox.bbl"))
    ap.add_argument("--single-mb", type=float, default=100.0, help="size of the one-log file (0: skip)")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(*args.child)
        return
    data = args.log.read_bytes()
    copies = max(1, round(args.mb * 1e6 / len(data)))
    with open(args.out, "wb") as fh:
        for _ in range(copies):
            fh.write(data)
    size_mb = args.out.stat().st_size / 1e6
    print(f"{args.out}: {copies} copies of {args.log.name}, {size_mb:.1f} MB")
    rows = {}
    for mode in ("bytes", "list", "one", "dicts"):
        out = subprocess.run([sys.executable, __file__, "--child", mode, str(args.out)], check=True,
                             capture_output=True, text=True).stdout
        rows[mode] = json.loads(out.strip().splitlines()[-1])
    if args.single_mb > 0:
        single = args.out.with_suffix(".single.bbl")
        _write_single(single, args.single_mb)
        print(f"{single}: one log, {single.stat().st_size / 1e6:.1f} MB")
        for mode in ("bytes", "single"):
            out = subprocess.run([sys.executable, __file__, "--child", mode, str(single)], check=True,
                                 capture_output=True, text=True).stdout
            rows[mode + (" 1" if mode == "bytes" else "")] = json.loads(out.strip().splitlines()[-1])
        single.unlink()
    ref = rows["bytes"]
    print("x bytes: the ratio to reading the same file's bytes (bytes; bytes 1 for the one-log file)")
    print(f"{'mode':8} {'seconds':>9} {'s/MB':>8} {'x bytes':>9} {'peak RSS MB':>12} {'x bytes':>8}  what")
    for mode, r in rows.items():
        base = rows.get("bytes 1", ref) if mode == "single" else ref
        mb = float(r["what"].split()[0]) / 1e6 if mode.startswith("bytes") else size_mb
        if mode == "single":
            mb = float(rows["bytes 1"]["what"].split()[0]) / 1e6
        print(f"{mode:8} {r['seconds']:9.3f} {r['seconds'] / mb:8.4f} {r['seconds'] / base['seconds']:9.1f} "
              f"{r['rss_mb']:12.1f} {r['rss_mb'] / base['rss_mb']:8.2f}  {r['what']}")
    args.out.unlink()


if __name__ == "__main__":
    main()
