"""A 4K input stays within a stated memory bound (analysis downscaled, warping at full size)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight

#: The bound stated in the README for 3840x2160 input.
BOUND_MIB = 1500

WRAPPER = """
import atexit, os, sys
def _report():
    with open('/proc/self/status') as fh:
        hwm = [l for l in fh if l.startswith('VmHWM:')][0].split()[1]
    open(os.environ['HWM_FILE'], 'w').write(hwm)
atexit.register(_report)
from stabcli.cli import main
sys.argv = ['stabcli'] + sys.argv[1:]
main()
"""


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
def test_4k_peak_memory(tmp_path: Path) -> None:
    write_synthetic_flight(tmp_path / "f", SynthConfig(seconds=1.5, fps=30.0, width=3840, height=2160, seed=2,
                                                       noise=0.0))
    with tempfile.NamedTemporaryFile("r", suffix=".hwm") as fh:
        env = dict(os.environ, HWM_FILE=fh.name)
        subprocess.run([sys.executable, "-c", WRAPPER, "stabilize", str(tmp_path / "f" / "flight.mp4"), "-o",
                        str(tmp_path / "o"), "-q", "--preset", "ultrafast"], check=True, env=env, timeout=600)
        peak_mib = int(open(fh.name).read()) / 1024
    print(f"4K peak memory: {peak_mib:.0f} MiB")
    assert peak_mib < BOUND_MIB
