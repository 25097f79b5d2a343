"""Speed and memory of the binary blackbox reader (telemetry-parser) on a large file.

Builds a file of about ``--mb`` megabytes by concatenating copies of a real
log (default ``../shared/logs/btfl_001.bbl``, three logs; not committed),
then, each in a fresh process so that peak RSS is the call's own:

* ``bytes``: reading the file's bytes (the reference: seconds per MB of a plain read);
* ``list``: the file refused without ``--log`` (every log decoded for the list of durations);
* ``one``: one log read (``--log 1``), commands and gyro;
* ``dicts``: telemetry-parser's default output (one dict per sample) for that one log, for comparison.

Prints seconds, seconds per MB and peak RSS (MB), and each as a ratio to the reference. ::

    python benchmarks/bench_blackbox.py --mb 100
"""

from __future__ import annotations

import argparse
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
    print(json.dumps({"mode": mode, "seconds": seconds, "rss_mb": rss_mb, "what": what}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--log", type=Path, default=DEFAULT_LOG)
    ap.add_argument("--mb", type=float, default=100.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/stabcli-bench-blackbox.bbl"))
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
    ref = rows["bytes"]
    print(f"{'mode':6} {'seconds':>9} {'s/MB':>8} {'x bytes':>9} {'peak RSS MB':>12} {'x bytes':>8}  what")
    for mode, r in rows.items():
        print(f"{mode:6} {r['seconds']:9.3f} {r['seconds'] / size_mb:8.4f} {r['seconds'] / ref['seconds']:9.1f} "
              f"{r['rss_mb']:12.1f} {r['rss_mb'] / ref['rss_mb']:8.2f}  {r['what']}")
    args.out.unlink()


if __name__ == "__main__":
    main()
