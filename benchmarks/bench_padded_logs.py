"""Time the binary control-log readers on logs padded after their last record, and measure peak memory.

SD cards hold a log in a file sized in advance: after the last record come
megabytes of zeros, of ``0xFF`` (erased flash) or of an older file's bytes.
For each binary format (Betaflight blackbox ``.bbl`` without its end marker,
PX4 ULog, ArduPilot dataflash ``.bin``) this builds, in a temporary folder, a
log of ``--records`` records, then the same log followed by ``--pad-mb`` MB of
each padding (zeros, 0xFF, random bytes, random 7-bit bytes: an older file's
leftovers, neither a fill nor uniformly random), and reads each with
``stabcli.io.logs.reader.read_controls`` in a child process of its own,
printing the read's wall time, the child's peak RSS (its ``VmHWM``; ``getrusage``
where there is no ``/proc``) and what
the reader said (samples, ``complete``, ``padding_bytes``). The commands read
from a padded log are checked to equal those of the unpadded one.

``--csv-mb`` also builds a radio (EdgeTX) log of realistic rows (about 270
bytes, 55 columns, as the radio writes them), one of the shortest rows the
default mapping reads, and a ``blackbox_decode`` CSV, each of about that many
MB, and measures their peak RSS the same way (``--csv-mb 0``: skip).

Only the public ``read_controls`` is used, so the same script times an older
checkout (``PYTHONPATH=/path/to/old python benchmarks/bench_padded_logs.py``).
It is a benchmark, not a test: it asserts nothing about time.

Measured on the development machine (2 shared cores), 20000 records: with 200 MB of
zeros, 0xFF, random or 7-bit bytes every read takes 0.4-2.8 s (the records alone 0.05-0.7 s)
and the peak RSS stays at 39-48 MB, but 435 MB for a blackbox log padded with 7-bit bytes
(orangebox held the whole file, briefly twice). With telemetry-parser (issue 27; `--formats bbl
--csv-mb 0`): 0.4-0.5 s and 50 MB peak RSS with 200 MB of zeros, 0xFF or random bytes, 247 MB with
7-bit bytes (not told from frames, so the whole file is handed to the parser, which holds it).
Before, per MB of padding: blackbox 2.1 s
(zeros, 0xFF; random bytes decoded to frames of nonsense), ULog 0.7 s (zeros) and 6.3 s
(0xFF), dataflash 1.8 s and a line on stderr per byte. Radio logs of 95 MB: 78 MB peak RSS
for a radio's rows, 299 MB for the shortest rows (were 670 and 988 MB); a 95 MB
``blackbox_decode`` CSV 168 MB. ::

    python benchmarks/bench_padded_logs.py                 # 200 MB of each padding, 100 MB CSVs
    python benchmarks/bench_padded_logs.py --pad-mb 2 --csv-mb 0
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

MB = 1 << 20
KINDS = ("zeros", "ff", "random", "ascii")
FORMATS = ("bbl", "ulg", "bin")

_CHILD = r"""
import json, resource, sys, time, hashlib
from pathlib import Path
from stabcli.io.logs.reader import read_controls

def peak_mb():
    # VmHWM: this process's own high-water mark. getrusage's ru_maxrss survives exec on Linux, so
    # in a child it starts from the parent's peak; it is the fallback where /proc is absent.
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

base = peak_mb()
t0 = time.perf_counter()
try:
    series, info = read_controls(Path(sys.argv[1]))
    out = {"samples": len(series), "complete": info.get("complete"), "padding_bytes": info.get("padding_bytes"),
           "digest": hashlib.sha1(series.values.tobytes() + series.times_us.tobytes()).hexdigest()}
except Exception as exc:
    out = {"error": f"{type(exc).__name__}: {str(exc)[:160]}"}
out["seconds"] = time.perf_counter() - t0
import stabcli
out["stabcli"] = stabcli.__file__
out["base_rss_mb"] = base
out["peak_rss_mb"] = peak_mb()
print(json.dumps(out))
"""


def _commands(n: int) -> np.ndarray:
    """Smooth stick motion in [-1, 1]: (n, 4)."""
    t = np.arange(n) / 250.0
    return np.stack([np.sin(t * f) * 0.8 for f in (0.7, 1.1, 1.7, 0.3)], axis=1)


# ------------------------------------------------------------------ writers


def _uvb(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _svb(v: int) -> bytes:
    return _uvb(((v << 1) ^ (v >> 31)) & 0xFFFFFFFF)


def blackbox(n: int) -> bytes:
    """A Betaflight log of ``n`` intra frames at 250 Hz, without its end marker (cut short)."""
    fields = ("loopIteration", "time", "rcCommand[0]", "rcCommand[1]", "rcCommand[2]", "rcCommand[3]")
    signed = (0, 0, 1, 1, 1, 0)
    head = ["Product:Blackbox flight data recorder by Nicholas Sherlock", "Data version:2", "I interval:1",
            "P interval:1/1", f"Field I name:{','.join(fields)}", f"Field I signed:{','.join(map(str, signed))}",
            f"Field I predictor:{','.join(['0'] * len(fields))}",
            f"Field I encoding:{','.join('0' if s else '1' for s in signed)}",
            f"Field P predictor:{','.join(['0'] * len(fields))}",
            f"Field P encoding:{','.join('0' if s else '1' for s in signed)}", "Firmware type:Cleanflight",
            "Firmware revision:Betaflight 4.4.0 (bench) STM32F7X2", "Log start datetime:2024-05-01T10:00:00.000+00:00",
            "gyro_scale:0x3f800000", "looptime:125"]
    out = bytearray("".join(f"H {h}\n" for h in head).encode())
    cmds = _commands(n)
    for i in range(n):
        r, p, y, a = cmds[i]
        row = (i, 5_000_000 + i * 4000, round(500 * r), round(500 * p), -round(500 * y), round(1500 + 500 * a))
        out += b"I" + b"".join(_svb(v) if s else _uvb(v) for v, s in zip(row, signed))
    return bytes(out)


def _ulog_msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def ulog(n: int) -> bytes:
    """A PX4 ULog with ``n`` manual_control_setpoint messages at 250 Hz."""
    out = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 5_000_000))
    out += _ulog_msg(b"B", bytes(40))
    out += _ulog_msg(b"F", b"manual_control_setpoint:uint64_t timestamp;float roll;float pitch;float yaw;"
                           b"float throttle;uint8_t data_source;")
    out += _ulog_msg(b"A", struct.pack("<BH", 0, 0) + b"manual_control_setpoint")
    cmds = _commands(n)
    for i in range(n):
        r, p, y, a = cmds[i]
        out += _ulog_msg(b"D", struct.pack("<HQffffB", 0, 5_000_000 + i * 4000, r, p, y, a, 1))
    return bytes(out)


def _df_fmt(type_id: int, name: str, fmt: str, columns: str) -> bytes:
    sizes = {"Q": 8, "H": 2, "B": 1, "n": 4, "N": 16, "Z": 64}
    return b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", type_id, 3 + sum(sizes[c] for c in fmt), name.encode(),
                                         fmt.encode(), columns.encode())


def dataflash(n: int) -> bytes:
    """An ArduPilot dataflash log with ``n`` RCIN messages at 250 Hz."""
    out = bytearray(_df_fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    out += _df_fmt(65, "RCIN", "QHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6")
    cmds = _commands(n)
    for i in range(n):
        r, p, y, a = cmds[i]
        out += b"\xa3\x95\x41" + struct.pack("<QHHHHHH", 5_000_000 + i * 4000, round(1500 + 500 * r),
                                             round(1500 - 500 * p), round(1500 + 500 * a), round(1500 + 500 * y),
                                             1000, 2000)
    return bytes(out)


WRITERS = {"bbl": blackbox, "ulg": ulog, "bin": dataflash}


def write_padded(path: Path, body: bytes, kind: str | None, pad_bytes: int, seed: int = 1) -> None:
    rng = np.random.default_rng(seed)
    with open(path, "wb") as fh:
        fh.write(body)
        left = pad_bytes if kind else 0
        while left:
            k = min(left, 8 * MB)
            if kind == "zeros":
                chunk = bytes(k)
            elif kind == "ff":
                chunk = b"\xff" * k
            elif kind == "random":
                chunk = rng.bytes(k)
            else:  # 7-bit bytes, an older file's text say: not uniformly random, not a fill
                arr = np.frombuffer(rng.bytes(k), dtype=np.uint8) & 0x7F
                chunk = np.where(arr == 0, 0x20, arr).astype(np.uint8).tobytes()
            fh.write(chunk)
            left -= k


def _edgetx_rows(path: Path, target: int, short: bool) -> None:
    """EdgeTX rows at 10 Hz up to ``target`` bytes: as the radio writes them, or the fewest columns it needs."""
    if short:
        head = "Date,Time,CH1(us),CH2(us),CH3(us),CH4(us)\n"
    else:
        head = ("Date,Time,1RSS(dB),RQly(%),RSNR(dB),RFMD,TPWR(mW),TRSS(dB),TQly(%),TSNR(dB),Rud,Ele,Thr,Ail,P1,SA,"
                "SB,SC,SD,SE,LSW," + ",".join(f"CH{i}(us)" for i in range(1, 33)) + ",TxBat(V)\n")
    with open(path, "w") as fh:
        fh.write(head)
        size, i = len(head), 0
        block = []
        while size < target:
            ms = i * 100
            clock = f"{ms // 3_600_000 % 24:02d}:{ms // 60_000 % 60:02d}:{ms // 1000 % 60:02d}.{ms % 1000:03d}"
            day = 1 + ms // 86_400_000
            ch = [1500 + round(400 * math.sin(i * 0.01 * (k + 1))) for k in range(4)]
            if short:
                line = f"2025-02-{day:02d},{clock},{ch[0]},{ch[1]},{ch[2]},{ch[3]}\n"
            else:
                line = (f"2025-02-{day:02d},{clock},-48,100,13,7,100,-48,100,12,62,-1024,8,12,-603,1,-1,-1,-1,-1,"
                        f"0x0000000000000003,{ch[0]},{ch[1]},{ch[2]},{ch[3]}," + ",".join(["1500"] * 28) + ",8.2\n")
            block.append(line)
            size += len(line)
            i += 1
            if len(block) >= 10_000:
                fh.write("".join(block))
                block = []
        fh.write("".join(block))


def _bb_csv(path: Path, target: int) -> None:
    names = ["loopIteration", "time (us)", "axisP[0]", "axisP[1]", "axisP[2]", "rcCommand[0]", "rcCommand[1]",
             "rcCommand[2]", "rcCommand[3]", "setpoint[0]", "setpoint[1]", "setpoint[2]", "setpoint[3]",
             "gyroADC[0]", "gyroADC[1]", "gyroADC[2]", "motor[0]", "motor[1]", "motor[2]", "motor[3]"]
    with open(path, "w") as fh:
        head = ", ".join(names) + "\n"
        fh.write(head)
        size, i, block = len(head), 0, []
        while size < target:
            rc = [round(400 * math.sin(i * 0.001 * (k + 1))) for k in range(3)]
            line = (f"{i}, {5_000_000 + i * 125}, 12, -3, 4, {rc[0]}, {rc[1]}, {rc[2]}, 1500, {rc[0]}, {rc[1]}, "
                    f"{rc[2]}, 500, 10, -20, 5, 1200, 1210, 1190, 1205\n")
            block.append(line)
            size += len(line)
            i += 1
            if len(block) >= 10_000:
                fh.write("".join(block))
                block = []
        fh.write("".join(block))


# ------------------------------------------------------------------ measuring


def measure(path: Path) -> dict[str, Any]:
    """Read ``path`` in a fresh child process: its time, peak RSS and what the reader returned."""
    # run from the log's folder: "-c" puts the working folder first on sys.path, before PYTHONPATH
    r = subprocess.run([sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True, timeout=3600,
                       cwd=path.parent)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode or not lines:
        return {"error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    out: dict[str, Any] = json.loads(lines[-1])
    out["stderr_lines"] = len(r.stderr.splitlines())
    out["file_mb"] = path.stat().st_size / MB
    return out


def _row(label: str, m: dict[str, Any], ref: str | None = None) -> str:
    if "error" in m:
        return f"| {label} | {m.get('file_mb', 0):.0f} | error: {m['error']} |||||||"
    same = "" if ref is None else ("yes" if m["digest"] == ref else "**no**")
    return (f"| {label} | {m['file_mb']:.1f} | {m['seconds']:.2f} | {m['peak_rss_mb']:.0f} | {m['base_rss_mb']:.0f} "
            f"| {m['samples']} | {m['complete']} | {m['padding_bytes']} | {m['stderr_lines']} | {same} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pad-mb", type=float, default=200.0, help="padding after the records, MB (default 200)")
    parser.add_argument("--records", type=int, default=20_000, help="records of each log (default 20000, 80 s)")
    parser.add_argument("--formats", default=",".join(FORMATS), help="of bbl, ulg, bin (default all)")
    parser.add_argument("--kinds", default=",".join(KINDS), help="of zeros, ff, random, ascii (default all)")
    parser.add_argument("--csv-mb", type=float, default=100.0, help="size of the CSV logs for peak RSS (0: skip)")
    parser.add_argument("--work", type=Path, default=None, help="folder for the files (default: a temporary one)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-padded-", dir=args.work) as tmp:
        work = Path(tmp)
        print("| log | MB | read s | peak RSS MB | RSS before the read MB | samples | complete | padding_bytes "
              "| stderr lines | same commands |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for fmt in args.formats.split(","):
            body = WRITERS[fmt](args.records)
            path = work / f"log.{fmt}"
            write_padded(path, body, None, 0)
            ref = measure(path)
            if fmt == args.formats.split(",")[0]:
                print(f"| (stabcli from {ref.get('stabcli', '?')}) |||||||||")
            print(_row(f"{fmt}, no padding", ref), flush=True)
            for kind in args.kinds.split(","):
                write_padded(path, body, kind, int(args.pad_mb * MB))
                print(_row(f"{fmt} + {args.pad_mb:g} MB {kind}", measure(path), ref.get("digest")), flush=True)
            path.unlink()
        if args.csv_mb > 0:
            target = int(args.csv_mb * 1e6)
            for label, write in (("EdgeTX, radio rows", lambda p: _edgetx_rows(p, target, short=False)),
                                 ("EdgeTX, shortest rows", lambda p: _edgetx_rows(p, target, short=True)),
                                 ("blackbox_decode CSV", lambda p: _bb_csv(p, target))):
                path = work / "log.csv"
                write(path)
                print(_row(label, measure(path)), flush=True)
                path.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
