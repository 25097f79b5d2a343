"""Score stabcli on the public benchmark flights (``../shared/bench``) with their own scorer.

For every flight folder (``vN/p30``, ``vN/p10``, ``vN/mov``, ``v5/strong``, ``v5/gentle``) it
runs ``stabcli stabilize`` in the configurations asked for and scores each output with
``../shared/bench/score.py`` (which reads only the output video):

* ``input``: the unstabilized flight (from the truth);
* ``none``: no commands (the no-input filter);
* ``default``: commands with the generic default model;
* ``identified``: commands with the model ``stabcli identify`` fits on ``vN/train``
  (identified once per vehicle, cached in the work folder);
* ``auto``: commands with ``--model auto`` (the model identified on the flight itself, per
  channel where it validates; no training flight);
* ``vidstab``: ffmpeg's vid.stab, two passes (``shakiness=8:accuracy=15``, ``smoothing=10``,
  ``zoom=0``), when an ``ffmpeg`` with vid.stab is on the PATH (skipped otherwise).

Prints a Markdown table (``rmse_center`` and ``itf_db`` per configuration) and writes every
score as JSON lines into ``WORK/scores.jsonl``. These flights come from another generator:
never tune a constant to them, use them to check that a change generalises.

    python benchmarks/bench_flights.py --configs none,default,identified --work /tmp/bench
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT.parent / "shared" / "bench"
CONFIGS = ("none", "default", "identified", "auto", "vidstab")


def flights(bench: Path) -> list[Path]:
    """Every scored flight folder (training flights excluded), in a fixed order."""
    return sorted(p.parent for p in bench.glob("v*/*/flight.mp4") if p.parent.name != "train")


def _run(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def identified_model(vehicle_dir: Path, work: Path) -> Path:
    """``stabcli identify`` on the vehicle's training flight (cached)."""
    model = work / f"{vehicle_dir.name}.model.json"
    if not model.exists():
        train = vehicle_dir / "train"
        _run([sys.executable, "-m", "stabcli", "identify", str(train / "flight.mp4"), "--controls",
              str(train / "controls.csv"), "-o", str(model), "-q"])
    return model


def stabilize(flight: Path, config: str, work: Path) -> Path:
    """The output video of one configuration on one flight."""
    name = f"{flight.parent.name}_{flight.name}_{config}"
    out = work / name
    video = out / f"{name}.stabilized.mp4"
    if video.exists():
        return video
    out.mkdir(parents=True, exist_ok=True)
    src = out / f"{name}.mp4"
    if not src.exists():
        src.symlink_to(flight / "flight.mp4")
    if config == "vidstab":
        trf = out / "transforms.trf"
        _run(["ffmpeg", "-y", "-v", "error", "-i", str(src), "-vf",
              f"vidstabdetect=shakiness=8:accuracy=15:result={trf}", "-f", "null", "-"])
        _run(["ffmpeg", "-y", "-v", "error", "-i", str(src), "-vf",
              f"vidstabtransform=input={trf}:smoothing=10:zoom=0", "-c:v", "libx264", "-crf", "18", str(video)])
        return video
    cmd = [sys.executable, "-m", "stabcli", "stabilize", str(src), "-o", str(out), "-q", "--no-side-by-side"]
    if config in ("default", "identified", "auto"):
        cmd += ["--controls", str(flight / "controls.csv")]
    if config in ("default", "auto"):
        cmd += ["--model", config]
    if config == "identified":
        cmd += ["--model", str(identified_model(flight.parent, work))]
    _run(cmd)
    return video


def score(flight: Path, videos: list[Path]) -> list[dict[str, object]]:
    r = subprocess.run([sys.executable, str(BENCH / "score.py"), str(flight), *map(str, videos)],
                       check=True, capture_output=True, text=True)
    return [json.loads(line) for line in r.stdout.splitlines() if line.strip()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="none,default,identified,vidstab",
                    help=f"comma-separated, from {', '.join(CONFIGS)}")
    ap.add_argument("--work", type=Path, default=Path("bench_flights_work"), help="folder for outputs and scores")
    ap.add_argument("--flights", default=None, help="comma-separated subset, e.g. v3/p30,v5/mov")
    args = ap.parse_args()
    if not BENCH.is_dir():
        print(f"{BENCH} is missing: nothing to benchmark", file=sys.stderr)
        return 0
    configs = [c for c in args.configs.split(",") if c]
    unknown = set(configs) - set(CONFIGS)
    if unknown:
        ap.error(f"unknown configs {sorted(unknown)}")
    if "vidstab" in configs and shutil.which("ffmpeg") is None:
        print("no ffmpeg on the PATH: the vidstab column is skipped", file=sys.stderr)
        configs.remove("vidstab")
    args.work.mkdir(parents=True, exist_ok=True)
    chosen = flights(BENCH)
    if args.flights:
        wanted = set(args.flights.split(","))
        chosen = [f for f in chosen if f"{f.parent.name}/{f.name}" in wanted]
    rows = []
    with (args.work / "scores.jsonl").open("a") as log:
        for flight in chosen:
            label = f"{flight.parent.name}/{flight.name}"
            videos = [stabilize(flight, c, args.work) for c in configs]
            scores = score(flight, videos)
            by = {"input": scores[0]} | dict(zip(configs, scores[1:]))
            for cfg, sc in by.items():
                log.write(json.dumps({"flight": label, "config": cfg, **sc}) + "\n")
            rows.append((label, by))
            print(f"{label}: " + ", ".join(f"{c} {by[c]['rmse_center']}" for c in by), file=sys.stderr)
    cols = ["input", *configs]
    print("| flight | " + " | ".join(f"{c} rmse_center / ITF" for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for label, by in rows:
        print(f"| {label} | " + " | ".join(f"{by[c]['rmse_center']} / {by[c]['itf_db']}" for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
