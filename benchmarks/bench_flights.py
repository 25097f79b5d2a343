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

Prints a Markdown table (per configuration ``rmse_center``, ``itf_db``, ``rot_rms_deg`` and
``zoom_median``, as ``score.py`` gives them), then one of the ratios the targets are stated in
(``rmse_center`` with commands over the no-command run and over vid.stab's, ITF with commands
minus without), and writes every score as JSON lines into ``WORK/scores.jsonl``.

``--lookahead SECONDS`` runs every stabcli configuration with that look-ahead.

``--no-encode`` scores ``rmse_center`` without writing any video, in seconds per flight: the
run's plan (the causal filter over the analysis pass, bounded by the fitted crop: what
``stabilize`` would warp each frame by) is computed in this process, and the view centre of
every frame is carried through ``score.py``'s own camera geometry, where ``score.py`` registers
every other frame of the encoded video. On the flights checked (v3/mov, v3/p30, v5/strong;
none, auto, identified) the two agree to within 3 %.
No ITF (it needs the pictures) and no vid.stab column in that mode; for tuning loops, with the
full run to confirm. These flights come from another generator:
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
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT.parent / "shared" / "bench"
CONFIGS = ("none", "default", "identified", "auto", "vidstab")


def flights(bench: Path) -> list[Path]:
    """Every scored flight folder (training flights excluded), in a fixed order."""
    return sorted(p.parent for p in bench.glob("v*/*/flight.mp4") if p.parent.name != "train")


def load_score(bench: Path = BENCH) -> Any:
    """The bench's own ``score.py`` as a module (its truth reader and camera geometry)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_score", bench / "score.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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


#: ``--lookahead``: the seconds of look-ahead every stabcli configuration runs with (0: the causal filter).
LOOKAHEAD: list[str] = ["0"]


def stabilize(flight: Path, config: str, work: Path) -> Path:
    """The output video of one configuration on one flight."""
    suffix = "" if config == "vidstab" or LOOKAHEAD[0] in ("0", "0.0") else f"_la{LOOKAHEAD[0]}"
    name = f"{flight.parent.name}_{flight.name}_{config}{suffix}"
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
    cmd = [sys.executable, "-m", "stabcli", "stabilize", str(src), "-o", str(out), "-q", "--no-side-by-side",
           "--lookahead", LOOKAHEAD[0]]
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


def plan_rmse(flight: Path, config: str, work: Path, geometry: Any) -> float:
    """``rmse_center`` of one configuration from its plan's output matrices (``--no-encode``)."""
    from dataclasses import replace

    from stabcli.analysis.decisions import Replay
    from stabcli.analysis.plan import finish
    from stabcli.config import StabilizerConfig
    from stabcli.io.videoreader import VideoReader
    from stabcli.jobs.prepare import prepare_job
    from stabcli.jobs.settings import ControlsOptions, RunSettings

    controls = ControlsOptions(path=flight / "controls.csv") if config != "none" else ControlsOptions()
    model: Any = None
    if config in ("default", "auto"):
        model = config
    elif config == "identified":
        model = identified_model(flight.parent, work)
    la: float | str = LOOKAHEAD[0] if LOOKAHEAD[0] == "all" else float(LOOKAHEAD[0])
    base = StabilizerConfig()
    config_la = replace(base, filter=replace(base.filter, lookahead=la))
    settings = RunSettings(output_dir=work, config=config_la, controls=controls, model_path=model)
    job = prepare_job(flight / "flight.mp4", settings)
    with VideoReader(flight / "flight.mp4") as reader:
        info = reader.info
    _, plan = finish(job.plan, info.out_width, info.out_height, info.nominal_dt_s)
    if not isinstance(plan, Replay):
        raise SystemExit(f"{config}: --no-encode needs a two-pass run (the default fitted crop)")
    meta, _, truth = geometry.load(flight)
    width, height = meta["W"], meta["H"]
    centre = np.array([width / 2, height / 2, 1.0])
    sq = []
    for out, r in zip(plan.outputs, truth):
        src = np.linalg.solve(out.matrix, centre)  # the output centre in the input frame
        seen = geometry.frame_to_texture(width, height, (float(r["x"]), float(r["y"])), float(r["scale"]),
                                         float(r["theta"]))
        at = seen[:, :2] @ src[:2] + seen[:, 2]
        meant = geometry.frame_to_texture(width, height, (float(r["x_int"]), float(r["y_int"])),
                                          float(r["scale_int"]), 0.0)
        q = np.linalg.solve(meant[:, :2], at - meant[:, 2])
        sq.append(((q[0] - width / 2) / width) ** 2 + ((q[1] - height / 2) / height) ** 2)
    return round(float(np.sqrt(np.mean(sq))), 6)


def main_no_encode(chosen: list[Path], configs: list[str], work: Path) -> int:
    geometry = load_score()
    configs = [c for c in configs if c != "vidstab"]
    print("| flight | input | " + " | ".join(configs) + " |")
    print("|---|" + "---|" * (len(configs) + 1))
    with (work / "scores_no_encode.jsonl").open("a") as log:
        for flight in chosen:
            label = f"{flight.parent.name}/{flight.name}"
            meta, _, truth = geometry.load(flight)
            by = {"input": round(geometry.input_error(meta, truth), 6)}
            by |= {c: plan_rmse(flight, c, work, geometry) for c in configs}
            for cfg, value in by.items():
                log.write(json.dumps({"flight": label, "config": cfg, "rmse_center": value}) + "\n")
            print(f"| {label} | " + " | ".join(str(by[c]) for c in ["input", *configs]) + " |", flush=True)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="none,default,identified,vidstab",
                    help=f"comma-separated, from {', '.join(CONFIGS)}")
    ap.add_argument("--work", type=Path, default=Path("bench_flights_work"), help="folder for outputs and scores")
    ap.add_argument("--flights", default=None, help="comma-separated subset, e.g. v3/p30,v5/mov")
    ap.add_argument("--lookahead", default="0",
                    help="stabcli's --lookahead for every stabcli configuration (seconds or all; default 0, causal)")
    ap.add_argument("--no-encode", action="store_true",
                    help="rmse_center from each run's plan, no video written (no ITF, no vid.stab)")
    args = ap.parse_args()
    if not BENCH.is_dir():
        print(f"{BENCH} is missing: nothing to benchmark", file=sys.stderr)
        return 0
    LOOKAHEAD[0] = args.lookahead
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
    if args.no_encode:
        return main_no_encode(chosen, configs, args.work)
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
    print("| flight | input rmse_center / ITF | "
          + " | ".join(f"{c} rmse_center / ITF / rot rms deg / zoom" for c in configs) + " |")
    print("|---|" + "---|" * len(cols))
    for label, by in rows:
        cells = [f"{by['input']['rmse_center']} / {by['input']['itf_db']}"]
        cells += [f"{by[c].get('rmse_center')} / {by[c].get('itf_db')} / {by[c].get('rot_rms_deg')} / "
                  f"{by[c].get('zoom_median')}" for c in configs]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print_ratios(rows)
    return 0


def print_ratios(rows: list[tuple[str, dict[str, dict[str, Any]]]]) -> None:
    """The ratios issue 10 states its targets in, from the same run: ``rmse_center`` of commands over
    the no-command run and over vid.stab's, and ITF with commands minus ITF without (dB)."""
    commanded = [c for c in ("identified", "auto", "default") if any(c in by for _, by in rows)]
    if not commanded or not all("none" in by for _, by in rows):
        return
    has_vidstab = all("vidstab" in by for _, by in rows)
    head = []
    for c in commanded:
        head += [f"{c} / none"] + ([f"{c} / vid.stab"] if has_vidstab else []) + [f"{c} ITF - none (dB)"]
    print()
    print("| flight | " + " | ".join(head) + " |")
    print("|---|" + "---|" * len(head))
    for label, by in rows:
        cells = []
        none = by["none"]
        for c in commanded:
            got = by[c]
            cells.append(f"{got['rmse_center'] / none['rmse_center']:.3f}")
            if has_vidstab:
                cells.append(f"{got['rmse_center'] / by['vidstab']['rmse_center']:.3f}")
            cells.append(f"{got['itf_db'] - none['itf_db']:+.2f}")
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
