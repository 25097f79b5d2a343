"""Real signals to a real process: no partial output under a final name, temporaries removed."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stabcli.io.files import TMP_PREFIX, clean_stale_temporaries
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight

#: Real processes and real signals: a few seconds each (CI runs them with -m slow).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def long_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("long")
    write_synthetic_flight(out, SynthConfig(seconds=20.0, fps=30.0, width=320, height=180, seed=9))
    return out


def _as_from_a_terminal() -> None:
    """In the child: SIGINT as a terminal gives it. A test run started in the background
    (``cmd &`` in a script) passes SIGINT on ignored, and a process that inherits an
    ignored SIGINT rightly keeps ignoring it (Python installs its Ctrl-C handler only
    over the default disposition)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_encoding(long_flight: Path, tmp_path: Path, sig: signal.Signals, code: int) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "stabcli", "stabilize", str(long_flight / "flight.mp4"), "--controls",
         str(long_flight / "controls.csv"), "-o", str(out), "-q"],
        stderr=subprocess.PIPE, text=True, preexec_fn=_as_from_a_terminal,
    )
    deadline = time.monotonic() + 60
    # Wait until encoding is under way (temporaries exist), then signal.
    while time.monotonic() < deadline:
        if out.is_dir() and any(p.name.startswith(TMP_PREFIX) and p.stat().st_size > 0 for p in out.iterdir()):
            break
        if proc.poll() is not None:
            pytest.fail("stabilize finished before it could be interrupted")
        time.sleep(0.05)
    time.sleep(0.3)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=180)  # generous: CI machines may be loaded
    assert proc.returncode == code, err
    assert list(out.iterdir()) == [], [p.name for p in out.iterdir()]
    assert "partial outputs removed" in err


def test_sigkill_leaves_only_temporaries_that_the_next_run_removes(long_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "stabcli", "stabilize", str(long_flight / "flight.mp4"),
                             "-o", str(out), "-q"])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (out.is_dir() and any(out.iterdir())):
        time.sleep(0.05)
    time.sleep(0.3)
    proc.kill()
    proc.wait()
    names = [p.name for p in out.iterdir()]
    assert names and all(n.startswith(TMP_PREFIX) for n in names)
    removed = clean_stale_temporaries(out)
    assert sorted(p.name for p in removed) == sorted(names)
    assert list(out.iterdir()) == []
