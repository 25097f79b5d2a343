"""Ctrl-C during ``stabilize --jobs 2`` on 3 inputs, again and again: does every run end cleanly?

A terminal sends SIGINT to the whole process group. Each round starts
``stabcli stabilize a.mp4 b.mp4 c.mp4 --jobs 2`` in a new process group, waits
until the workers have started writing (a temporary appears), sends SIGINT to
the group and checks the run: exit code 130, no traceback on stderr, and no
temporary or lock file left in the output folder.

    python benchmarks/stress_ctrl_c.py [--rounds 100] [--work DIR]

Prints one line per failed round and the count of clean rounds.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make_inputs(work: Path) -> list[Path]:
    from stabcli.synth.config import SynthConfig
    from stabcli.synth.flight import write_synthetic_flight

    flight = work / "flight"
    if not (flight / "flight.mp4").exists():
        write_synthetic_flight(flight, SynthConfig(seconds=4.0, fps=30.0, width=320, height=240, seed=4))
    videos = []
    for name in "abc":
        v = work / f"{name}.mp4"
        if not v.exists():
            os.link(flight / "flight.mp4", v)
        videos.append(v)
    return videos


def _ctrl_c_as_from_a_terminal() -> None:
    """In the child: SIGINT as a terminal's foreground job has it (a script started with ``&`` in a
    non-interactive shell ignores SIGINT, and so would every process it starts)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def one_round(videos: list[Path], out: Path, delay_s: float) -> str | None:
    """One interrupted run; None when it ended cleanly, else what was wrong."""
    proc = subprocess.Popen([sys.executable, "-m", "stabcli", "stabilize", *map(str, videos), "-o", str(out), "-j",
                             "2", "-q", "--no-side-by-side"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=_ctrl_c_as_from_a_terminal)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if out.exists() and any(p.name.startswith(".stabcli-tmp-") and not p.name.endswith(".lock")
                                for p in out.iterdir()):
            break
        time.sleep(0.02)
    time.sleep(delay_s)
    if proc.poll() is not None:
        return f"the run ended before the interrupt (exit {proc.returncode})"
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return "hung after Ctrl-C (killed after 90 s)"
    left = sorted(p.name for p in out.iterdir() if p.name.startswith(".stabcli-tmp-")) if out.exists() else []
    problems = []
    if proc.returncode != 130:
        problems.append(f"exit {proc.returncode}")
    if "Traceback" in err or "Exception ignored" in err:
        problems.append("traceback: " + err.strip().splitlines()[-1])
    if left:
        problems.append(f"left {', '.join(left)}")
    return "; ".join(problems) or None


def run(rounds: int, work: Path) -> tuple[int, list[str]]:
    """``rounds`` interrupted runs; the count of clean ones and the failures."""
    videos = make_inputs(work)
    failures = []
    for k in range(rounds):
        out = work / f"out{k}"
        problem = one_round(videos, out, delay_s=0.05 * (k % 7))  # interrupts at different points
        if problem is not None:
            failures.append(f"round {k}: {problem}")
    return rounds - len(failures), failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=100)
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        clean, failures = run(args.rounds, args.work or Path(tmp))
    for line in failures:
        print(line)
    print(f"{clean} of {args.rounds} rounds ended cleanly (exit 130, no traceback, nothing left)")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
