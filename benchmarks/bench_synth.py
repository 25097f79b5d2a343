"""The synthetic tune set: stabcli's own flights, for tuning before confirming on ``../shared/bench``.

Constants of the filter and of identification are tuned on flights of stabcli's own
``synth`` and then checked on flights it was not built around (``bench_flights.py``,
``bench_videos.py``). This script makes that tune set reproducible. Two vehicles fly:

* ``default``: the packaged synthetic vehicle (Table 1's mapping);
* ``unseen``: other gains, time constants, delays and saturations, the yaw sign reversed
  (``bench_identify.UNSEEN``).

Each flies one 60 s ``rich`` training flight and six ``pilot`` test flights with
``--shake random`` (jitter level, bands and vibration lines drawn per flight from the seed):
three at 30 fps (10 s; the third with 3 moving objects) and three at 10 fps (20 s). Every test
flight is stabilized in the configurations asked for:

* ``none``: no commands (the no-input filter);
* ``auto``: ``--model auto`` (identified on the flight itself);
* ``identified``: the model ``stabcli identify`` fits on the vehicle's training flight;
* ``true``: the vehicle's own model JSON (what a perfect identification would give).

and scored by :func:`stabcli.evaluate.path_error.intended_path_error` (the view centre against the
intended path, a fraction of the frame size, mean offset removed) from the run's params CSV and
the flight's ``truth.csv``. Prints a Markdown table, per configuration the mean ratio to the
no-command run at 30 and at 10 fps, and writes every score to ``WORK/scores.jsonl``.
Flights and training models are cached in the work folder; outputs are rewritten every run.
``--args`` adds stabilize options to every configuration (for example a look-ahead); its runs go to
their own folder.

    python benchmarks/bench_synth.py --configs none,auto,identified,true --work /tmp/synth
    python benchmarks/bench_synth.py --configs none,identified --work /tmp/synth --args "--lookahead 1"
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
from bench_identify import UNSEEN

from stabcli.evaluate.path_error import intended_path_error
from stabcli.io.models import save_model, synthetic_vehicle
from stabcli.io.records import read_params_poses, read_truth_csv

CONFIGS = ("none", "auto", "identified", "true")
#: (name, fps, seconds, moving objects) of each vehicle's test flights.
TESTS = (("p30a", 30, 10, 0), ("p30b", 30, 10, 0), ("mov30", 30, 10, 3),
         ("p10a", 10, 20, 0), ("p10b", 10, 20, 0), ("mov10", 10, 20, 3))
VEHICLES = ("default", "unseen")


def _cli(*args: str) -> None:
    r = subprocess.run([sys.executable, "-m", "stabcli", *args], check=False, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"stabcli {' '.join(args)} failed:\n{r.stderr}")


def vehicle_file(name: str, work: Path) -> Path:
    path = work / f"{name}.vehicle.json"
    if not path.exists():
        save_model(UNSEEN if name == "unseen" else synthetic_vehicle(), path)
    return path


def flight(vehicle: str, test: tuple[str, int, int, int] | None, seed: int, work: Path) -> Path:
    """A rendered flight folder (cached): the training flight when ``test`` is None."""
    name, fps, seconds, movers = test or ("train", 30, 60, 0)
    out = work / vehicle / name
    if not (out / "flight.mp4").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        _cli("synth", str(out), "--force", "--seed", str(seed), "--fps", str(fps), "--seconds", str(seconds),
             "--moving-objects", str(movers), "--shake", "random",
             "--commands", "rich" if test is None else "pilot", "--vehicle", str(vehicle_file(vehicle, work)))
    return out


def identified(vehicle: str, work: Path) -> Path:
    model = work / vehicle / "identified.json"
    if not model.exists():
        train = flight(vehicle, None, 900 + VEHICLES.index(vehicle), work)
        _cli("identify", str(train / "flight.mp4"), "--controls", str(train / "controls.csv"), "-o", str(model), "-q")
    return model


def error(test: Path, config: str, vehicle: str, work: Path, extra: tuple[str, ...] = ()) -> float:
    """Intended-path error of one configuration on one test flight (``extra``: more stabilize options)."""
    tag = "_" + re.sub(r"[^A-Za-z0-9.]+", "_", " ".join(extra)).strip("_") if extra else ""
    out = work / "runs" / f"{vehicle}_{test.name}_{config}{tag}"
    cmd = ["stabilize", str(test / "flight.mp4"), "-o", str(out), "-q", "--no-side-by-side", *extra]
    if config != "none":
        model = {"auto": "auto", "identified": str(identified(vehicle, work)),
                 "true": str(vehicle_file(vehicle, work))}[config]
        cmd += ["--controls", str(test / "controls.csv"), "--model", model]
    _cli(*cmd)
    true, intended = read_truth_csv(test / "truth.csv")
    meta = json.loads((test / "synth.json").read_text())
    corr = read_params_poses(out / "flight.params.csv")
    return intended_path_error(true, intended, corr, int(meta["config"]["width"]), int(meta["config"]["height"]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated subset of {','.join(CONFIGS)}")
    ap.add_argument("--work", type=Path, default=Path("bench_synth_work"), help="folder for flights and outputs")
    ap.add_argument("--args", default="", help="more stabilize options for every configuration (one string)")
    args = ap.parse_args()
    extra = tuple(shlex.split(args.args))
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    if unknown := set(configs) - set(CONFIGS):
        ap.error(f"unknown configuration(s): {', '.join(sorted(unknown))}")
    if "none" not in configs:
        configs.insert(0, "none")
    args.work.mkdir(parents=True, exist_ok=True)
    print("| flight | " + " | ".join(configs) + " |")
    print("|---|" + "---|" * len(configs))
    ratios: dict[tuple[str, int], list[float]] = {}
    with (args.work / "scores.jsonl").open("a") as log:
        for v, vehicle in enumerate(VEHICLES):
            for i, test in enumerate(TESTS):
                path = flight(vehicle, test, 100 * (v + 1) + i, args.work)
                by = {c: error(path, c, vehicle, args.work, extra) for c in configs}
                for c, value in by.items():
                    log.write(json.dumps({"flight": f"{vehicle}/{test[0]}", "config": c, "args": args.args,
                                          "error": value}) + "\n")
                    if c != "none":
                        ratios.setdefault((c, test[1]), []).append(value / by["none"])
                print(f"| {vehicle}/{test[0]} | " + " | ".join(f"{by[c]:.5f}" for c in configs) + " |", flush=True)
    print()
    print("| configuration | mean ratio to none, 30 fps | 10 fps |")
    print("|---|---|---|")
    for c in configs[1:]:
        print(f"| {c} | {np.mean(ratios[(c, 30)]):.3f} | {np.mean(ratios[(c, 10)]):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
