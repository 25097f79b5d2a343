"""Identify an unseen vehicle from one flight, stabilize another flight with it.

A synthetic vehicle whose parameters differ from the default model (other
gains, time constants, delays, saturation, and the yaw sign reversed) flies a
training flight with rich commands and a separate test flight with pilot
commands (``stabcli synth --vehicle``). ``stabcli identify`` learns a model
from the training flight only; the test flight is then stabilized with

* the identified model,
* the generic default model,
* no commands (the no-input filter),

and the error of each output's view against the intended path is compared
(``stabcli.evaluate.path_error.intended_path_error``, normalised by the frame size). Also
reports the recovered Kp, Tp, Td against the truth.

Usage: ``python benchmarks/bench_identify.py [--workdir DIR] [--train-seconds 60]``.

``--bench DIR`` (e.g. ``../shared/bench``, flights of another generator, see its
README) instead identifies each vehicle ``DIR/vN/train`` with ``stabcli identify``
and compares the model with the truth in ``vN/train/meta.json``: the mapping found,
the static gain at q = +-1 (``Kp f(+-1)`` against ``kp g(+-1) = +-kp``), the
small-signal gain (``Kp f'(0)`` against ``kp sat / tanh(sat)``), Tp and Td (against
``td_effective_s``). Gains are compared in magnitude, in stabcli's units (bench ``kp``
times 30 / 1280 for x, y; times 30 for the scale); their signs follow each
generator's own conventions (the bench's scale is the camera's zoom, stabcli's the image's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from stabcli.evaluate.path_error import intended_path_error
from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel, saturation_mlp
from stabcli.io.models import load_model, save_model
from stabcli.io.records import read_params_poses, read_truth_csv

UNSEEN = VehicleModel(
    channels={
        "scale": ChannelModel("scale", (InputModel("pitch", saturation_mlp(0.7), Fopdt(-0.45, 0.3, 0.12)),)),
        "x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.6), Fopdt(0.4, 0.5, 0.15)),
                                InputModel("yaw", saturation_mlp(0.9), Fopdt(-0.2, 0.2, 0.05)))),
        "y": ChannelModel("y", (InputModel("altitude", saturation_mlp(0.8), Fopdt(-0.25, 0.45, 0.1)),)),
    },
    description="benchmark vehicle unseen by the identifier",
)


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "stabcli", *args], check=True)


def run(work: Path, train_seconds: float = 60.0, test_seconds: float = 15.0, width: int = 640,
        height: int = 360) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    vehicle = work / "unseen_vehicle.json"
    save_model(UNSEEN, vehicle)
    size = ["--width", str(width), "--height", str(height)]
    train, test = work / "train", work / "test"
    if not (train / "flight.mp4").exists():
        _cli("synth", str(train), "--seconds", str(train_seconds), "--commands", "rich", "--seed", "31",
             "--vehicle", str(vehicle), *size)
    if not (test / "flight.mp4").exists():
        _cli("synth", str(test), "--seconds", str(test_seconds), "--commands", "pilot", "--seed", "32",
             "--vehicle", str(vehicle), *size)
    model = work / "identified.json"
    _cli("identify", str(train / "flight.mp4"), "--controls", str(train / "controls.csv"), "-o", str(model), "-q")
    true, intended = read_truth_csv(test / "truth.csv")
    runs = {
        "identified model": ["--controls", str(test / "controls.csv"), "--model", str(model)],
        "generic default model": ["--controls", str(test / "controls.csv"), "--model", "default"],
        "no commands (no-input filter)": [],
    }
    errors = {"unstabilized input": intended_path_error(true, intended, None, width, height)}
    for name, extra in runs.items():
        out = work / ("out_" + name.split()[0])
        _cli("stabilize", str(test / "flight.mp4"), "-o", str(out), "-q", "--no-side-by-side", *extra)
        corr = read_params_poses(out / "flight.params.csv")
        errors[name] = intended_path_error(true, intended, corr, width, height)
    got = load_model(model)
    params = []
    for ch, cm in UNSEEN.channels.items():
        for t, g in zip(cm.inputs, got.channels[ch].inputs):
            params.append({
                "channel": ch, "command": t.command,
                "kp_true": t.dynamics.kp, "kp": round(g.dynamics.kp, 4),
                "kp_err_pct": round(100 * (g.dynamics.kp - t.dynamics.kp) / abs(t.dynamics.kp), 1),
                "tp_true": t.dynamics.tp_s, "tp": round(g.dynamics.tp_s, 4),
                "tp_err_pct": round(100 * (g.dynamics.tp_s - t.dynamics.tp_s) / t.dynamics.tp_s, 1),
                "td_true": t.dynamics.td_s, "td": round(g.dynamics.td_s, 4),
                "td_err_pct": round(100 * (g.dynamics.td_s - t.dynamics.td_s) / t.dynamics.td_s, 1),
            })
    return {"errors": {k: round(v, 5) for k, v in errors.items()}, "parameters": params}


#: The bench's channel of each command (its README: roll, yaw -> x; altitude -> y; pitch -> scale).
BENCH_CHANNEL = {"roll": "x", "yaw": "x", "altitude": "y", "pitch": "scale"}


def _intended_model(train: Path) -> VehicleModel:
    """``identify_model`` on the bench's own noise-free intended path (truth.csv ``x_int``, ``y_int``,
    ``scale_int``, in the frame's pixels), no video: what the method gives on the generator's
    exact response, so its conventions can be told from noise."""
    import csv

    from stabcli.intention.identify import identify_model
    from stabcli.types import MotionTrack

    with (train / "truth.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    ctl = np.loadtxt(train / "controls.csv", delimiter=",", skiprows=1)
    n = len(rows)
    meta = json.loads((train / "meta.json").read_text())
    fps = float(meta["fps"])
    poses = np.zeros((n, 4))
    poses[:, 1] = np.log([float(r["scale_int"]) for r in rows])
    poses[:, 2] = [float(r["x_int"]) for r in rows]
    poses[:, 3] = [float(r["y_int"]) for r in rows]
    track = MotionTrack(np.arange(n) / fps, poses, np.ones(n, bool), None, int(meta["W"]), int(meta["H"]),
                        log_times_s=ctl[:, 0], log_commands=ctl[:, 1:5])
    return identify_model(track, str(train / "truth.csv"))[0]


def bench_truth(bench: Path, work: Path, intended: bool = False) -> list[dict[str, Any]]:
    """Identify every ``bench/vN/train`` flight and compare the model with ``meta.json``
    (``intended``: from the noise-free intended path instead of the video)."""
    import math

    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for train in sorted(bench.glob("v*/train")):
        vehicle = train.parent.name
        model_path = work / f"{vehicle}{'_intended' if intended else ''}.json"
        if not model_path.exists():
            if intended:
                save_model(_intended_model(train), model_path)
            else:
                _cli("identify", str(train / "flight.mp4"), "--controls", str(train / "controls.csv"),
                     "-o", str(model_path), "-q")
        got = load_model(model_path)
        meta = json.loads((train / "meta.json").read_text())["vehicle"]
        fps = float(json.loads((train / "meta.json").read_text())["fps"])
        found = {ch: [i.command for i in cm.inputs] for ch, cm in got.channels.items()}
        for command, channel in BENCH_CHANNEL.items():
            unit = fps if channel == "scale" else fps / 1280.0
            kp, sat = meta["kp"][command] * unit, meta["sat"][command]
            row: dict[str, Any] = {"vehicle": vehicle, "channel": channel, "command": command,
                                   "found": command in found.get(channel, [])}
            inp = next((i for i in got.channels[channel].inputs if i.command == command), None) \
                if channel in got.channels else None
            if inp is not None:
                def gain(q: float, inp: InputModel = inp) -> float:
                    return float(inp.dynamics.kp * inp.static(np.array([q]))[0])
                small = (gain(1e-4) - gain(-1e-4)) / 2e-4
                row.update({
                    "static": inp.static.to_json()["type"],
                    "gain_p1_err_pct": round(100 * (abs(gain(1.0)) / abs(kp) - 1), 1),
                    "gain_m1_err_pct": round(100 * (abs(gain(-1.0)) / abs(kp) - 1), 1),
                    "small_signal_err_pct": round(100 * (abs(small) / abs(kp * sat / math.tanh(sat)) - 1), 1),
                    "same_sign": bool(np.sign(gain(1.0)) == np.sign(kp)),
                    "tp": round(inp.dynamics.tp_s, 4), "tp_true": round(meta["tp"][command], 4),
                    "tp_err_pct": round(100 * (inp.dynamics.tp_s / meta["tp"][command] - 1), 1),
                    "td": round(inp.dynamics.td_s, 4), "td_true": meta["td_effective_s"][command],
                    "td_err_ms": round(1000 * (inp.dynamics.td_s - meta["td_effective_s"][command]), 1),
                    # The bench sums end-of-frame velocities (its README): in continuous time that is
                    # the same system half a frame earlier.
                    "td_err_half_frame_ms": round(
                        1000 * (inp.dynamics.td_s - (meta["td_effective_s"][command] - 0.5 / fps)), 1),
                    "validation": inp.validation,
                })
            rows.append(row)
        rows.append({"vehicle": vehicle, "mapping": found, "kind": got.extra.get("kind")})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--train-seconds", type=float, default=60.0)
    ap.add_argument("--bench", type=Path, default=None,
                    help="folder of vN/train flights with meta.json (../shared/bench): identify each, compare with the truth")
    ap.add_argument("--intended", action="store_true",
                    help="with --bench: identify from each flight's noise-free intended path (truth.csv), not its video")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_identify_"))
    if args.bench is not None:
        rows = bench_truth(args.bench, work, args.intended)
        print("vehicle channel <- command   static  |gain(+1)| |gain(-1)| small-signal  Tp (true)          "
              "Td s (true)           Td - (true - dt/2)  ok (10 %, 15 ms)  ok (Td - dt/2)")
        for r in rows:
            if "mapping" in r:
                print(f"{r['vehicle']}: mapping found {r['mapping']}, kind {r['kind']}")
                continue
            if "tp" not in r:
                print(f"{r['vehicle']:7s} {r['channel']:5s} <- {r['command']:9s} NOT FOUND")
                continue
            shape_ok = max(abs(r["gain_p1_err_pct"]), abs(r["gain_m1_err_pct"]), abs(r["tp_err_pct"])) <= 10
            ok = shape_ok and abs(r["td_err_ms"]) <= 15
            # The same test against the bench's delay minus half a frame (its end-of-frame sums: see the README).
            ok_half = shape_ok and abs(r["td_err_half_frame_ms"]) <= 15
            print(f"{r['vehicle']:7s} {r['channel']:5s} <- {r['command']:9s} {r['static']:7s} "
                  f"{r['gain_p1_err_pct']:+7.1f} %  {r['gain_m1_err_pct']:+7.1f} %  {r['small_signal_err_pct']:+7.1f} %   "
                  f"{r['tp']:.3f} ({r['tp_true']:.3f}) {r['tp_err_pct']:+5.1f} %  "
                  f"{r['td']:.3f} ({r['td_true']:.3f}) {r['td_err_ms']:+5.0f} ms  "
                  f"{r['td_err_half_frame_ms']:+5.0f} ms            {'yes' if ok else 'NO':3s}               "
                  f"{'yes' if ok_half else 'NO'}")
        name = "bench_identify_intended.json" if args.intended else "bench_identify_truth.json"
        (work / name).write_text(json.dumps(rows, indent=2) + "\n")
        return
    res = run(work, args.train_seconds)
    for k, v in res["errors"].items():
        print(f"{k:32s} view error vs intended {v:.5f}")
    for p in res["parameters"]:
        print(f"{p['channel']:5s} {p['command']:8s} Kp {p['kp']:8.4f} (true {p['kp_true']:6.3f}, {p['kp_err_pct']:+5.1f} %)  "
              f"Tp {p['tp']:6.3f} (true {p['tp_true']:5.2f}, {p['tp_err_pct']:+5.1f} %)  "
              f"Td {p['td']:6.3f} (true {p['td_true']:5.2f}, {p['td_err_pct']:+5.1f} %)")
    (work / "bench_identify.json").write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
