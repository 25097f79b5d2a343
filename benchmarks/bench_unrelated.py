"""Real logs against real videos: every pair is unrelated, and every pair must be refused.

Issue 27's "0 false accepts". The logs in ``../shared/logs`` (each log of each file: Betaflight
blackbox, EdgeTX) were never flown with the videos in ``../shared/videos``. For every pair:

* **sync**: ``--controls-offset auto`` as ``stabilize`` runs it: by the gyro when the log has one
  (:func:`stabcli.intention.gyro.sync_by_gyro`), else by the command model with the shipped
  default model (:func:`stabcli.intention.sync.estimate_offset`), over every offset at which the
  log covers the video (plus a margin). An accepted offset is a false accept.
* **model**: ``--model auto`` (:func:`stabcli.intention.auto.self_identify`) at given offsets
  (0, -20 s and the log's middle, where the log covers the video): a channel it uses is a false
  accept.

Each video is measured once (stabilize's analysis pass, no log) and the log's commands are put
on it at each offset. Prints a table per pair and the totals; JSON lines into ``WORK/unrelated.jsonl``.

    python benchmarks/bench_unrelated.py --logs ../shared/logs --videos ../shared/videos
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stabcli.analysis.measure import measure_motion  # noqa: E402
from stabcli.config import StabilizerConfig  # noqa: E402
from stabcli.errors import ControlLogError, StabcliError  # noqa: E402
from stabcli.intention.auto import self_identify  # noqa: E402
from stabcli.intention.gyro import frame_steps, sync_by_gyro  # noqa: E402
from stabcli.intention.sync import estimate_offset  # noqa: E402
from stabcli.io.logs.reader import detect_format, read_controls_and_gyro  # noqa: E402
from stabcli.io.models import builtin_model  # noqa: E402

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")


def logs_of(folder: Path) -> list[tuple[Path, int | None]]:
    """Every log of every file: each log of a multi-log blackbox file (``log_count``), else the file."""
    out: list[tuple[Path, int | None]] = []
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() in (".md", ".txt", ".json"):
            continue  # the folder's notes
        try:
            fmt = detect_format(path)
        except StabcliError:
            continue
        if fmt != "blackbox":
            out.append((path, None))
            continue
        _, info, _ = read_controls_and_gyro(path, log_number=1)
        out += [(path, n) for n in range(1, int(info.get("log_count", 1)) + 1)]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=Path, default=ROOT.parent / "shared" / "logs")
    ap.add_argument("--videos", type=Path, default=ROOT.parent / "shared" / "videos")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_unrelated"))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    videos = sorted(p for p in args.videos.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES)
    logs = logs_of(args.logs)
    print(f"{len(logs)} logs x {len(videos)} videos", flush=True)
    out = (args.work / "unrelated.jsonl").open("w")
    false_sync = false_model = pairs = 0
    print("| log | video | sync | model auto |")
    print("|---|---|---|---|")
    for video in videos:
        m = measure_motion(video, StabilizerConfig())
        track = m.track
        duration = float(track.time_s[-1] - track.time_s[0])
        steps, valid = frame_steps(track.poses, track.valid, track.width, track.height)
        for path, number in logs:
            name = path.name + (f" log {number}" if number else "")
            pairs += 1
            row: dict[str, object] = {"log": name, "video": video.name}
            try:
                series, info, gyro = read_controls_and_gyro(path, log_number=number)
            except StabcliError as exc:
                row.update(read_error=str(exc)[:200])
                out.write(json.dumps(row) + "\n")
                print(f"| {name} | {video.name} | unreadable | - |", flush=True)
                continue
            t_log = series.times_us / 1e6
            span = float(t_log[-1] - t_log[0]) if len(t_log) > 1 else 0.0
            window = (-(span + 1.0), duration + 1.0)  # every offset at which the log meets the video
            try:
                if gyro is not None:
                    g = sync_by_gyro(track.time_s, steps, gyro.t_us / 1e6, gyro.rates, window_s=window,
                                     valid=valid, source=name)
                    sync = f"ACCEPTED gyro {g.offset_s:+.3f} s (confidence {g.confidence:.2f})"
                else:
                    c = estimate_offset(track.time_s, track.poses, track.width, t_log, series.values,
                                        builtin_model("default"), window_s=window, source=name, valid=track.valid)
                    sync = f"ACCEPTED commands {c.offset_s:+.3f} s (confidence {c.confidence:.2f})"
                false_sync += 1
            except (ControlLogError, StabcliError) as exc:
                sync = "refused: " + str(exc).split(": ", 1)[-1][:90]
            row["sync"] = sync
            used = []
            for offset in sorted({0.0, -20.0, round(-(span - duration) / 2, 2)}):
                if offset + span < 0.8 * duration or offset > 0.2 * duration:
                    continue  # the log would not cover the video: identification refuses that by itself
                shifted = m.with_controls(series.shifted(offset)).track
                auto = self_identify(shifted, name)
                chans = {ch: o["used"] for ch, o in auto.channels.items() if o["used"]}
                if chans:
                    used.append(f"{offset:+g} s: {chans}")
            row["model_auto_used"] = used
            false_model += bool(used)
            out.write(json.dumps(row) + "\n")
            out.flush()
            print(f"| {name} | {video.name} | {sync} | {'; '.join(used) or 'no channel'} |", flush=True)
    print()
    print(f"{pairs} pairs: sync accepted {false_sync} (false accepts), --model auto used a channel on {false_model}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
