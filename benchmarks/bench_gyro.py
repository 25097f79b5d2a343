"""Issue 28's synthetic figures: the gyro calibrated on the flight and fused with the image.

Each of ``--flights`` flights (``stabcli synth --fc-log blackbox``, ``--shake random``) draws, from
its seed, a gyro orientation (one of the 48 signed permutations), an uptilt in [0, 40] degrees and
a bias of up to ``--bias`` deg/s per axis (noise ``--noise`` deg/s per sample at 1 kHz). Every
flight is stabilized with ``--gyro fc_log.csv`` (its calibration is scored); the first
``--scored`` flights are stabilized four ways:

* ``commands``: ``--controls controls.csv`` (the default ``--model auto``);
* ``commands+gyro``: the same with ``--gyro fc_log.csv`` (another file: synced over every offset);
* ``vision``: no commands, no gyro;
* ``vision+gyro``: no commands, ``--gyro fc_log.csv``.

It reports per flight whether the orientation was found, the focal length's error, and for the
scored flights ``rmse_center`` (:func:`stabcli.evaluate.path_error.intended_path_error`), the
rotation rms (the output's roll against the intended roll, mean removed, degrees), the measured
path's step error against the truth (vision and vision+gyro: what the gyro can improve), and
the same two scores with the *true* path as the measurement (in this process: the causal filter
of ``stabilize`` over a perfect estimator; no measurement can do better). One more flight has a
2 s textureless stretch (``--textureless``): its failed frames with and without the gyro.

    python benchmarks/bench_gyro.py --flights 20 --scored 5 --work /tmp/bench_gyro
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from stabcli.evaluate.path_error import intended_path_error
from stabcli.intention.gyro import frame_steps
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


def step_error(test: Path, name: str) -> np.ndarray:
    """RMS error of the measured path's frame steps against the truth: angle (deg), x, y (px)."""
    true, _ = read_truth_csv(test / "truth.csv")
    meta = json.loads((test / "synth.json").read_text())
    w, h = int(meta["config"]["width"]), int(meta["config"]["height"])
    acc = read_params_poses(test / "runs" / name / "flight.params.csv", "acc")
    ts, _ = frame_steps(true, np.ones(len(true), dtype=bool), w, h)
    st, _ = frame_steps(acc, np.ones(len(acc), dtype=bool), w, h)
    e = np.sqrt(np.mean((st[1:] - ts[1:]) ** 2, axis=0))
    return np.array([np.degrees(e[0]), e[1], e[2]])


def oracle(test: Path) -> dict[str, tuple[float, float]]:
    """rmse_center and rotation rms, without and with commands, with the image's path and with the
    true path as the measurement (the plan's causal filter and crop, in this process)."""
    from dataclasses import replace

    from stabcli.analysis.measure import measure_motion, replayed
    from stabcli.analysis.plan import causal_plan
    from stabcli.config import StabilizerConfig
    from stabcli.geometry import Similarity
    from stabcli.io.logs.reader import read_controls
    from stabcli.io.models import synthetic_vehicle
    from stabcli.smoothers.registry import default_method

    true, intended = read_truth_csv(test / "truth.csv")
    meta = json.loads((test / "synth.json").read_text())
    w, h = int(meta["config"]["width"]), int(meta["config"]["height"])
    m = measure_motion(test / "flight.mp4")
    ts, _ = frame_steps(true, np.ones(len(true), dtype=bool), w, h)
    ls = np.diff(true[:, 1], prepend=true[0, 1])
    perfect = [e if k == 0 or e.similarity is None else replace(
        e, similarity=Similarity(ts[k, 0], ls[k], ts[k, 1], ts[k, 2]), variances=(1e-12, 1e-12, 1e-8, 1e-8),
        probe=None if e.probe is None else (0.0, 0.0, 0.0, 0.0)) for k, e in enumerate(m.estimates)]
    controls, _ = read_controls(test / "controls.csv")
    out = {}
    for label, mm in (("image", m), ("truth", replayed(m, tuple(perfect)))):
        for cmd in (False, True):
            cfg = StabilizerConfig(use_controls=cmd)
            if cmd:
                _, plan = causal_plan(cfg, default_method(True), mm.with_controls(controls), model=synthetic_vehicle(),
                                      controls=controls)
            else:
                _, plan = causal_plan(cfg, default_method(False), mm)
            corr = np.array([o.result.correction.as_array() for o in plan.outputs])
            roll = true[:, 0] + corr[:, 0] - intended[:, 0]
            out[f"{label}{'+commands' if cmd else ''}"] = (intended_path_error(true, intended, corr, w, h),
                                                         float(np.degrees(np.std(roll - roll.mean()))))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flights", type=int, default=20)
    ap.add_argument("--scored", type=int, default=5, help="flights also stabilized without the gyro and scored")
    ap.add_argument("--bias", type=float, default=2.0, help="largest gyro bias per axis, deg/s")
    ap.add_argument("--noise", type=float, default=0.5, help="gyro noise per sample, deg/s")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_gyro"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    print("| seed | orientation | found | uptilt true / fit | focal err % |\n|---|---|---|---|---|", flush=True)
    for seed in range(args.flights):
        test, meta = flight(args.work, 100 + seed, args.bias, args.noise)
        fc = meta["fc_log"]
        r_cmd_g, _, s_g = run(test, "commands_gyro", True, True)
        cal = (s_g.get("gyro") or {}).get("calibration") or {}
        found = cal.get("orientation") == fc["gyro_orientation"] and bool(s_g["gyro"]["used"])
        focal_err = 100.0 * (float(cal.get("focal_px") or 0.0) / fc["focal_px"] - 1.0)
        row = {"seed": 100 + seed, "orientation": fc["gyro_orientation"], "found": found,
               "uptilt": fc["uptilt_deg"], "uptilt_fit": cal.get("uptilt_deg"), "focal_err_pct": focal_err,
               "rmse_commands_gyro": r_cmd_g}
        rows.append(row)
        print(f"| {row['seed']} | {row['orientation']} | {'yes' if found else 'NO'} | {row['uptilt']:.1f} / "
              f"{row['uptilt_fit']} | {focal_err:+.2f} |", flush=True)
    found = sum(r["found"] for r in rows)
    focal = max(abs(r["focal_err_pct"]) for r in rows)
    print(f"\norientation found on {found} of {len(rows)}; largest focal error {focal:.2f} %\n")
    print("| seed | rmse cmd | rmse cmd+gyro | rmse cmd, true model: image / true path | rot vision | rot vision+gyro | "
          "rot, true path | step err vision (deg, px, px) | step err vision+gyro |\n|---|---|---|---|---|---|---|---|---|",
          flush=True)
    for row in rows[:args.scored]:
        test = args.work / f"flight_{row['seed']}"
        row["rmse_commands"], _, _ = run(test, "commands", True, False)
        _, row["rot_vision_deg"], _ = run(test, "vision", False, False)
        _, row["rot_vision_gyro_deg"], _ = run(test, "vision_gyro", False, True)
        ev, eg = step_error(test, "vision"), step_error(test, "vision_gyro")
        row["step_error_vision"], row["step_error_vision_gyro"] = ev.tolist(), eg.tolist()
        row["oracle"] = oracle(test)
        print(f"| {row['seed']} | {row['rmse_commands']:.5f} | {row['rmse_commands_gyro']:.5f} | "
              f"{row['oracle']['image+commands'][0]:.5f} / {row['oracle']['truth+commands'][0]:.5f} | "
              f"{row['rot_vision_deg']:.3f} | {row['rot_vision_gyro_deg']:.3f} | "
              f"{row['oracle']['truth'][1]:.3f} | {ev[0]:.4f}, {ev[1]:.4f}, {ev[2]:.4f} | "
              f"{eg[0]:.4f}, {eg[1]:.4f}, {eg[2]:.4f} |", flush=True)
    scored = rows[:args.scored]
    def ratio(a: str, b: str) -> float:
        return float(np.mean([r[a] for r in scored]) / np.mean([r[b] for r in scored]))
    rmse_ratio = ratio("rmse_commands_gyro", "rmse_commands") if scored else math.nan
    rot_ratio = ratio("rot_vision_gyro_deg", "rot_vision_deg") if scored else math.nan
    step_ratio = (np.mean([r["step_error_vision_gyro"] for r in scored], axis=0)
                  / np.mean([r["step_error_vision"] for r in scored], axis=0)) if scored else np.full(3, math.nan)
    oracle_rmse = float(np.mean([r["oracle"]["truth+commands"][0] for r in scored])
                        / np.mean([r["oracle"]["image+commands"][0] for r in scored])) if scored else math.nan
    oracle_rot = float(np.mean([r["oracle"]["truth"][1] for r in scored])
                       / np.mean([r["oracle"]["image"][1] for r in scored])) if scored else math.nan
    print(f"\nmeans over {len(scored)} flights: rmse_center commands+gyro / commands {rmse_ratio:.3f} (the true path: "
          f"{oracle_rmse:.3f}); rotation rms vision+gyro / vision {rot_ratio:.3f} (the true path: {oracle_rot:.3f}); "
          f"step error vision+gyro / vision: angle {step_ratio[0]:.3f}, x {step_ratio[1]:.3f}, y {step_ratio[2]:.3f}")
    test, _ = flight(args.work, 999, args.bias, args.noise, ("--textureless", "4", "2"))
    failed = {}
    for name, g in (("vision", False), ("vision_gyro", True)):
        _, _, s = run(test, name, False, g)
        failed[name] = s["frames"]["failed"]
    print(f"2 s textureless stretch: failed frames {failed['vision']} without the gyro, {failed['vision_gyro']} with it")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "found": found, "focal_max_err_pct": focal,
                                         "rmse_ratio": rmse_ratio, "rot_ratio": rot_ratio,
                                         "step_ratio": [float(x) for x in step_ratio], "oracle_rmse_ratio": oracle_rmse,
                                         "oracle_rot_ratio": oracle_rot, "textureless": failed}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
