"""Issue 28's synthetic figures: the gyro calibrated on the flight and fused with the image.

Each of ``--flights`` flights (``stabcli synth --fc-log blackbox``, ``--shake random``) draws, from
its seed, a gyro orientation (one of the 48 signed permutations), an uptilt in [0, 40] degrees and
a bias of up to ``--bias`` deg/s per axis (noise ``--noise`` deg/s per sample at 1 kHz). Every
flight is stabilized four ways:

* ``commands``: ``--controls controls.csv`` (the default ``--model auto``);
* ``commands+gyro``: the same with ``--gyro fc_log.csv`` (another file: synced over every offset);
* ``vision``: no commands, no gyro;
* ``vision+gyro``: no commands, ``--gyro fc_log.csv``.

It reports per flight whether the orientation was found, the focal length's error, ``rmse_center``
(:func:`stabcli.evaluate.path_error.intended_path_error`) and the rotation rms (the output's roll
against the intended roll, mean removed, degrees), then the ratios the issue quotes. One more
flight has a 2 s textureless stretch (``--textureless``): its failed frames with and without
the gyro.

    python benchmarks/bench_gyro.py --flights 20 --work /tmp/bench_gyro
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from stabcli.evaluate.path_error import intended_path_error
from stabcli.io.records import read_params_poses, read_truth_csv
from stabcli.motion.gyro_fusion import ORIENTATIONS


def _cli(*args: str) -> str:
    r = subprocess.run([sys.executable, "-m", "stabcli", *args], check=False, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"stabcli {' '.join(args)} failed:\n{r.stderr}")
    return r.stderr


def flight(work: Path, seed: int, bias: float, noise: float, extra: tuple[str, ...] = ()) -> tuple[Path, dict]:
    rng = np.random.default_rng([seed, 28])
    orientation = str(ORIENTATIONS[int(rng.integers(len(ORIENTATIONS)))])
    uptilt = float(np.round(rng.uniform(0.0, 40.0), 2))
    out = work / f"flight_{seed}{'_' + '_'.join(extra) if extra else ''}"
    if not (out / "flight.mp4").exists():
        _cli("synth", str(out), "--force", "--seed", str(seed), "--seconds", "10", "--shake", "random",
             "--fc-log", "blackbox", "--fc-offset", "-4", "--fc-idle", "2", "--fc-gyro-orientation", orientation,
             "--fc-uptilt", str(uptilt), "--fc-gyro-bias", str(bias), "--fc-gyro-noise", str(noise), *extra)
    return out, json.loads((out / "synth.json").read_text())


def run(test: Path, name: str, commands: bool, gyro: bool) -> tuple[float, float, dict]:
    out = test / "runs" / name
    cmd = ["stabilize", str(test / "flight.mp4"), "-o", str(out), "-q", "--no-side-by-side"]
    if commands:
        cmd += ["--controls", str(test / "controls.csv")]
    if gyro:
        cmd += ["--gyro", str(test / "fc_log.csv")]
    _cli(*cmd)
    true, intended = read_truth_csv(test / "truth.csv")
    meta = json.loads((test / "synth.json").read_text())
    corr = read_params_poses(out / "flight.params.csv")
    w, h = int(meta["config"]["width"]), int(meta["config"]["height"])
    rmse = intended_path_error(true, intended, corr, w, h)
    roll = true[:, 0] + corr[:, 0] - intended[:, 0]
    rot = float(np.degrees(np.std(roll - roll.mean())))
    summary = json.loads((out / "flight.summary.json").read_text())
    return rmse, rot, summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flights", type=int, default=20)
    ap.add_argument("--bias", type=float, default=2.0, help="largest gyro bias per axis, deg/s")
    ap.add_argument("--noise", type=float, default=0.5, help="gyro noise per sample, deg/s")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_gyro"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    print("| seed | orientation | found | uptilt true / fit | focal err % | rmse cmd | rmse cmd+gyro | rot vision | "
          "rot vision+gyro |\n|---|---|---|---|---|---|---|---|---|", flush=True)
    for seed in range(args.flights):
        test, meta = flight(args.work, 100 + seed, args.bias, args.noise)
        fc = meta["fc_log"]
        r_cmd, _, _ = run(test, "commands", True, False)
        r_cmd_g, _, s_g = run(test, "commands_gyro", True, True)
        _, rot_v, _ = run(test, "vision", False, False)
        _, rot_vg, _ = run(test, "vision_gyro", False, True)
        cal = (s_g.get("gyro") or {}).get("calibration") or {}
        found = cal.get("orientation") == fc["gyro_orientation"] and bool(s_g["gyro"]["used"])
        focal_err = 100.0 * (float(cal.get("focal_px") or 0.0) / fc["focal_px"] - 1.0)
        row = {"seed": 100 + seed, "orientation": fc["gyro_orientation"], "found": found,
               "uptilt": fc["uptilt_deg"], "uptilt_fit": cal.get("uptilt_deg"), "focal_err_pct": focal_err,
               "rmse_commands": r_cmd, "rmse_commands_gyro": r_cmd_g, "rot_vision_deg": rot_v,
               "rot_vision_gyro_deg": rot_vg}
        rows.append(row)
        print(f"| {row['seed']} | {row['orientation']} | {'yes' if found else 'NO'} | {row['uptilt']:.1f} / "
              f"{row['uptilt_fit']} | {focal_err:+.2f} | {r_cmd:.5f} | {r_cmd_g:.5f} | {rot_v:.4f} | {rot_vg:.4f} |",
              flush=True)
    found = sum(r["found"] for r in rows)
    focal = max(abs(r["focal_err_pct"]) for r in rows)
    rmse_ratio = float(np.mean([r["rmse_commands_gyro"] for r in rows]) / np.mean([r["rmse_commands"] for r in rows]))
    rot_ratio = float(np.mean([r["rot_vision_gyro_deg"] for r in rows]) / np.mean([r["rot_vision_deg"] for r in rows]))
    print(f"\norientation found on {found} of {len(rows)}; largest focal error {focal:.2f} %; "
          f"rmse_center commands+gyro / commands {rmse_ratio:.3f} (mean over flights); "
          f"rotation rms vision+gyro / vision {rot_ratio:.3f}")
    test, _ = flight(args.work, 999, args.bias, args.noise, ("--textureless", "4", "2"))
    failed = {}
    for name, g in (("vision", False), ("vision_gyro", True)):
        _, _, s = run(test, name, False, g)
        failed[name] = s["frames"]["failed"]
    print(f"2 s textureless stretch: failed frames {failed['vision']} without the gyro, {failed['vision_gyro']} with it")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "found": found, "focal_max_err_pct": focal,
                                         "rmse_ratio": rmse_ratio, "rot_ratio": rot_ratio, "textureless": failed},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
