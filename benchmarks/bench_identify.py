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
(``stabcli.evaluate.metrics.intended_path_error``, normalised by the frame size). Also
reports the recovered Kp, Tp, Td against the truth.

Usage: ``python benchmarks/bench_identify.py [--workdir DIR] [--train-seconds 60]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from stabcli.evaluate.metrics import intended_path_error
from stabcli.io.records import read_params_poses, read_truth_csv
from stabcli.intention.vehicle import (
    ChannelModel,
    Fopdt,
    InputModel,
    VehicleModel,
    load_model,
    save_model,
    saturation_mlp,
)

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
        "generic default model": ["--controls", str(test / "controls.csv")],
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--train-seconds", type=float, default=60.0)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_identify_"))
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
