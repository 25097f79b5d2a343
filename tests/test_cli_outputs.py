"""Every command's outputs: a device, FIFO or special file at an output's name is refused (never renamed over),
an input is never an output, a write failure is one line, odd files do not fool ``--skip-existing``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight

from .videos import make_video

IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def _fifo(path: Path) -> None:
    os.mkfifo(path)


def _fake_null(path: Path) -> None:
    os.mknod(path, 0o666 | 0o020000, os.makedev(1, 3))  # a character device: /dev/null's numbers


def _link_to_fifo(path: Path) -> None:
    os.mkfifo(path.with_name(path.name + ".fifo"))
    path.symlink_to(path.name + ".fifo")


SPECIAL: list[tuple[str, Callable[[Path], None]]] = [("fifo", _fifo), ("link to a fifo", _link_to_fifo)]
if IS_ROOT:
    SPECIAL.append(("character device", _fake_null))


def _is_untouched(path: Path) -> bool:
    return path.is_symlink() or not path.is_file()


@pytest.fixture(scope="module")
def training_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shortest flight identify accepts (9 s, rich commands, small frames)."""
    out = tmp_path_factory.mktemp("train")
    write_synthetic_flight(out, SynthConfig(seconds=9.0, fps=15.0, width=160, height=96, seed=2, commands="rich"))
    return out


@pytest.mark.parametrize(("kind", "make"), SPECIAL, ids=[k for k, _ in SPECIAL])
def test_identify_refuses_a_special_file_at_its_output(tiny_flight: Path, tmp_path: Path, kind: str,
                                                       make: Callable[[Path], None]) -> None:
    target = tmp_path / "model.json"
    make(target)
    r = CliRunner().invoke(cli, ["identify", str(tiny_flight / "flight.mp4"), "--controls",
                                 str(tiny_flight / "controls.csv"), "-o", str(target), "-q"])
    assert r.exit_code == 1 and "exists and is not a file" in r.output, r.output
    assert _is_untouched(target) and "Traceback" not in r.output


@pytest.mark.parametrize(("kind", "make"), SPECIAL, ids=[k for k, _ in SPECIAL])
def test_compare_refuses_a_special_file_at_a_report(tiny_flight: Path, tmp_path: Path, kind: str,
                                                    make: Callable[[Path], None]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    make(out / "compare.json")
    r = CliRunner().invoke(cli, ["compare", str(tiny_flight / "flight.mp4"), "-o", str(out), "--methods", "none",
                                 "--no-plots", "-q"])
    assert r.exit_code == 1 and "compare.json: exists and is not a file" in r.output, r.output
    assert _is_untouched(out / "compare.json") and not (out / "compare.csv").exists()


@pytest.mark.parametrize(("kind", "make"), SPECIAL, ids=[k for k, _ in SPECIAL])
def test_synth_and_stabilize_refuse_a_special_file(tmp_path: Path, tiny_flight: Path, kind: str,
                                                   make: Callable[[Path], None]) -> None:
    out = tmp_path / "synth"
    out.mkdir()
    make(out / "truth.csv")
    r = CliRunner().invoke(cli, ["synth", str(out), "--seconds", "0.5", "--width", "64", "--height", "48", "--force"])
    assert r.exit_code == 1 and "truth.csv: exists and is not a file" in r.output, r.output
    assert _is_untouched(out / "truth.csv") and not (out / "flight.mp4").exists()
    stab = tmp_path / "stab"
    stab.mkdir()
    make(stab / "flight.summary.json")
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(stab), "-q"])
    assert r.exit_code == 1 and "flight.summary.json: exists and is not a file" in r.output, r.output
    assert _is_untouched(stab / "flight.summary.json")


def test_compare_videos_never_writes_over_an_input(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    victim = out / "videos" / "none" / "x.stabilized.mp4"
    victim.parent.mkdir(parents=True)
    shutil.copy(tiny_flight / "flight.mp4", victim)
    other = tmp_path / "in" / "x.mp4"
    other.parent.mkdir()
    shutil.copy(tiny_flight / "flight.mp4", other)
    before = victim.read_bytes()
    r = CliRunner().invoke(cli, ["compare", str(victim), str(other), "-o", str(out), "--methods", "none", "--videos",
                                 "--no-plots", "-q"])
    assert r.exit_code == 2 and "would overwrite the input" in r.output, r.output
    assert victim.read_bytes() == before


@pytest.mark.parametrize("command", ["compare", "synth"])
def test_an_output_folder_that_cannot_be_made_is_one_line(tiny_flight: Path, command: str) -> None:
    """A folder in a read-only place (/proc: even root cannot create one there); identify: the slow test below."""
    target = Path("/proc/stabcli-no-such-folder")
    args = {
        "compare": ["compare", str(tiny_flight / "flight.mp4"), "-o", str(target), "--methods", "none", "-q"],
        "synth": ["synth", str(target), "--seconds", "0.5", "--width", "64", "--height", "48", "-q"],
    }[command]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output and str(target) in r.output and len(r.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_identify_write_failures_are_one_line(training_flight: Path, tmp_path: Path) -> None:
    """A full disk (here a file-size limit) at identify -o and at --plot, and an output folder that cannot be made."""
    video, log = str(training_flight / "flight.mp4"), str(training_flight / "controls.csv")
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000)); "
            "from stabcli.cli import main; sys.argv = ['stabcli'] + sys.argv[1:]; main()")
    for extra in ([], ["--plot", str(tmp_path / "plots")]):
        out = tmp_path / "m.json"
        r = subprocess.run([sys.executable, "-c", code, "identify", video, "--controls", log, "-o", str(out), "-q",
                            *extra], capture_output=True, text=True, timeout=300)
        assert r.returncode == 1, r.stderr
        assert "cannot write" in r.stderr and "Traceback" not in r.stderr and r.stderr.count("\n") == 1, r.stderr
        assert not out.exists()
    r = CliRunner().invoke(cli, ["identify", video, "--controls", log, "-o", "/proc/stabcli-no-such-folder/m.json",
                                 "-q"])
    assert r.exit_code == 1 and "cannot create output folder" in r.output and "Traceback" not in r.output


def _skip_existing(tiny_flight: Path, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "stabcli", "stabilize", str(tiny_flight / "flight.mp4"), "-o",
                           str(out), "-q", "--no-side-by-side", "--skip-existing", "--json-lines"],
                          capture_output=True, text=True, timeout=120)


def test_skip_existing_reads_no_fifo_and_no_device(tiny_flight: Path, tmp_path: Path) -> None:
    """A FIFO or a link to /dev/zero at the summary's name is not a finished run (and is not read): the
    run is refused there, at once."""
    for name, make in (("fifo", _fifo), ("zero", lambda p: p.symlink_to("/dev/zero"))):
        out = tmp_path / name
        out.mkdir()
        make(out / "flight.summary.json")
        r = _skip_existing(tiny_flight, out)  # the timeout guards against a hang
        assert r.returncode == 1 and "exists and is not a file" in r.stderr, r.stderr


def test_skip_existing_does_not_read_a_huge_summary(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    out.mkdir()
    with (out / "flight.summary.json").open("wb") as fh:
        fh.truncate(1 << 30)  # sparse: 1 GiB of zeros that take no disk
    r = _skip_existing(tiny_flight, out)
    assert r.returncode == 0, r.stderr
    line = json.loads(r.stdout.splitlines()[0])
    assert "skipped" not in line and line["frames"] > 0


def test_identify_refuses_a_link_to_its_own_stdout(tiny_flight: Path, tmp_path: Path) -> None:
    """``-o`` a link to /proc/self/fd/1 (a pipe here): refused, the pipe is not replaced by a file."""
    target = tmp_path / "out.json"
    target.symlink_to("/proc/self/fd/1")
    r = subprocess.run([sys.executable, "-m", "stabcli", "identify", str(tiny_flight / "flight.mp4"), "--controls",
                        str(tiny_flight / "controls.csv"), "-o", str(target), "-q"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "exists and is not a file (a FIFO)" in r.stderr, r.stderr
    assert target.is_symlink()


def test_metrics_of_one_frame_is_one_line(tmp_path: Path) -> None:
    make_video(tmp_path / "one.mp4", n=1)
    r = CliRunner().invoke(cli, ["metrics", str(tmp_path / "one.mp4")])
    assert r.exit_code == 1 and "at least two frames" in r.output and "Traceback" not in r.output, r.output


def test_metrics_refuses_params_of_another_length(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(out), "-q",
                                 "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    params = out / "flight.params.csv"
    lines = params.read_text().splitlines(keepends=True)
    params.write_text("".join(lines[: len(lines) // 2]))
    r = CliRunner().invoke(cli, ["metrics", str(out / "flight.stabilized.mp4")])
    assert r.exit_code == 1 and "flight.params.csv" in r.output and "rows for the" in r.output, r.output


def test_a_truncated_video_is_said_once(tmp_path: Path) -> None:
    write_synthetic_flight(tmp_path / "f", SynthConfig(seconds=2.0, fps=20.0, width=96, height=64, seed=1))
    data = (tmp_path / "f" / "flight.mp4").read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = subprocess.run([sys.executable, "-m", "stabcli", "stabilize", str(cut), "-o", str(tmp_path / "o"),
                        "--no-side-by-side"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr
    assert r.stderr.count("truncated file?") == 1, r.stderr


@pytest.mark.slow
def test_ctrl_c_in_a_batch_always_ends_cleanly(tmp_path: Path) -> None:
    """SIGINT to the process group during --jobs 2 on 3 inputs: exit 130, no traceback, nothing left, every time
    (benchmarks/stress_ctrl_c.py runs the same check for as many rounds as asked)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("stress_ctrl_c", Path(__file__).resolve().parents[1] / "benchmarks"
                                                  / "stress_ctrl_c.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    clean, failures = module.run(8, tmp_path)
    assert failures == [] and clean == 8
