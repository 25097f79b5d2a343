"""Outputs (io/files.py and the run): inputs are never touched, outputs appear all or nothing, temporaries are
host-safe, batches survive bugs, signals and closed pipes, option values are checked first."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.io import files
from stabcli.io.files import LOCK_SUFFIX, TMP_PREFIX, clean_stale_temporaries, folder_lock, publish

OUTPUT_SUFFIXES = (".stabilized.mp4", ".side_by_side.mp4", ".params.csv", ".summary.json")


def _invoke(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(cli, list(args))
    return r.exit_code, r.output


def _digest(path: Path) -> bytes:
    return path.read_bytes()


# --------------------------------------------------------------------------- inputs are never outputs


def test_identify_refuses_to_write_over_its_control_log(tiny_flight: Path, tmp_path: Path) -> None:
    log = tmp_path / "c.csv"
    shutil.copy(tiny_flight / "controls.csv", log)
    before = _digest(log)
    code, out = _invoke("identify", str(tiny_flight / "flight.mp4"), "--controls", str(log), "-o", str(log), "-q")
    assert code == 2 and "would overwrite the input" in out, out
    assert _digest(log) == before


def test_identify_refuses_to_write_over_its_video_through_a_symlink(tiny_flight: Path, tmp_path: Path) -> None:
    video = tmp_path / "flight.mp4"
    shutil.copy(tiny_flight / "flight.mp4", video)
    link = tmp_path / "model.json"
    link.symlink_to(video)
    before = _digest(video)
    code, out = _invoke("identify", str(video), "--controls", str(tiny_flight / "controls.csv"), "-o", str(link))
    assert code == 2 and "would overwrite the input" in out, out
    assert _digest(video) == before


def test_stabilize_refuses_a_control_log_at_an_output_name(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    log = out / "flight.params.csv"  # the name the params CSV would get
    shutil.copy(tiny_flight / "controls.csv", log)
    before = _digest(log)
    code, text = _invoke("stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(log), "-o", str(out), "-q")
    assert code == 2 and "would overwrite the input" in text, text
    assert _digest(log) == before
    assert sorted(p.name for p in out.iterdir()) == ["flight.params.csv"]


def test_synth_refuses_a_non_empty_folder_without_force(tmp_path: Path) -> None:
    out = tmp_path / "s"
    out.mkdir()
    (out / "flight.mp4").write_bytes(b"precious")
    code, text = _invoke("synth", str(out), "--seconds", "0.3", "--width", "64", "--height", "48")
    assert code == 2 and "not empty" in text and "--force" in text, text
    assert (out / "flight.mp4").read_bytes() == b"precious"
    code, text = _invoke("synth", str(out), "--seconds", "0.3", "--width", "64", "--height", "48", "--force")
    assert code == 0, text
    assert (out / "flight.mp4").read_bytes() != b"precious"


def test_synth_never_writes_over_its_vehicle_file(tmp_path: Path) -> None:
    from stabcli.io.models import default_model, save_model

    out = tmp_path / "s"
    out.mkdir()
    vehicle = out / "synth.json"
    save_model(default_model(), vehicle)
    before = _digest(vehicle)
    code, text = _invoke("synth", str(out), "--seconds", "0.3", "--width", "64", "--height", "48", "--force",
                         "--vehicle", str(vehicle))
    assert code == 2 and "would overwrite the input" in text, text
    assert _digest(vehicle) == before


def test_compare_refuses_to_write_its_report_over_an_input(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    out.mkdir()
    truth = out / "compare.csv"
    shutil.copy(tiny_flight / "truth.csv", truth)
    before = _digest(truth)
    code, text = _invoke("compare", str(tiny_flight / "flight.mp4"), "--truth", str(truth), "-o", str(out),
                         "--methods", "none", "--no-plots", "-q")
    assert code == 2 and "would overwrite the input" in text, text
    assert _digest(truth) == before


# --------------------------------------------------------------------------- temporaries


def test_cleanup_never_deletes_an_input_named_like_a_temporary(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    # A dead run's leftovers, with a control log of the current run among them.
    token = "otherhost.999999.deadbeef"
    (out / f"{TMP_PREFIX}{token}{LOCK_SUFFIX}").write_text("")
    (out / f"{TMP_PREFIX}{token}-x.stabilized.mp4").write_bytes(b"junk")
    log = out / f"{TMP_PREFIX}{token}-controls.csv"
    shutil.copy(tiny_flight / "controls.csv", log)
    code, text = _invoke("stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(log), "-o", str(out), "-q")
    assert code == 0, text
    assert log.exists()
    assert not (out / f"{TMP_PREFIX}{token}-x.stabilized.mp4").exists()


def test_old_style_temporaries_without_a_lock_are_left_alone(tmp_path: Path) -> None:
    stray = tmp_path / f"{TMP_PREFIX}12345-flight.params.csv"
    stray.write_text("someone's file")
    assert clean_stale_temporaries(tmp_path) == []
    assert stray.exists()


_HOLDER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from stabcli.io import files
    folder = Path(sys.argv[1])
    with files.folder_lock(folder):
        files.temporary_path(folder / "other.params.csv").write_text("live")
        print("ready", flush=True)
        time.sleep(60)
""")


def test_live_temporaries_of_another_run_survive_and_a_dead_runs_go(tmp_path: Path) -> None:
    """Another process (standing in for another host: its own token) holds its lock: its
    temporaries are not stale; once it is killed, they are."""
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "ready"
        live = [p for p in tmp_path.iterdir() if p.name.endswith("other.params.csv")]
        assert len(live) == 1
        assert clean_stale_temporaries(tmp_path) == []
        assert live[0].exists()
    finally:
        holder.kill()
        holder.wait()
    removed = clean_stale_temporaries(tmp_path)
    assert live[0] in removed and not live[0].exists()
    assert list(tmp_path.iterdir()) == []


def test_temporaries_carry_the_host_and_a_random_token(tmp_path: Path) -> None:
    name = files.temporary_path(tmp_path / "a.csv").name
    token = name[len(TMP_PREFIX):].split("-", 1)[0]
    host, pid, rand = token.split(".")
    assert pid == str(os.getpid()) and len(rand) == 8 and host
    with folder_lock(tmp_path):
        assert (tmp_path / f"{TMP_PREFIX}{token}{LOCK_SUFFIX}").exists()
    assert list(tmp_path.iterdir()) == []



@pytest.mark.parametrize("stage", ["rename", "body"])
def test_a_signal_while_taking_the_lock_leaves_no_lock_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            stage: str) -> None:
    """A worker's SIGTERM is an exception (``Terminated``); raised right after the lock file
    was renamed into place, or in the body, the lock file still goes (a CI run once found one
    left behind a cancelled batch)."""
    real_replace = os.replace

    def replace_then_signal(src: object, dst: object) -> None:
        real_replace(src, dst)  # type: ignore[arg-type]
        raise KeyboardInterrupt

    if stage == "rename":
        monkeypatch.setattr(files.os, "replace", replace_then_signal)
    with pytest.raises(KeyboardInterrupt):
        with folder_lock(tmp_path):
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []

# --------------------------------------------------------------------------- all or nothing


def _stabilize(flight: Path, out: Path, *extra: str) -> tuple[int, str]:
    return _invoke("stabilize", str(flight / "flight.mp4"), "--controls", str(flight / "controls.csv"),
                   "-o", str(out), "-q", *extra)


def test_a_folder_at_an_output_name_fails_before_anything_is_written(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / "flight.params.csv").mkdir(parents=True)
    code, text = _stabilize(tiny_flight, out)
    assert code == 1 and "flight.params.csv: exists and is not a file" in text, text
    assert sorted(p.name for p in out.iterdir()) == ["flight.params.csv"]


def test_a_failed_rename_keeps_the_complete_old_set(tiny_flight: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    assert _stabilize(tiny_flight, out)[0] == 0
    old = {p.name: p.read_bytes() for p in out.iterdir()}
    real_replace = os.replace
    calls = {"n": 0}

    def flaky(src: str | Path, dst: str | Path) -> None:
        # Fail the second rename of a new output into place (an EIO mid-publish).
        if Path(str(src)).name.startswith(TMP_PREFIX) and not str(dst).endswith(".old"):
            calls["n"] += 1
            if calls["n"] == 2:
                raise OSError(5, "Input/output error")
        real_replace(src, dst)

    monkeypatch.setattr(files.os, "replace", flaky)
    code, text = _stabilize(tiny_flight, out, "--crf", "30")
    monkeypatch.setattr(files.os, "replace", real_replace)
    assert code == 1 and "Input/output error" in text, text
    assert {p.name: p.read_bytes() for p in out.iterdir()} == old


def test_no_side_by_side_ignores_a_folder_at_the_side_by_side_name(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / "flight.side_by_side.mp4").mkdir(parents=True)
    code, text = _stabilize(tiny_flight, out, "--no-side-by-side")
    assert code == 0, text
    assert (out / "flight.stabilized.mp4").is_file() and (out / "flight.side_by_side.mp4").is_dir()


def test_an_old_side_by_side_goes_with_the_old_set(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert _stabilize(tiny_flight, out)[0] == 0
    assert _stabilize(tiny_flight, out, "--no-side-by-side")[0] == 0
    assert not (out / "flight.side_by_side.mp4").exists()


def test_skip_existing_trusts_only_a_complete_set(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert _stabilize(tiny_flight, out)[0] == 0
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(out), "-q",
                                 "--skip-existing", "--json-lines"])
    assert json.loads(r.output.splitlines()[0])["skipped"] is True
    # A video of another size next to the summary: not the recorded set, so it runs again.
    (out / "flight.stabilized.mp4").write_bytes(b"truncated")
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(out), "-q",
                                 "--skip-existing", "--json-lines"])
    line = json.loads(r.output.splitlines()[0])
    assert r.exit_code == 0 and "skipped" not in line and line["frames"] > 0
    summary = json.loads((out / "flight.summary.json").read_text())
    assert summary["output_bytes"]["stabilized"] == (out / "flight.stabilized.mp4").stat().st_size


def test_publish_undoes_everything_when_the_marker_cannot_be_renamed(tmp_path: Path) -> None:
    (tmp_path / "a").write_text("old a")
    (tmp_path / "m").write_text("old marker")
    ta, tm = files.temporary_path(tmp_path / "a"), files.temporary_path(tmp_path / "m")
    ta.write_text("new a")
    with pytest.raises(FileNotFoundError):
        publish([(ta, tmp_path / "a")], (tm, tmp_path / "m"))  # the marker's temporary is missing
    assert (tmp_path / "a").read_text() == "old a" and (tmp_path / "m").read_text() == "old marker"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "m"]


# --------------------------------------------------------------------------- batches, pipes, options


def test_an_unexpected_error_in_one_input_does_not_stop_the_batch(tiny_flight: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from stabcli.jobs import batch

    d = tmp_path / "v"
    d.mkdir()
    for n in ("a", "b", "c"):
        shutil.copy(tiny_flight / "flight.mp4", d / f"{n}.mp4")
    real = batch.prepare_job

    def buggy(video: Path, settings: batch.RunSettings, progress: object = None) -> object:
        if video.stem == "b":
            raise ZeroDivisionError("a bug")
        return real(video, settings, progress)  # type: ignore[arg-type]

    monkeypatch.setattr(batch, "prepare_job", buggy)
    r = CliRunner().invoke(cli, ["stabilize", *(str(d / f"{n}.mp4") for n in "abc"), "-o", str(tmp_path / "o"),
                                 "-q", "--no-side-by-side"])
    assert r.exit_code == 1
    assert "b.mp4: internal error (ZeroDivisionError: a bug)" in r.output
    assert (tmp_path / "o" / "a.summary.json").exists() and (tmp_path / "o" / "c.summary.json").exists()


@pytest.mark.slow
def test_json_lines_into_a_closed_pipe_finishes_every_input(tiny_flight: Path, tmp_path: Path) -> None:
    d = tmp_path / "v"
    d.mkdir()
    for n in ("a", "b", "c"):
        shutil.copy(tiny_flight / "flight.mp4", d / f"{n}.mp4")
    out = tmp_path / "o"
    cmd = (f"{sys.executable} -m stabcli stabilize {d}/a.mp4 {d}/b.mp4 {d}/c.mp4 -o {out} --no-side-by-side "
           f"--json-lines -q | head -n1; echo \"status ${{PIPESTATUS[0]}}\"")
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=120, check=False)
    lines = r.stdout.splitlines()
    assert json.loads(lines[0])["ok"] is True
    assert lines[-1] == "status 0", r.stderr
    assert "Traceback" not in r.stderr and "Error" not in r.stderr, r.stderr
    assert all((out / f"{n}.summary.json").exists() for n in "abc")


@pytest.mark.parametrize("option", ["--margin", "--max-rotation", "--max-shift", "--analysis-scale", "--max-zoom",
                                    "--side-by-side-scale", "--sync-window"])
def test_nan_options_are_usage_errors(tiny_flight: Path, tmp_path: Path, option: str) -> None:
    code, text = _invoke("stabilize", str(tiny_flight / "flight.mp4"), option, "nan", "-o", str(tmp_path / "o"))
    assert code == 2 and "not a finite number" in text, text
    assert not (tmp_path / "o").exists()


def test_too_many_hypotheses_and_a_negative_seed_are_usage_errors(tiny_flight: Path, tmp_path: Path) -> None:
    code, text = _invoke("stabilize", str(tiny_flight / "flight.mp4"), "--hypotheses", "100000")
    assert code == 2 and "--hypotheses" in text
    code, text = _invoke("stabilize", str(tiny_flight / "flight.mp4"), "--seed", "-1")
    assert code == 2 and "--seed" in text


def test_an_audio_codec_is_a_clear_error(tiny_flight: Path, tmp_path: Path) -> None:
    code, text = _invoke("stabilize", str(tiny_flight / "flight.mp4"), "--codec", "aac", "-o", str(tmp_path / "o"))
    assert code == 2 and "'aac' is not a video encoder" in text, text
    assert not (tmp_path / "o").exists()
    code, text = _invoke("stabilize", str(tiny_flight / "flight.mp4"), "--codec", "nope", "-o", str(tmp_path / "o"))
    assert code == 2 and "encoder 'nope' is not available" in text, text


# --------------------------------------------------------------------------- signals with --jobs


@pytest.fixture(scope="module")
def queue_of_flights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from stabcli.synth.config import SynthConfig
    from stabcli.synth.flight import write_synthetic_flight

    src = tmp_path_factory.mktemp("q")
    write_synthetic_flight(src, SynthConfig(seconds=12.0, fps=30.0, width=320, height=180, seed=2))
    for n in range(5):
        os.link(src / "flight.mp4", src / f"f{n}.mp4")
    return src


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(x) for x in text]
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()
    except OSError:
        return False


def _start_batch(src: Path, out: Path) -> subprocess.Popen[str]:
    vids = [str(src / f"f{n}.mp4") for n in range(5)]
    return subprocess.Popen([sys.executable, "-m", "stabcli", "stabilize", *vids, "-o", str(out), "-j", "2",
                             "-q", "--no-side-by-side"], stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as from a terminal


def _wait_for_temporaries(out: Path, proc: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if out.is_dir() and any(p.name.endswith(".stabilized.mp4") and p.name.startswith(TMP_PREFIX)
                                and p.stat().st_size > 0 for p in out.iterdir()):
            return
        assert proc.poll() is None, "the batch ended before it could be interrupted"
        time.sleep(0.05)
    pytest.fail("no temporaries appeared")


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc")
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_cancels_the_queued_inputs(queue_of_flights: Path, tmp_path: Path, sig: signal.Signals,
                                            code: int) -> None:
    out = tmp_path / "out"
    proc = _start_batch(queue_of_flights, out)
    _wait_for_temporaries(out, proc)
    t0 = time.monotonic()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert time.monotonic() - t0 < 10, "queued inputs ran after the signal"
    assert "partial outputs removed" in err
    left = sorted(p.name for p in out.iterdir())
    assert not [n for n in left if n.startswith(TMP_PREFIX)], left
    # Only inputs finished before the signal may be published, each complete.
    stems = {n.split(".")[0] for n in left}
    for stem in stems:
        assert {f"{stem}{s}" for s in (".stabilized.mp4", ".params.csv", ".summary.json")} <= set(left)
    assert len(stems) < 5


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc")
def test_workers_die_with_a_killed_parent(queue_of_flights: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = _start_batch(queue_of_flights, out)
    _wait_for_temporaries(out, proc)
    workers = [c for c in _children(proc.pid)]
    assert workers
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers)
    # Each worker removes its temporaries on the way out; a later run removes
    # whatever a worker had no time to (its lock is free once it is gone).
    deadline = time.monotonic() + 20
    left = ["?"]
    while time.monotonic() < deadline and left:
        clean_stale_temporaries(out)
        left = [p.name for p in out.iterdir() if p.name.startswith(TMP_PREFIX)]
        time.sleep(0.2)
    assert not left
